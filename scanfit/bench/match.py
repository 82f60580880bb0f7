"""Bench figures of ``scanfit match``: matched surfaces and correspondences against the truth.

For each method (ours with skinned initialisation, ``standard`` initialisation, and the peer
baseline ``nricp``: :func:`trimesh.registration.nricp_amberg` from the standard initialisation
with the same markers):

``surface_rms_mm``     RMS distance from every matched vertex with confidence > 0 (a compatible
                       scan point: not over a hole) to the scan's true body surface;
``corr_rms_mm``        RMS distance from every matched vertex to its true correspondence;
``corr_rms_mm_posed``  the same over the scans with an elbow or knee bent past 60 degrees;
``normal_rms_mm``      RMS over every matched vertex of its correspondence error's component
                       along the true surface's normal at the true point (what a scan fit can
                       see), also as ``corr_rms_mm_normal``; ``corr_rms_mm_tangential`` the RMS
                       length of the rest (the slide along the surface, which only markers and
                       smoothness can place): ``corr_rms_mm`` squared is their squares' sum;
``surface_rms_mm_truth`` RMS distance from every matched vertex (those over scan holes too) to
                       the true posed body surface;
``coverage_rms_mm_truth`` RMS distance from :data:`scanfit.bench.surfaces.COVERAGE_SAMPLES` points
                       drawn evenly by area on the true posed body surface to the matched mesh:
                       the true surface is whole, so a part of the body the result does not
                       reach counts, however the scan's holes fell;
``heldout_landmark_rms_mm`` RMS distance between the matched template's markers
                       (``template.markers``, barycentric on the template) and the true marker
                       positions for the landmarks withheld from IK and matching
                       (``match.heldout_landmarks``, :data:`scanfit.bench.heldout.HELDOUT_LANDMARKS`);
                       ``heldout_landmark_rms_mm_by_name.<landmark>`` the same per landmark over
                       the scans (:func:`landmark_key`: 'Lt. 10th Rib' is ``lt_10th_rib``);
``seconds_per_scan``   mean matching time per scan on one core (processor time, single-threaded
                       numerical libraries), and ``wall_seconds_per_scan`` its wall-clock time.

``second_pass`` is the paper's second matching pass (2006 §4.2.3, ``scanfit match --character``):
the same figures on the same scans, the same held-out landmarks withheld, each scan matched
from the fitted character of the subject with the most scans (the fit section's
``character_<subject>.h5``, the one ``scanfit run`` gives ppca) posed at its IK pose instead of
the template skinned with the initial weights (cached in ``matched-second/``);
``second_pass.character`` names the file, and ``second_pass.skipped`` says why when there is
none yet (the fit section runs after this one: ``scanfit bench --only match`` after it).

``marker_floor`` is what markers and smoothness can tell at best (:func:`marker_floor`): the
skinned initialisation carried by the thin-plate warp onto the *true*, noise-free positions of
every marker and then projected onto the true body surface. It meets every marker and the
surface exactly, so what is left of its ``corr_rms_mm`` is the tangential placement between
markers that no marker-and-smoothness matching can see; ``corr_rms_mm_rest`` is the same on the
subjects' true rest bodies from the rigidly aligned template (identity alone, no pose).
``heldout_landmark_rms_mm`` (``_by_name.<landmark>`` per landmark) is the held-out landmarks' error of the same warp onto the true
markers but the held-out ones, projected onto the true surface: where the markers' smooth
interpolant puts the landmarks the stages never saw. It is one interpolant, not a bound (the
matching's surface term can move the surface between markers), but the matching starts from
the same warp, so it shows how much of ``heldout_landmark_rms_mm`` the markers already set.

Every method's per-scan results are cached under the work folder (``matched/``,
``matched-standard/``: the stage's own artifacts, skipped when up to date; ``matched-nricp/``),
so a rerun only computes what is missing. nricp takes minutes per scan, so by default it runs
on an evenly spread subset of at most :data:`NRICP_SCANS` scans, and standard initialisation
(a baseline too) on at most :data:`STANDARD_SCANS`: ``match.<method>.n_scans`` says how many,
``match.<method>.scans`` which, and ``match.<method>.ours`` gives our figures on the same scans
for the comparison.

The true correspondence of a template vertex is the true body's vertex it was made from
(``hm08_body[template.source_vertex]``), so a decimated template is benchmarked as well.
Reads ``truth/`` and is for benchmarking only; no stage does.
"""
from __future__ import annotations

import time
from pathlib import Path

import h5py
import numpy as np
import trimesh

