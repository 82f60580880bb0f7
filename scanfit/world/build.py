"""Write a complete sample project (scans, markers, config) and its ground truth, apart.

Layout of a built world (paths relative to its folder)::

    project.yaml                         the scanfit project config (read by scanfit.io.inputs)
    README.md                            what this is and how it was made
    .gitignore                           keeps the generated data below out of git
    s00/s00_standing.ply                 scan: PLY with a per-vertex float `confidence`
    s00/s00_standing.markers.csv         markers: name,x,y,z in metres; missing ones absent
    truth/world.h5                       preset, seed, scanner parameters, per-scan summary
    truth/subjects/s00.h5                identity, rest rig (its name, joint offsets) and joint centres
    truth/scans/s00_standing.h5          correspondences, joint centres, pose, placement, markers

No stage reads ``truth/``; only ``scanfit bench`` and the tests do. Truth schemas are in
:data:`TRUTH_SCAN_DATASETS` and :data:`TRUTH_SUBJECT_DATASETS`. Everything is a deterministic
function of (preset, seed): each subject draws from its own child of the seed, so subject k
is the same whatever the preset's other subjects are.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import trimesh
import trimesh.exchange.ply
import yaml
from scipy.spatial import cKDTree

from scanfit import __version__
from scanfit.body.template import Template
from scanfit.body.template_build import build_template
from scanfit.errors import ScanfitError
from scanfit.io import population
from scanfit.io.artifacts import atomic_output
from scanfit.io.assets import MakeHumanAssets, default_assets
from scanfit.workers import available_cores, cpu_seconds, run_jobs, tick
from scanfit.world.poses import pose_series
from scanfit.world.posing import Pose, PosedBody, pose_body, weight_matrix
from scanfit.world.rig import TRUTH_RIG, Rig, body_bones, build_rig, draw_joint_offsets, forward_kinematics
from scanfit.world.scanner import ScannerConfig, noisy_markers, random_placement, scan_surface, stand_on_floor

BODY_VERTICES = 13380  # HM08 `body` group: vertices 0..13379
DENSITY_KG_M3 = 1010.0
# Raised whenever what the truth holds changes (3: the breast, shoulder-blade and elbow-flank soft
# tissue), so that the bench rebuilds an older world instead of scoring new code on old scans.
TRUTH_FORMAT = 4

TRUTH_SCAN_DATASETS = {
    "correspondence": "(V, 3) float64 m: true position of every template vertex on this scan's body, world, no noise",
    "observed": "(V,) bool: a kept scan vertex lies within 0.75 scan edges of the true position",
    "hm08_body": "(13380, 3) float32 m: the whole true posed HM08 body, world",
    "template_source_vertex": "(V,) int64: HM08 index of each template vertex",
    "joints/names": "(C,) str: MakeHuman joint-cube names at the truth rig's trunk and limb bone ends",
    "joints/positions": "(C, 3) float64 m: true joint centres (joint offsets applied), world",
    "pose/bones": "(B,) str: the simulator rig's bones",
    "pose/rotvec": "(B, 3) float64 rad: per-bone local rotation vectors, in each bone's rest frame",
    "pose/angle_names": "(A,) str", "pose/angles": "(A,) float64 rad: angles driving the pose targets",
    "pose/target_names": "(T,) str", "pose/target_weights": "(T,) float64: pose-dependent target weights",
    "placement": "(4, 4) float64: rigid map from the posed MakeHuman space to the world",
    "markers/names": "(M,) str", "markers/true": "(M, 3) float64 m: true marker positions, world",
    "markers/measured": "(M, 3) float64 m: with noise (rows absent from the CSV included)",
    "markers/present": "(M,) bool: written to the CSV",
}
TRUTH_SUBJECT_DATASETS = {
    "identity/names": "(P,) str", "identity/values": "(P,) float64: MakeHuman macro parameters",
    "macro_targets/names": "(T,) str", "macro_targets/weights": "(T,) float64: blended macro targets",
    "rest_joints/names": "(C,) str",
    "rest_joints/positions": "(C, 3) float64 m: rest joint centres (joint offsets applied), MakeHuman axes",
    "joint_offsets/names": "(K,) str: joint cubes moved",
    "joint_offsets/values": "(K, 3) float64 m: each true joint centre minus its joint-cube centre",
    "rig/bones": "(B,) str", "rig/parent": "(B,) int64", "rig/head": "(B, 3) m", "rig/tail": "(B, 3) m",
    "rig/frames": "(B, 3, 3): bone rest frames (columns X, Y, Z)",
    "rest_hm08_body": "(13380, 3) float32 m: the rest body",
}


@dataclass(frozen=True)
class Preset:
    """A world's size: poses of each many-pose subject, then how many two-pose subjects."""

    name: str
    many_pose: tuple[int, ...]
    two_pose: int
    scanner: ScannerConfig = field(default_factory=ScannerConfig)

    @property
    def n_scans(self) -> int:
        return sum(self.many_pose) + 2 * self.two_pose


