"""bench match on a one-subject world: the figures against the truth, computed another way, and
the per-scan caches."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import trimesh

from scanfit.bench import match as bench_match
from scanfit.bench import oracle as bench_oracle
from scanfit.bench.heldout import HELDOUT_LANDMARKS, heldout_project
from scanfit.bench.suite import World
from scanfit.io.artifacts import load_template, load_weights, read_artifact
from scanfit.io.assets import default_assets
from scanfit.io.skeletons import read_poses
from scanfit.learning import match_init, matching
from scanfit.pipeline import ik, skin_init, template
from scanfit.world.build import Preset, build_world, hm08_triangles
from scanfit.world.scanner import ScannerConfig

# One subject standing and seated, scanned coarsely; a decimated template and a short schedule.
TINY = Preset("tiny", (2,), 0, replace(ScannerConfig(), edge_m=0.015, surface_samples_per_m2=100_000.0))
SHORT = matching.MatchSettings(schedule=(matching.Stage(0.0, 0.1, 10.0, 0.0, 1),
                                         matching.Stage(0.1, 0.1, 10.0, 0.10, 2),
                                         matching.Stage(1.0, 0.01, 1.0, 0.03, 3)))


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> dict:
    folder = tmp_path_factory.mktemp("bench_match")
    world = folder / "world"
    build_world(world, TINY, seed=3, progress=False)
    work = folder / "work"
    paths = {k: work / f"{k}.h5" for k in ("template", "weights", "skeletons")}
    template.run(paths["template"], target_vertices=1500)
    skin_init.run(paths["template"], paths["weights"])
    # IK and matching without the held-out landmarks, as the bench's sections run them.
    project = heldout_project(world / "project.yaml", work / "heldout-project")
    ik.run(project, paths["template"], paths["skeletons"], progress=False)
    run = lambda: bench_match.bench_figures(paths["template"], paths["weights"], paths["skeletons"],  # noqa: E731
                                            world, work, nricp_scans=1, standard_scans=None, settings=SHORT,
                                            project=project)
    return {"world": world, "work": work, "paths": paths, "run": run, "figures": run(), "project": project}


def _body(world: Path, scan_id: str) -> tuple[np.ndarray, np.ndarray]:
    with h5py.File(world / "truth" / "scans" / f"{scan_id}.h5", "r") as h5:
        body, source, correspondence = h5["hm08_body"][()], h5["template_source_vertex"][()], h5["correspondence"][()]
    # The bench's truth for any template: the body vertex a template vertex was made from, as
    # the world's own correspondences are for the world's template.
    np.testing.assert_allclose(body[source], correspondence, atol=1e-6)  # stored as float32
    return body, source


def test_figures_match_the_truth_computed_independently(bench):
    figures, world, work = bench["figures"], bench["world"], bench["work"]
    bundle = load_template(bench["paths"]["template"])
    triangles = hm08_triangles(default_assets())
    ids = sorted(p.stem for p in (work / "matched").glob("*.h5"))
    assert len(ids) == 2 and figures["n_scans"] == 2 and figures["n_failed"] == 0
    corr, surface = [], []
    for scan_id in ids:
        art = read_artifact(work / "matched" / f"{scan_id}.h5", "matched", template_hash=bundle.hash)
        body, _ = _body(world, scan_id)
        corr.append(np.linalg.norm(art["vertices"] - body[bundle.template.source_vertex], axis=1))
        kept = art["vertices"][art["confidence"] > 0]
        _, distance, _ = trimesh.proximity.closest_point(trimesh.Trimesh(body, triangles, process=False), kept)
        surface.append(distance)
    rms = lambda v: 1000 * np.sqrt(np.mean(np.concatenate(v) ** 2))  # noqa: E731
    assert figures["corr_rms_mm"] == pytest.approx(rms(corr), rel=1e-9)
    assert figures["surface_rms_mm"] == pytest.approx(rms(surface), rel=1e-3, abs=1e-3)
    # Sanity of the method itself, loose for the decimated template and short schedule: on
    # the surface, near the truth, better than the unposed start.
    assert figures["surface_rms_mm"] < 3.0
    assert figures["corr_rms_mm"] < 40.0
    assert figures["corr_rms_mm"] < figures["standard"]["corr_rms_mm"]
    assert figures["seconds_per_scan"] > 0


def test_well_posed_figures_on_the_world_computed_another_way(bench):
    figures, world, work = bench["figures"], bench["world"], bench["work"]
    bundle = load_template(bench["paths"]["template"])
    t = bundle.template
    triangles = hm08_triangles(default_assets())
    normal, tangential, truth_dist, landmarks = [], [], [], []
    for scan_id in sorted(p.stem for p in (work / "matched").glob("*.h5")):
        art = read_artifact(work / "matched" / f"{scan_id}.h5", "matched", template_hash=bundle.hash)
        body, _ = _body(world, scan_id)
        surface = trimesh.Trimesh(body, triangles, process=False)
        error = art["vertices"] - body[t.source_vertex]
        # The true normal there: the normal of the true surface's face closest to the true point.
        _, _, face = trimesh.proximity.closest_point(surface, body[t.source_vertex])
        n = surface.face_normals[face]
        along = (error * n).sum(axis=1)
        normal.append(along)
        tangential.append(np.linalg.norm(error - along[:, None] * n, axis=1))
        truth_dist.append(trimesh.proximity.closest_point(surface, art["vertices"])[1])
        with h5py.File(world / "truth" / "scans" / f"{scan_id}.h5", "r") as h5:
            names = [n.decode() for n in h5["markers/names"][()]]
            true = h5["markers/true"][()]
        rows = [names.index(n) for n in HELDOUT_LANDMARKS]
        placed = t.markers.positions(art["vertices"])[[t.markers.index(n) for n in HELDOUT_LANDMARKS]]
        landmarks.append(np.linalg.norm(placed - true[rows], axis=1))
    rms = lambda v: 1000 * np.sqrt(np.mean(np.concatenate(v) ** 2))  # noqa: E731
    # Face normals against the figure's vertex normals: close, not equal.
    assert figures["normal_rms_mm"] == pytest.approx(rms(normal), rel=0.05)
    assert figures["corr_rms_mm_tangential"] == pytest.approx(rms(tangential), rel=0.05)
    assert figures["surface_rms_mm_truth"] == pytest.approx(rms(truth_dist), rel=1e-6)
    assert figures["heldout_landmark_rms_mm"] == pytest.approx(rms(landmarks), rel=1e-9)
    assert figures["heldout_landmarks"] == list(HELDOUT_LANDMARKS)
    # On the surface more than along it: the matching's error is mostly a slide.
    assert figures["normal_rms_mm"] < figures["corr_rms_mm_tangential"]
    assert 0 < figures["coverage_rms_mm_truth"] < 20
    for method in ("standard", "nricp"):
        for key in ("normal_rms_mm", "surface_rms_mm_truth", "coverage_rms_mm_truth", "heldout_landmark_rms_mm"):
            assert np.isfinite(figures[method][key]) and np.isfinite(figures[method]["ours"][key])
    # The withheld markers never reached the stages: IK saw the project's copy without them.
    skeletons = read_artifact(bench["paths"]["skeletons"], "skeletons", template_hash=bundle.hash)
    held = [t.markers.index(n) for n in HELDOUT_LANDMARKS]
    assert (skeletons["scans/marker_status"][:, held] == 0).all()  # absent


def test_nricp_runs_on_the_announced_subset_beside_ours(bench):
    nricp = bench["figures"]["nricp"]
    assert nricp["n_scans"] == 1 and nricp["ours"]["n_scans"] == 1
    assert sorted(p.stem for p in (bench["work"] / "matched-nricp").glob("*.npz")) == [nricp["scans"]]
    assert np.isfinite(nricp["corr_rms_mm"]) and np.isfinite(nricp["surface_rms_mm"])
    # Standard initialisation ran on every scan here (standard_scans=None), ours beside it.
    standard = bench["figures"]["standard"]
    assert standard["n_scans"] == 2 and standard["ours"]["n_scans"] == 2
    assert standard["ours"]["corr_rms_mm"] == bench["figures"]["corr_rms_mm"]
    assert bench_match.spread(tuple("abcdefg"), 3) == ("a", "d", "g")
    assert bench_match.spread(tuple("ab"), 3) == ("a", "b")


def test_a_rerun_reads_every_method_from_its_cache(bench):
    work = bench["work"]
    cached = sorted(work.glob("matched*/*"))
    stamps = [p.stat().st_mtime_ns for p in cached]
    again = bench["run"]()
    assert json.dumps(again, sort_keys=True) == json.dumps(bench["figures"], sort_keys=True)  # NaN == NaN
    assert sorted(work.glob("matched*/*")) == cached
    assert [p.stat().st_mtime_ns for p in cached] == stamps


def test_marker_floor_is_the_true_markers_warp_projected_onto_the_true_surface(bench):
    floor, paths, world = bench["figures"]["marker_floor"], bench["paths"], bench["world"]
    assert floor["n_scans"] == 2 and floor["n_subjects"] == 1
    bundle = load_template(paths["template"])
    t = bundle.template
    weights, poses = load_weights(paths["weights"], bundle), read_poses(paths["skeletons"], bundle)
    triangles = hm08_triangles(default_assets())
    errors, starts = [], []
    for scan_id in sorted(p.stem for p in (bench["work"] / "matched").glob("*.h5")):
        body, _ = _body(world, scan_id)
        truth = body[t.source_vertex]
        start = match_init.skinned_initialisation(t.vertices, weights, bundle.skeleton, poses[scan_id].q,
                                                  poses[scan_id].b)
        warped = matching.marker_warp(start, t.faces, t.markers.face, t.markers.bary, t.markers.positions(truth))
        # the warp meets the true markers to well under their spacing
        assert np.abs(t.markers.positions(warped) - t.markers.positions(truth)).max() < 0.005
        on_body, _, _ = trimesh.proximity.closest_point(trimesh.Trimesh(body, triangles, process=False), warped)
        errors.append(np.linalg.norm(on_body - truth, axis=1))
        starts.append(np.linalg.norm(start - truth, axis=1))
    rms = lambda v: 1000 * np.sqrt(np.mean(np.concatenate(v) ** 2))  # noqa: E731
    assert floor["corr_rms_mm"] == pytest.approx(rms(errors), rel=1e-3)
    assert floor["corr_rms_mm"] < rms(starts)
    assert 0 < floor["corr_rms_mm_rest"] < floor["corr_rms_mm"] + 20


def test_marker_floor_places_the_heldout_landmarks_from_the_other_markers(bench):
    floor, paths, world = bench["figures"]["marker_floor"], bench["paths"], bench["world"]
    bundle = load_template(paths["template"])
    t = bundle.template
    weights, poses = load_weights(paths["weights"], bundle), read_poses(paths["skeletons"], bundle)
    triangles = hm08_triangles(default_assets())
    errors, by_name = [], {}
    for scan_id in sorted(p.stem for p in (bench["work"] / "matched").glob("*.h5")):
        body, _ = _body(world, scan_id)
        with h5py.File(world / "truth" / "scans" / f"{scan_id}.h5", "r") as h5:
            true_markers = dict(zip((n.decode() for n in h5["markers/names"][()]), h5["markers/true"][()]))
        start = match_init.skinned_initialisation(t.vertices, weights, bundle.skeleton, poses[scan_id].q,
                                                  poses[scan_id].b)
        targets = np.array([[np.nan] * 3 if n in HELDOUT_LANDMARKS else true_markers[n] for n in t.markers.names])
        warped = matching.marker_warp(start, t.faces, t.markers.face, t.markers.bary, targets)
        on_body, _, _ = trimesh.proximity.closest_point(trimesh.Trimesh(body, triangles, process=False), warped)
        placed = dict(zip(t.markers.names, t.markers.positions(on_body)))
        for name in HELDOUT_LANDMARKS:
            error = np.linalg.norm(placed[name] - true_markers[name])
            errors.append(error)
            by_name.setdefault(name, []).append(error)
    rms = lambda v: 1000 * np.sqrt(np.mean(np.square(v)))  # noqa: E731
    assert floor["heldout_landmark_rms_mm"] == pytest.approx(rms(errors), rel=1e-3)
    assert floor["heldout_landmark_rms_mm_by_name"]["rt_axilla_post"] == pytest.approx(
        rms(by_name["Rt. Axilla, Post."]), rel=1e-3)
    # Withheld from the warp, the landmarks are off by more than the markers it meets.
    assert floor["heldout_landmark_rms_mm"] > 1.0


def test_oracle_matches_hold_the_true_correspondences_with_the_real_holes(bench, tmp_path):
    work, world = bench["work"], bench["world"]
    ids = bench_oracle.write_oracle_matches(work, tmp_path / "oracle", world / "truth")
    assert ids == sorted(p.stem for p in (work / "matched").glob("*.h5"))
    bundle = load_template(tmp_path / "oracle" / "template.h5")
    for scan_id in ids:
        real = read_artifact(work / "matched" / f"{scan_id}.h5", "matched", template_hash=bundle.hash)
        oracle = read_artifact(tmp_path / "oracle" / "matched" / f"{scan_id}.h5", "matched", template_hash=bundle.hash)
        body, _ = _body(world, scan_id)
        np.testing.assert_array_equal(oracle["vertices"], body[bundle.template.source_vertex])
        np.testing.assert_array_equal(oracle["confidence"], real["confidence"])
        assert oracle.attributes["init"] == "truth"
    # Without the real chain's artifacts the section says what is missing instead of running.
    empty = World(tmp_path / "empty", {})
    assert "missing inputs" in bench_oracle.oracle_section(empty)["skipped"]


@pytest.fixture(scope="module")
def second(bench) -> dict:
    """The second pass from a character made by the fit stage's job builder out of the template
    (dress at the rest bones, the initial weights, zero offsets), scored by bench_figures."""
    from scanfit.learning import fit
    from scanfit.pipeline import fit as fit_stage

    paths = bench["paths"]
    bundle = load_template(paths["template"])
    skeleton, t = bundle.skeleton, bundle.template
    poses = read_poses(paths["skeletons"], bundle)
    ids = sorted(poses)
    job = fit_stage.make_job(bundle, np.repeat(t.vertices[None], len(ids), axis=0), np.ones((len(ids), t.n_vertices)),
                             tuple(ids), 0, np.stack([poses[i].q for i in ids]), skeleton.rest_bones(),
                             load_weights(paths["weights"], bundle), fit.FitSettings())
    char = replace(job.start, dress=t.vertices.copy(), bones=skeleton.rest_bones())
    path = bench["work"] / "character_s00.h5"
    fit_stage.write_character(job, path, fit.FitState(len(fit.SCHEDULE), 0, char, fit.Variances()), "complete")
    figures = bench_match.bench_figures(paths["template"], paths["weights"], paths["skeletons"], bench["world"],
                                        bench["work"], nricp_scans=0, standard_scans=0, settings=SHORT,
                                        project=bench["project"], character_path=path)
    return {"figures": figures["second_pass"], "character": path, "char": char, "poses": poses}


def test_the_second_pass_starts_from_the_character_and_is_scored_on_the_withheld_landmarks(bench, second):
    figures, world, work = second["figures"], bench["world"], bench["work"]
    bundle = load_template(bench["paths"]["template"])
    t = bundle.template
    assert figures["n_scans"] == 2 and figures["n_failed"] == 0 and figures["character"] == "character_s00.h5"
    # The character is picked for the subject with the most scans, once it is complete.
    assert bench_match.second_pass_character(world / "project.yaml", work) == second["character"]
    landmark, corr = [], []
    for scan_id, pose in second["poses"].items():
        art = read_artifact(work / "matched-second" / f"{scan_id}.h5", "matched", template_hash=bundle.hash)
        assert art.attributes["init"] == "character"
        # The character (the template at its rest bones, zero offsets) posed at the IK pose by LBS.
        weights = load_weights(bench["paths"]["weights"], bundle)
        posed = match_init.skinned_initialisation(t.vertices, weights, bundle.skeleton, pose.q,
                                                  bundle.skeleton.rest_bones(), "lbs")
        np.testing.assert_allclose(art["initial_vertices"], posed, atol=1e-8)
        # The stage read the held-out project's markers: the withheld rows are not in them.
        markers = [p for p in art.inputs if p.endswith(".markers.csv")]
        assert markers and all(Path(p).parent == bench["project"].parent for p in markers)
        assert not any(name in Path(markers[0]).read_text() for name in HELDOUT_LANDMARKS)
        with h5py.File(world / "truth" / "scans" / f"{scan_id}.h5", "r") as h5:
            names = [n.decode() for n in h5["markers/names"][()]]
            truth = dict(zip(names, h5["markers/true"][()]))
        v = art["vertices"]
        for k, name in enumerate(t.markers.names):
            if name in HELDOUT_LANDMARKS and name in truth:
                placed = (t.markers.bary[k][:, None] * v[t.faces[t.markers.face[k]]]).sum(axis=0)
                landmark.append(np.linalg.norm(placed - truth[name]))
        body, _ = _body(world, scan_id)
        corr.append(np.linalg.norm(v - body[t.source_vertex], axis=1))
    assert len(landmark) >= 2 * 9
    assert figures["heldout_landmark_rms_mm"] == pytest.approx(1000 * np.sqrt(np.mean(np.square(landmark))), rel=1e-6)
    assert figures["corr_rms_mm"] == pytest.approx(1000 * np.sqrt(np.mean(np.concatenate(corr) ** 2)), rel=1e-9)
    assert figures["surface_rms_mm_truth"] < 5.0


def test_without_a_complete_character_there_is_no_second_pass(bench, tmp_path):
    assert bench_match.second_pass_character(bench["world"] / "project.yaml", tmp_path) is None