from scanfit.bench import surfaces
from scanfit.bench.heldout import HELDOUT_LANDMARKS, heldout_project
from scanfit.errors import ScanfitError
from scanfit.geometry import mesh
from scanfit.geometry.similarity import fit_similarity
from scanfit.io.artifacts import atomic_output, file_hash, load_template, load_weights, read_artifact
from scanfit.io.inputs import read_project, read_scan
from scanfit.io.skeletons import read_poses, scan_markers
from scanfit.learning import match_init, matching
from scanfit.pipeline import match as match_stage
from scanfit.pipeline.ik import run as run_ik
from scanfit.pipeline.skin_init import run as run_skin_init
from scanfit.pipeline.template import run as run_template
from scanfit.world.novel import body_triangles

POSED_DEG = 60.0
NRICP_SCANS = 6
STANDARD_SCANS = 8
# nricp_amberg's data cut-off in metres (converted to its normalised units where it is called);
# its default schedule of smoothness, landmark and normal weights is kept.
NRICP_DISTANCE_M = 0.05


class TruthScans:
    """Each scan's truth, read once per bench and shared by every method and the floor.

    ``of(scan_id)``: the true body (hm08 vertices, (H, 3) m), the correspondences (V, 3) of the
    template vertices made from ``source_vertex`` (V,), whether the scan counts as posed, and
    ``surface``, the body's :class:`scanfit.learning.matching.ScanSurface` (built once: its KD-tree is
    most of the cost), the true surface normals (V, 3) at the correspondences, the true markers
    (``marker_names`` (M,), ``markers`` (M, 3) m) and ``samples``, points (S, 3) drawn evenly
    on the true body's surface (:func:`scanfit.bench.surfaces.surface_samples`)."""

    def __init__(self, world_dir: Path, triangles: np.ndarray, source_vertex: np.ndarray):
        self.world_dir, self.triangles, self.source_vertex = Path(world_dir), triangles, source_vertex
        self._read: dict[str, dict] = {}

    def surface(self, body: np.ndarray) -> matching.ScanSurface:
        """A true body's surface (vertices (H, 3) on the hm08 triangles)."""
        # The body mesh's edges are far from uniform: look at more triangles than on a scan
        # (8 nearest vertices' triangles agree with trimesh's exact closest points).
        return matching.ScanSurface(body, self.triangles, np.ones(len(body)), neighbours=8)

    def of(self, scan_id: str) -> dict:
        if scan_id not in self._read:
            with h5py.File(self.world_dir / "truth" / "scans" / f"{scan_id}.h5", "r") as h5:
                names = [n.decode() if isinstance(n, bytes) else str(n) for n in h5["pose/angle_names"][()]]
                angles = dict(zip(names, np.degrees(h5["pose/angles"][()])))
                body = h5["hm08_body"][()].astype(np.float64)
                marker_names = tuple(n.decode() if isinstance(n, bytes) else str(n) for n in h5["markers/names"][()])
                markers = h5["markers/true"][()].astype(np.float64)
            self._read[scan_id] = {
                "correspondence": body[self.source_vertex], "body": body, "surface": self.surface(body),
                "normals": surfaces.true_normals(body, self.triangles, self.source_vertex),
                "marker_names": marker_names, "markers": markers,
                "samples": surfaces.surface_samples(body, self.triangles),
                "posed": max(v for k, v in angles.items() if k.startswith(("elbow", "knee"))) > POSED_DEG}
        return self._read[scan_id]


def nricp_match(bundle, entry, known: tuple[str, ...]) -> tuple[np.ndarray, float, float]:
    """trimesh's nricp_amberg from the standard initialisation with our markers as its landmarks.

    Returns the matched vertices (V, 3) and the wall and processor seconds it took.
    """
    template = bundle.template
    scan = read_scan(entry.mesh, entry.confidence)
    markers = scan_markers(entry, known, template.markers.names)
    present = np.isfinite(markers).all(axis=1)
    start, cpu_start = time.perf_counter(), time.process_time()
    initial = match_init.standard_initialisation(template.vertices, template.markers.positions(template.vertices),
                                                 markers)
    source = trimesh.Trimesh(initial, template.faces, process=False)
    target = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
    # Its threshold is in the units of the source normalised by its bounding-box diagonal.
    vertices = trimesh.registration.nricp_amberg(
        source, target, source_landmarks=(template.markers.face[present], template.markers.bary[present]),
        target_positions=markers[present], distance_threshold=NRICP_DISTANCE_M / source.scale)
    return np.asarray(vertices), time.perf_counter() - start, time.process_time() - cpu_start