PRESETS = {
    # A smoke-test world for the workflow tests: one subject in four poses, one in two, coarse scans.
    "tiny": Preset("tiny", (4,), 1, ScannerConfig(edge_m=0.015, surface_samples_per_m2=100_000.0)),
    "small": Preset("small", (10, 10), 8),
    # The paper's structure at a fraction of its size: six pose-dense subjects, so that the
    # three offset components of §4.2.3 have subjects to learn an identity dependence from.
    "medium": Preset("medium", (12, 8, 8, 8, 8, 8), 10),
    "paper": Preset("paper", (69, 16, 16, 16, 16, 16), 44),  # §1.2: 1 × 69, 5 × 16, 44 × 2
}


def get_preset(name: str) -> Preset:
    """The named preset, or a ScanfitError listing the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ScanfitError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None


def prepare_directory(path: Path, force: bool) -> None:
    """Create ``path``; refuse an existing non-empty folder unless ``force`` (then empty it)."""
    if path.exists() and not path.is_dir():
        raise ScanfitError(f"{path}: exists and is not a folder")
    if path.is_dir() and any(path.iterdir()):
        if not force:
            raise ScanfitError(f"{path}: folder exists and is not empty (use --force to replace it)")
        for child in path.iterdir():
            shutil.rmtree(child) if child.is_dir() and not child.is_symlink() else child.unlink()
    path.mkdir(parents=True, exist_ok=True)


def hm08_triangles(assets: MakeHumanAssets) -> np.ndarray:
    """(T, 3) int64 triangles of the HM08 body: its quads split along their first diagonal."""
    quads = assets.body_faces
    return np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


def _volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return float(abs(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0)


def joint_centres(rig: Rig, frames: np.ndarray) -> dict[str, np.ndarray]:
    """Joint-cube name -> (3,) centre for posed (or rest) bone frames (B, 4, 4), at the ends of
    the rig's trunk and limb bones (:func:`scanfit.world.rig.body_bones`)."""
    out: dict[str, np.ndarray] = {}
    keep = set(body_bones(rig))
    for b, name in enumerate(rig.names):
        if name not in keep:
            continue
        length = np.linalg.norm(rig.tail[b] - rig.head[b])
        if rig.head_joint[b]:
            out[rig.head_joint[b]] = frames[b, :3, 3].copy()
        if rig.tail_joint[b]:
            out[rig.tail_joint[b]] = frames[b, :3, :3] @ np.array([0.0, length, 0.0]) + frames[b, :3, 3]
    return dict(sorted(out.items()))


def _apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


def _write_h5(path: Path, attrs: dict, datasets: dict) -> None:
    with atomic_output(path) as tmp, h5py.File(tmp, "w") as h5:
        for key, value in attrs.items():
            h5.attrs[key] = value
        for name, value in datasets.items():
            arr = np.asarray(value)
            if arr.dtype.kind == "U":
                arr = arr.astype(h5py.string_dtype())
            h5.create_dataset(name, data=arr)


def _write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, confidence: np.ndarray) -> None:
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    mesh.vertex_attributes["confidence"] = confidence.astype(np.float32)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", include_attributes=True)
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)


def _write_markers(path: Path, names, positions: np.ndarray, present: np.ndarray) -> None:
    with atomic_output(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["name", "x", "y", "z"])
        for name, xyz, keep in zip(names, positions, present):
            if keep:
                writer.writerow([name, *(f"{c:.6f}" for c in xyz)])


@dataclass
class WorldContext:
    """What every scan of a build shares: assets, template, triangles, scanner."""

    assets: MakeHumanAssets
    template: Template
    triangles: np.ndarray
    scanner: ScannerConfig

    def markers_on(self, hm08: np.ndarray) -> np.ndarray:
        """(M, 3) landmark positions on a posed HM08 body, via the template faces' source vertices."""
        m = self.template.markers
        corners = self.template.source_vertex[self.template.faces[m.face]]  # (M, 3)
        return np.einsum("mk,mkd->md", m.bary, hm08[corners])