def _nricp_cached(folder: Path, bundle, entry, known) -> tuple[np.ndarray, float, float]:
    """:func:`nricp_match`, cached in ``folder`` by the contents of its inputs."""
    key = file_hash(entry.mesh)[:16] + file_hash(entry.markers)[:16] + bundle.hash[:16]
    path = folder / f"{entry.id}.npz"
    if path.is_file():
        cached = np.load(path)
        if str(cached["key"]) == key:
            return cached["vertices"], float(cached["seconds"]), float(cached["cpu_seconds"])
    vertices, seconds, cpu_seconds = nricp_match(bundle, entry, known)
    with atomic_output(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, vertices=vertices, seconds=seconds, cpu_seconds=cpu_seconds, key=key)
    return vertices, seconds, cpu_seconds


def _rms_mm(values: list[np.ndarray]) -> float:
    v = np.concatenate(values) if values else np.zeros(0)
    return float(np.sqrt(np.mean(v ** 2)) * 1000) if len(v) else float("nan")


# The figures each baseline reports for ours on its own scans too.
COMPARED = ("surface_rms_mm", "corr_rms_mm", "corr_rms_mm_posed", "normal_rms_mm", "corr_rms_mm_normal",
            "corr_rms_mm_tangential", "surface_rms_mm_truth", "coverage_rms_mm_truth", "heldout_landmark_rms_mm",
            "n_scans")


def landmark_key(name: str) -> str:
    """A landmark's name as a JSON key without dots or spaces: 'Lt. 10th Rib' -> 'lt_10th_rib'."""
    return "_".join("".join(c if c.isalnum() else " " for c in name.lower()).split())


def method_figures(results: dict[str, tuple[np.ndarray, np.ndarray, float, float]], truths: TruthScans,
             template, heldout: tuple[str, ...] = HELDOUT_LANDMARKS) -> dict[str, float]:
    """Figures of one method from scan id -> (vertices (V, 3), confidence (V,), wall seconds,
    processor seconds) of ``template`` (its faces and markers), the landmarks ``heldout`` scored."""
    sq: dict[str, list[np.ndarray]] = {k: [] for k in ("surface", "corr", "posed", "normal", "tangential", "truth",
                                                        "coverage", "landmark")}
    by_name: dict[str, list[np.ndarray]] = {name: [] for name in heldout}
    seconds, cpu = [], []
    for scan_id, (vertices, confidence, secs, cpu_secs) in results.items():
        truth = truths.of(scan_id)
        kept = vertices[confidence > 0]
        sq["surface"].append(np.linalg.norm(truth["surface"].closest(kept).points - kept, axis=1))
        error = np.linalg.norm(vertices - truth["correspondence"], axis=1)
        sq["corr"].append(error)
        if truth["posed"]:
            sq["posed"].append(error)
        normal, tangential = surfaces.normal_tangential(vertices, truth["correspondence"], truth["normals"])
        sq["normal"].append(normal)
        sq["tangential"].append(tangential)
        sq["truth"].append(surfaces.distances_to_surface(vertices, truth["body"], truths.triangles))
        sq["coverage"].append(surfaces.coverage_distances(truth["samples"], vertices, template.faces))
        for name in heldout:
            by_name[name].append(surfaces.landmark_errors(template.markers, vertices, truth["marker_names"],
                                                          truth["markers"], (name,)))
        seconds.append(secs)
        cpu.append(cpu_secs)
    sq["landmark"] = [e for errors in by_name.values() for e in errors]
    rms = {k: _rms_mm(v) for k, v in sq.items()}
    return {"surface_rms_mm": rms["surface"], "corr_rms_mm": rms["corr"], "corr_rms_mm_posed": rms["posed"],
            "normal_rms_mm": rms["normal"], "corr_rms_mm_normal": rms["normal"],
            "corr_rms_mm_tangential": rms["tangential"], "surface_rms_mm_truth": rms["truth"],
            "coverage_rms_mm_truth": rms["coverage"], "heldout_landmark_rms_mm": rms["landmark"],
            "heldout_landmark_rms_mm_by_name": {landmark_key(n): _rms_mm(v) for n, v in by_name.items()
                                                if sum(map(len, v))},
            "seconds_per_scan": float(np.mean(cpu)) if cpu else float("nan"),
            "wall_seconds_per_scan": float(np.mean(seconds)) if seconds else float("nan"),
            "n_scans": len(results), "n_posed": len(sq["posed"])}


def marker_floor(bundle, weights, poses: dict, truths: TruthScans, ids: tuple[str, ...],
                 heldout: tuple[str, ...] = HELDOUT_LANDMARKS) -> dict[str, float]:
    """The ``marker_floor`` figures (see the module) over the scans ``ids``, from the template
    ``bundle``, its initial ``weights`` (V, J) and the IK ``poses`` (scan id -> Pose); the
    landmarks ``heldout`` are the ones withheld from the stages."""
    template = bundle.template

    def warped_onto(start: np.ndarray, surface: matching.ScanSurface, targets: np.ndarray) -> np.ndarray:
        warped = matching.marker_warp(start, template.faces, template.markers.face, template.markers.bary, targets)
        return surface.closest(warped).points

    posed, rest = [], []
    by_name: dict[str, list[np.ndarray]] = {name: [] for name in heldout}
    for scan_id in ids:
        truth = truths.of(scan_id)
        start = match_init.skinned_initialisation(template.vertices, weights, bundle.skeleton,
                                                  poses[scan_id].q, poses[scan_id].b)
        floor = warped_onto(start, truth["surface"], template.markers.positions(truth["correspondence"]))
        posed.append(np.linalg.norm(floor - truth["correspondence"], axis=1))
        # The world's true markers (those the stages saw, without their noise), the held-out ones left out.
        true = dict(zip(truth["marker_names"], truth["markers"]))
        others = np.array([true[n] if n in true and n not in heldout else np.full(3, np.nan)
                           for n in template.markers.names])
        between = warped_onto(start, truth["surface"], others)
        for name in heldout:
            by_name[name].append(surfaces.landmark_errors(template.markers, between, truth["marker_names"],
                                                          truth["markers"], (name,)))
    for subject in read_project(truths.world_dir / "project.yaml").subjects:
        with h5py.File(truths.world_dir / "truth" / "subjects" / f"{subject.id}.h5", "r") as h5:
            body = h5["rest_hm08_body"][()].astype(np.float64)
        truth = body[template.source_vertex]
        scale, rotation, shift = fit_similarity(template.vertices, truth, False)
        floor = warped_onto(scale * template.vertices @ rotation.T + shift, truths.surface(body),
                            template.markers.positions(truth))
        rest.append(np.linalg.norm(floor - truth, axis=1))
    return {"corr_rms_mm": _rms_mm(posed), "corr_rms_mm_rest": _rms_mm(rest),
            "heldout_landmark_rms_mm": _rms_mm([e for errors in by_name.values() for e in errors]),
            "heldout_landmark_rms_mm_by_name": {landmark_key(n): _rms_mm(v) for n, v in by_name.items()
                                                if sum(map(len, v))},
            "n_scans": len(posed), "n_subjects": len(rest)}


def _compatible_confidence(vertices: np.ndarray, faces: np.ndarray, entry, settings: matching.MatchSettings
                           ) -> np.ndarray:
    """Our confidence rule (final stage) applied to another method's matched vertices (V, 3)."""
    scan = read_scan(entry.mesh, entry.confidence)
    surface = matching.ScanSurface(scan.vertices, scan.faces, scan.confidence)
    corr = surface.closest(vertices)
    usable = matching.compatible(corr, vertices, mesh.vertex_normals(vertices, faces),
                                 settings.schedule[-1].max_distance_m, settings.max_normal_angle_deg)
    return np.where(usable, corr.confidence, 0.0)


def spread(ids: tuple[str, ...], n: int | None) -> tuple[str, ...]:
    """At most ``n`` of ``ids`` (all if None), evenly spaced through the list."""
    if n is None or len(ids) <= n:
        return ids
    return tuple(ids[int(k)] for k in np.linspace(0, len(ids) - 1, n).round())