def _scan_one(ctx: WorldContext, root: Path, subject_id: str, subject: population.MacroIdentity,
              rest: np.ndarray, rig: Rig, weights, pose: Pose, rng: np.random.Generator) -> dict:
    """Pose, place and scan one body; write its PLY, marker CSV and truth file."""
    posed: PosedBody = pose_body(ctx.assets, subject, rest, rig, weights, pose)
    floor = np.eye(4)
    floor[:3, 3] = stand_on_floor(posed.vertices[:BODY_VERTICES])
    placement = random_placement(rng, ctx.scanner) @ floor
    body = _apply(placement, posed.vertices[:BODY_VERTICES])
    scan = scan_surface(body, ctx.triangles, ctx.scanner, rng)

    scan_id = f"{subject_id}_{pose.name}"
    mesh_rel = f"{subject_id}/{scan_id}.ply"
    markers_rel = f"{subject_id}/{scan_id}.markers.csv"
    names = list(ctx.template.markers.names)
    true_markers = ctx.markers_on(body)
    measured, present = noisy_markers(true_markers, ctx.scanner, rng)
    _write_ply(root / mesh_rel, scan.vertices, scan.faces, scan.confidence)
    _write_markers(root / markers_rel, names, measured, present)

    correspondence = body[ctx.template.source_vertex]
    # A template vertex is observed when a kept scan vertex is closer than one scan edge, i.e. the
    # scan covers it rather than passing by at a hole's rim.
    gap = cKDTree(scan.vertices).query(correspondence)[0]
    observed = gap < 0.75 * ctx.scanner.edge_m
    posed_frames = np.einsum("ij,bjk->bik", placement, forward_kinematics(rig, pose.local_matrices(rig)))
    joints = joint_centres(rig, posed_frames)
    rotvec = np.zeros((len(rig.names), 3))
    for bone, rv in pose.rotations.items():
        rotvec[rig.index(bone)] = rv
    _write_h5(root / "truth" / "scans" / f"{scan_id}.h5",
              {"schema": "sample-truth-scan", "schema_version": TRUTH_FORMAT, "scan_id": scan_id,
               "subject_id": subject_id, "pose_name": pose.name,
               "observed_fraction": scan.observed_fraction, "n_scan_vertices": len(scan.vertices)},
              {"correspondence": correspondence, "observed": observed,
               "hm08_body": body.astype(np.float32), "template_source_vertex": ctx.template.source_vertex,
               "joints/names": np.array(list(joints)), "joints/positions": np.array(list(joints.values())),
               "pose/bones": np.array(rig.names), "pose/rotvec": rotvec,
               "pose/angle_names": np.array(list(posed.angles)), "pose/angles": np.array(list(posed.angles.values())),
               "pose/target_names": np.array(list(posed.target_weights)),
               "pose/target_weights": np.array(list(posed.target_weights.values())),
               "placement": placement,
               "markers/names": np.array(names), "markers/true": true_markers,
               "markers/measured": measured, "markers/present": present})
    return {"id": scan_id, "mesh": mesh_rel, "markers": markers_rel,
            "observed_fraction": scan.observed_fraction,
            "marker_error": np.linalg.norm(measured - true_markers, axis=1)[present]}


@dataclass(frozen=True)
class SubjectBody:
    """A world subject before posing: identity, rest vertices (19158, 3) m, its truth rig and the
    joint offsets (cube name -> (3,) m) the rig was built with."""

    identity: population.MacroIdentity
    rest: np.ndarray
    rig: Rig
    joint_offsets: dict[str, np.ndarray]


def subject_body(assets: MakeHumanAssets, rng: np.random.Generator) -> SubjectBody:
    """Draw one subject from ``rng``: its identity, then its joint offsets, then its rig
    (:data:`scanfit.world.rig.TRUTH_RIG`); the scans' draws follow on the same ``rng``."""
    identity = population.sample_identity(rng)
    rest = population.morph(assets, identity)
    offsets = draw_joint_offsets(rng)
    return SubjectBody(identity, rest, build_rig(assets, rest, TRUTH_RIG, offsets), offsets)


def _build_subject(ctx: WorldContext, root: Path, index: int, n_poses: int,
                   seed: np.random.SeedSequence, on_scan: Callable[[], None]) -> tuple[dict, list[dict]]:
    rng = np.random.default_rng(seed)
    subject_id = f"s{index:02d}"
    drawn = subject_body(ctx.assets, rng)
    subject, rest, rig = drawn.identity, drawn.rest, drawn.rig
    weights = weight_matrix(ctx.assets, rig)
    body = rest[:BODY_VERTICES]
    volume = _volume(body, ctx.triangles)
    entry = {"id": subject_id, "height_m": round(float(np.ptp(body[:, 1])), 3),
             "weight_kg": round(volume * DENSITY_KG_M3, 1)}
    scans = []
    for pose in pose_series(rig, rng, n_poses):
        scans.append(_scan_one(ctx, root, subject_id, subject, rest, rig, weights, pose, rng))
        on_scan()
    joints = joint_centres(rig, rig.rest)
    target_weights = population.macro_target_weights(subject, ctx.assets.macro_definition,
                                                     set(population.available_targets(ctx.assets)))
    params = subject.as_dict()
    _write_h5(root / "truth" / "subjects" / f"{subject_id}.h5",
              {"schema": "sample-truth-subject", "schema_version": TRUTH_FORMAT, "subject_id": subject_id,
               "rig": rig.rig, "muscle": subject.muscle, "age_years": subject.age_years, "height_m": entry["height_m"],
               "weight_kg": entry["weight_kg"], "volume_m3": volume},
              {"identity/names": np.array(list(params)), "identity/values": np.array(list(params.values())),
               "macro_targets/names": np.array(list(target_weights)),
               "macro_targets/weights": np.array(list(target_weights.values())),
               "rest_joints/names": np.array(list(joints)),
               "rest_joints/positions": np.array(list(joints.values())),
               "joint_offsets/names": np.array(list(drawn.joint_offsets)),
               "joint_offsets/values": np.array(list(drawn.joint_offsets.values())),
               "rig/bones": np.array(rig.names), "rig/parent": rig.parent, "rig/head": rig.head,
               "rig/tail": rig.tail, "rig/frames": rig.frames,
               "rest_hm08_body": body.astype(np.float32)})
    entry["standard_scan"] = scans[0]["id"]
    entry["scans"] = [{"id": s["id"], "mesh": s["mesh"], "markers": s["markers"]} for s in scans]
    return entry, scans


_README = """# {name}: a simulated scanfit project

Built by `scanfit sample build {folder} --preset {preset} --seed {seed}` (scanfit {version});
the same command with `--force` regenerates it identically.
{n_subjects} subjects, {n_scans} scans: {layout}.

- `project.yaml` is the scanfit project config; each subject folder holds its scans
  (PLY with a per-vertex `confidence`) and marker CSVs (`name,x,y,z`, metres).
- Bodies are MakeHuman HM08 identities posed by the simulator's own ground truth (dual-quaternion
  skinning with MakeHuman's `{rig}` rig, its joint centres moved per subject, plus
  pose-dependent, muscle-scaled MakeHuman targets), placed at random and scanned
  by four virtual heads (occlusion and grazing-angle holes, random dropouts, ~1 mm noise).
- `truth/` holds the ground truth (correspondences, joint centres, poses, identities, scanner
  parameters). No pipeline stage reads it; only `scanfit bench` does, to score the stages.
"""


def build_world(folder: str | Path, preset: Preset | str = "small", seed: int = 0, force: bool = False,
                assets: MakeHumanAssets | None = None, progress: bool = True, jobs: int | None = None) -> dict:
    """Build a sample world into ``folder`` and return its summary (also in ``truth/world.h5``).

    ``jobs``: subjects built at once, in spawned processes (default: one per available core,
    at most one per subject); the world is the same whatever it is.

    Summary keys: rig (the MakeHuman rig posing the truth), n_subjects, n_scans,
    observed_fraction_{mean,min,max}, marker_noise_mm (RMS of the written markers' errors),
    build_seconds (wall), build_cpu_seconds (this process's and its workers'), build_jobs and
    build_load_average (the machine's 1, 5 and 15-minute load when the build ended).
    """
    start, start_cpu = time.perf_counter(), cpu_seconds()
    preset = get_preset(preset) if isinstance(preset, str) else preset
    if seed < 0:
        raise ScanfitError(f"--seed must be a non-negative integer, got {seed}")
    root = Path(folder)
    prepare_directory(root, force)
    assets = assets or default_assets()
    ctx = WorldContext(assets, build_template(assets), hm08_triangles(assets), preset.scanner)
    jobs = min(jobs or available_cores(), len(preset.many_pose) + preset.two_pose)
    subjects, scans = _build_subjects(ctx, root, preset, seed, progress, jobs)
    _write_project(root, preset, seed, subjects, len(scans))

    fractions = np.array([s["observed_fraction"] for s in scans])
    errors = np.concatenate([s["marker_error"] for s in scans])
    summary = {"preset": preset.name, "seed": seed, "rig": TRUTH_RIG,
               "n_subjects": len(subjects), "n_scans": len(scans),
               "observed_fraction_mean": float(fractions.mean()),
               "observed_fraction_min": float(fractions.min()),
               "observed_fraction_max": float(fractions.max()),
               "marker_noise_mm": float(np.sqrt(np.mean(errors**2)) * 1000),
               "marker_missing_fraction": float(1 - len(errors) / (len(scans) * len(ctx.template.markers.names))),
               "build_seconds": time.perf_counter() - start, "build_cpu_seconds": cpu_seconds() - start_cpu,
               "build_jobs": jobs, "build_load_average": list(os.getloadavg())}
    _write_h5(root / "truth" / "world.h5",
              {"schema": "sample-truth-world", "schema_version": TRUTH_FORMAT, "rig": TRUTH_RIG,
               "summary": json.dumps(summary), "scanner": json.dumps(preset.scanner.as_dict()),
               "preset": json.dumps({"name": preset.name, "many_pose": preset.many_pose,
                                     "two_pose": preset.two_pose}),
               "template_hash": ctx.template.hash, "scanfit_version": __version__},
              {"scan_ids": np.array([s["id"] for s in scans]), "observed_fraction": fractions})
    return summary