def bench_figures(template_path: str | Path, weights_path: str | Path, skeletons_path: str | Path,
                  world_dir: str | Path, work: str | Path, scan_ids: tuple[str, ...] = (),
                  nricp_scans: int | None = NRICP_SCANS, standard_scans: int | None = STANDARD_SCANS,
                  progress: bool = False, settings: matching.MatchSettings = matching.MatchSettings(),
                  project: str | Path | None = None, heldout: tuple[str, ...] = HELDOUT_LANDMARKS,
                  character_path: str | Path | None = None) -> dict:
    """Run ``scanfit match`` (skinned) on the scans of ``project`` (default: the world's; the
    bench gives the copy without the ``heldout`` markers, :func:`scanfit.bench.heldout.heldout_project`),
    or the named ones, standard initialisation on ``standard_scans`` and nricp on
    ``nricp_scans`` of them (0: none, None: all) into ``work`` and return the nested ``match``
    figures (see the module), the landmarks ``heldout`` scored against the world's truth. With
    ``character_path`` (a fitted character), also the second pass (``scanfit match --character``)
    on the same scans into ``work/matched-second``: ``second_pass``."""
    world_dir, work = Path(world_dir), Path(work)
    project = world_dir / "project.yaml" if project is None else Path(project)
    bundle = load_template(template_path)
    entries, known = match_stage.scan_entries(project, None)
    entries = [e for e in entries if not scan_ids or e.id in scan_ids]
    ids = tuple(e.id for e in entries)
    truths = TruthScans(world_dir, body_triangles(), bundle.template.source_vertex)

    def figures(results: dict) -> dict:
        return method_figures(results, truths, bundle.template, heldout)

    def ours_on(subset: tuple[str, ...]) -> dict:
        same = figures({k: v for k, v in ours.items() if k in subset})
        return {"scans": " ".join(subset), "ours": {k: same[k] for k in COMPARED}}

    def matched(init: str, folder: Path, subset: tuple[str, ...], character: str | Path | None = None
                ) -> tuple[dict, int]:
        summary = match_stage.run(project, template_path, folder, init, weights_path, skeletons_path,
                                  subset, settings=settings, progress=progress, character_path=character)
        results = {}
        for scan_id in subset:
            if scan_id in summary["failed"]:
                continue
            art = read_artifact(folder / f"{scan_id}.h5", "matched", template_hash=bundle.hash)
            results[scan_id] = (art["vertices"], art["confidence"], float(art.attributes["seconds"]),
                                float(art.attributes["cpu_seconds"]))
        return results, len(summary["failed"])

    ours, failed = matched("skinned", work / "matched", ids)
    out: dict = figures(ours) | {"n_failed": failed, "heldout_landmarks": list(heldout)}
    out["marker_floor"] = marker_floor(bundle, load_weights(weights_path, bundle),
                                       read_poses(skeletons_path, bundle), truths, tuple(ours), heldout)
    if character_path is not None:
        results, failed = matched("skinned", work / "matched-second", ids, character_path)
        out["second_pass"] = figures(results) | {"n_failed": failed, "character": Path(character_path).name}
    subset = spread(ids, standard_scans)
    if subset:
        results, failed = matched("standard", work / "matched-standard", subset)
        out["standard"] = (figures(results) | {"n_failed": failed}
                           | ours_on(subset))
    subset = spread(ids, nricp_scans)
    if subset:
        results = {}
        for entry in (e for e in entries if e.id in subset):
            vertices, seconds, cpu_seconds = _nricp_cached(work / "matched-nricp", bundle, entry, known)
            results[entry.id] = (vertices, _compatible_confidence(vertices, bundle.template.faces, entry, settings),
                                 seconds, cpu_seconds)
        out["nricp"] = figures(results) | ours_on(subset)
    return out


def match_inputs(world) -> tuple[Path, Path, Path, Path]:
    """The project without the held-out landmarks (:func:`scanfit.bench.heldout.heldout_project`,
    as the ik section's) and the template, weights and IK poses under ``world.folder/work/bench``
    (made by the earlier sections, or here when missing)."""
    folder = world.bench
    project = heldout_project(world.project, folder / "heldout-project")
    template_path, weights_path, skeletons_path = (folder / n for n in ("template.h5", "weights.h5", "skeletons.h5"))
    if not template_path.is_file():
        run_template(template_path)
    if not weights_path.is_file():
        run_skin_init(template_path, weights_path)
    if not skeletons_path.is_file():
        run_ik(project, template_path, skeletons_path, progress=False)
    return project, template_path, weights_path, skeletons_path


def match_section(world) -> dict:
    """Bench section: :func:`match_inputs`, then :func:`bench_figures` on every scan (nricp on
    its default subset), IK and matching on the project without the held-out landmarks."""
    folder = world.bench
    project, template_path, weights_path, skeletons_path = match_inputs(world)
    character = second_pass_character(world.project, folder)
    out = bench_figures(template_path, weights_path, skeletons_path, world.folder, folder, project=project,
                        character_path=character)
    if character is None:
        out["second_pass"] = {"skipped": "no complete character under work/bench (the fit section makes "
                                         "character_<subject>.h5); rerun with --only match after fit"}
    return out


def second_pass_character(project: Path, folder: Path) -> Path | None:
    """The character the fit section leaves in ``folder`` for the project's subject with the most
    scans (``character_<subject>.h5``, the one ``scanfit run`` gives ppca), if it is complete."""
    subjects = read_project(project).subjects
    path = folder / f"character_{max(subjects, key=lambda s: len(s.scans)).id}.h5"
    if not path.is_file():
        return None
    try:
        match_stage.read_character(path, load_template(folder / "template.h5"))
    except ScanfitError:
        return None
    return path