def _build_subjects(ctx: WorldContext, root: Path, preset: Preset, seed: int, progress: bool, jobs: int
                    ) -> tuple[list[dict], list[dict]]:
    """Every subject of the preset, each from its own child of ``seed`` (``jobs`` at once):
    their project entries and their scans' summaries, in subject order."""
    from tqdm import tqdm

    poses_per_subject = list(preset.many_pose) + [2] * preset.two_pose
    seeds = np.random.SeedSequence(seed).spawn(len(poses_per_subject))
    with tqdm(total=preset.n_scans, desc=f"sample {preset.name}", unit="scan", disable=not progress) as bar:
        if jobs <= 1:
            built = [_build_subject(ctx, root, k, n_poses, child, lambda: bar.update(1))
                     for k, (n_poses, child) in enumerate(zip(poses_per_subject, seeds))]
        else:
            # Most poses first, so that the pool ends on short jobs rather than waiting on a long one.
            order = sorted(range(len(seeds)), key=lambda k: -poses_per_subject[k])
            done = run_jobs(_subject_job, [(root, k, poses_per_subject[k], seeds[k]) for k in order], jobs,
                            _start_worker, (ctx.assets.source, ctx.template, ctx.triangles, ctx.scanner),
                            lambda: bar.update(1))
            built = [result for _, result in sorted(zip(order, done), key=lambda pair: pair[0])]
    return [entry for entry, _ in built], [scan for _, subject_scans in built for scan in subject_scans]


_WORKER_CONTEXT: WorldContext | None = None


def _start_worker(assets_source: Path, template: Template, triangles: np.ndarray, scanner: ScannerConfig) -> None:
    """In a spawned worker: the build's shared context, with its own handle on the assets."""
    global _WORKER_CONTEXT
    _WORKER_CONTEXT = WorldContext(MakeHumanAssets(assets_source), template, triangles, scanner)


def _subject_job(root: Path, index: int, n_poses: int, seed: np.random.SeedSequence) -> tuple[dict, list[dict]]:
    """In a spawned worker: :func:`_build_subject`, a progress tick per scan."""
    return _build_subject(_WORKER_CONTEXT, root, index, n_poses, seed, tick)


def _write_project(root: Path, preset: Preset, seed: int, subjects: list[dict], n_scans: int) -> None:
    """The world's project.yaml, .gitignore and README.md."""
    name = f"sample-{preset.name}"
    config = {"scanfit_project": 1, "name": name, "units": "m", "markers": {"extra": []}, "subjects": subjects}
    with atomic_output(root / "project.yaml") as tmp:
        tmp.write_text(yaml.safe_dump(config, sort_keys=False))
    layout = ", ".join(f"{n} poses" for n in preset.many_pose) + f", {preset.two_pose} × 2 poses"
    # Generated data stays out of version control wherever a world is built (e.g. sample_project/).
    with atomic_output(root / ".gitignore") as tmp:
        tmp.write_text("# written by scanfit sample build: only project.yaml and README.md are sources\n"
                       + "".join(f"/{s['id']}/\n" for s in subjects) + "/truth/\n")
    with atomic_output(root / "README.md") as tmp:
        tmp.write_text(_README.format(name=name, folder=root.name, preset=preset.name, seed=seed,
                                      version=__version__, n_subjects=len(subjects), rig=TRUTH_RIG,
                                      n_scans=n_scans, layout=layout))
