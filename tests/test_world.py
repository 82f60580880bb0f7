"""The sample world: truth correspondences, real pose-dependent deformation, holes, determinism."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from scanfit.io.assets import default_assets
from scanfit.io.inputs import read_markers, read_project, read_scan
from scanfit.io.population import morph, sample_identity
from scanfit.world.build import Preset, build_world, joint_centres
from scanfit.world.poses import anatomical_pose, random_pose
from scanfit.world.posing import joint_angles, pose_body, pose_dependent_offsets, weight_matrix
from scanfit.world.rig import build_rig, draw_joint_offsets, forward_kinematics, skinning_transforms
from scanfit.world.scanner import ScannerConfig

# One subject in its standing and seated poses, scanned coarsely: a few seconds per build.
TINY = Preset("tiny", (2,), 0, replace(ScannerConfig(), edge_m=0.015, surface_samples_per_m2=100_000.0))


@pytest.fixture(scope="session")
def assets():
    return default_assets()


@pytest.fixture(scope="session")
def world(tmp_path_factory, assets) -> tuple[Path, dict]:
    folder = tmp_path_factory.mktemp("world") / "tiny"
    return folder, build_world(folder, TINY, seed=3, assets=assets, progress=False)


def _scans(folder: Path):
    project = read_project(folder / "project.yaml")
    for subject, entry in project.scans:
        with h5py.File(folder / "truth" / "scans" / f"{entry.id}.h5", "r") as h5:
            truth = {k: h5[k][()] for k in ("correspondence", "observed", "hm08_body", "template_source_vertex",
                                            "joints/names", "joints/positions", "markers/names",
                                            "markers/true", "markers/present")}
            truth["observed_fraction"] = h5.attrs["observed_fraction"]
        yield project, entry, truth


def test_project_reads_back_and_truth_is_apart(world):
    folder, summary = world
    project = read_project(folder / "project.yaml")
    assert summary["n_scans"] == 2 and len(project.scans) == 2
    subject = project.subjects[0]
    assert subject.standard_scan == "s00_standing"
    assert 1.4 < subject.height_m < 2.1 and 40 < subject.weight_kg < 130
    for _, entry in project.scans:
        assert "truth" not in Path(entry.mesh).relative_to(folder).parts
    assert (folder / "README.md").is_file() and (folder / "truth" / "subjects" / "s00.h5").is_file()


def test_truth_correspondences_lie_on_the_scanned_surface(world, assets):
    folder, _ = world
    torso = np.zeros(len(assets.vertices))
    for bone in ("pelvis", "spine_01", "spine_02", "spine_03"):
        idx, w = assets.skinning_weights()[bone]
        torso[idx] += w
    for _, entry, truth in _scans(folder):
        scan = read_scan(entry.mesh)
        assert 0 <= scan.confidence.min() and scan.confidence.max() <= 1
        corr, source = truth["correspondence"], truth["template_source_vertex"]
        assert np.abs(corr - truth["hm08_body"][source]).max() < 1e-6
        mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
        _, dist, _ = trimesh.proximity.closest_point(mesh, corr[truth["observed"]])
        # 1 mm normal noise plus the chord error of a 15 mm remeshing; ears, fingers and toes
        # are finer than the scan and make the tail.
        assert np.median(dist) < 1.5e-3, np.median(dist)
        assert np.percentile(dist, 90) < 4e-3, np.percentile(dist, 90)
        smooth = torso[source[truth["observed"]]] > 0.9
        assert smooth.sum() > 300 and np.percentile(dist[smooth], 99) < 5e-3
        # The scan is a resampling: its vertices are not the template's.
        coincident = cKDTree(corr).query(scan.vertices)[0] < 1e-4
        assert coincident.mean() < 0.02


def test_scans_have_holes(world):
    folder, summary = world
    fractions = [truth["observed_fraction"] for _, _, truth in _scans(folder)]
    assert all(0.7 < f < 0.95 for f in fractions), fractions
    assert summary["observed_fraction_min"] == pytest.approx(min(fractions))


def test_markers_are_noisy_true_surface_points(world, assets):
    folder, _ = world
    missing = 0
    for project, entry, truth in _scans(folder):
        measured = read_markers(entry.markers, project.marker_names)
        names = [str(n.decode() if isinstance(n, bytes) else n) for n in truth["markers/names"]]
        assert set(measured) <= set(names)
        err = np.array([measured[n] - truth["markers/true"][names.index(n)] for n in measured])
        assert 1e-3 < np.sqrt(np.mean(err**2)) < 4e-3  # ~2 mm per axis
        missing += len(names) - len(measured)
    assert missing > 0


def test_joint_centres_move_rigidly_with_their_bones(world):
    folder, _ = world
    lengths = []
    for _, _, truth in _scans(folder):
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in truth["joints/names"]]
        pos = dict(zip(names, truth["joints/positions"]))
        lengths.append([np.linalg.norm(pos[a] - pos[b]) for a, b in
                        (("joint-l-shoulder", "joint-l-elbow"), ("joint-r-knee", "joint-r-ankle"))])
    assert np.allclose(lengths[0], lengths[1], atol=1e-9)


def test_same_seed_same_world(tmp_path, world, assets):
    folder, summary = world
    again = build_world(tmp_path / "again", TINY, seed=3, assets=assets, progress=False)
    assert again["observed_fraction_mean"] == summary["observed_fraction_mean"]
    a = (folder / "s00" / "s00_seated.ply").read_bytes()
    assert a == (tmp_path / "again" / "s00" / "s00_seated.ply").read_bytes()


# --- the ground-truth deformation model ---------------------------------------------------------

def _subject(assets, muscle: float, seed: int = 0):
    identity = replace(sample_identity(np.random.default_rng(seed)), muscle=muscle)
    rest = morph(assets, identity)
    rig = build_rig(assets, rest)
    return identity, rest, rig, weight_matrix(assets, rig)


def _arm_region(assets, weights, rig) -> np.ndarray:
    w = weights.toarray()
    cols = [rig.index(b) for b in ("upperarm_l", "lowerarm_l", "upperarm_r", "lowerarm_r")]
    region = w[:, cols].sum(axis=1) > 0.5
    region[13380:] = False
    return region


def test_lbs_cannot_reproduce_a_strongly_flexed_elbow(assets):
    identity, rest, rig, weights = _subject(assets, muscle=0.5)
    pose = random_pose(rig, np.random.default_rng(1), "bent", "bent-elbows")
    truth = pose_body(assets, identity, rest, rig, weights, pose).vertices
    transforms = skinning_transforms(rig, pose.local_matrices(rig))
    homogeneous = np.concatenate([rest, np.ones((len(rest), 1))], axis=1)
    per_bone = np.einsum("bij,nj->nbi", transforms[:, :3, :], homogeneous)  # (N, B, 3)
    lbs = np.einsum("nb,nbi->ni", weights.toarray(), per_bone)
    region = _arm_region(assets, weights, rig)
    rms = np.sqrt(np.mean(np.sum((truth[region] - lbs[region]) ** 2, axis=1)))
    assert rms > 5e-3, rms
    # Elsewhere (the legs barely move in this pose) LBS and the truth agree closely.
    legs = np.zeros(len(rest), bool)
    legs[np.flatnonzero(weights[:, rig.index("foot_l")].toarray().ravel() > 0.9)] = True
    assert np.sqrt(np.mean(np.sum((truth[legs] - lbs[legs]) ** 2, axis=1))) < 2e-3


def test_biceps_bulge_grows_with_muscle(assets):
    bulges = []
    for muscle in (0.2, 0.5, 0.8):
        identity, rest, rig, weights = _subject(assets, muscle)
        bent = anatomical_pose(rig, "bent", {"elbow_flex_l": 90.0, "elbow_flex_r": 90.0})
        offsets, _ = pose_dependent_offsets(assets, identity, joint_angles(rig, bent.local_matrices(rig)))
        upper = _arm_region(assets, weights, rig)
        bulges.append(np.linalg.norm(offsets[upper], axis=1).max())
    assert bulges[0] < bulges[1] < bulges[2]
    assert bulges[2] > 2.5 * bulges[0]
    assert bulges[2] > 0.01  # a muscular arm bulges by more than a centimetre


# --- the truth's own rig and joint centres --------------------------------------------------------

def _names(ds) -> list[str]:
    return [n.decode() if isinstance(n, bytes) else str(n) for n in ds[()]]


def test_truth_is_posed_by_a_rig_the_model_does_not_use(world):
    folder, summary = world
    assert summary["rig"] == "default"
    with h5py.File(folder / "truth" / "world.h5", "r") as h5:
        assert h5.attrs["rig"] == "default"
    with h5py.File(folder / "truth" / "subjects" / "s00.h5", "r") as h5:
        assert h5.attrs["rig"] == "default"
        bones = _names(h5["rig/bones"])
    # The default rig's twist bones and five-bone spine, none of game_engine's bone names.
    assert {"upperarm02.L", "lowerarm02.R", "spine05", "spine01", "neck02"} <= set(bones)
    assert not {"upperarm_l", "spine_03", "thigh_r"} & set(bones)


def test_true_joint_centres_are_the_joint_cubes_moved_by_the_subject_offsets(world, assets):
    folder, _ = world
    # Regenerate the subject's rest mesh without the world's code: its identity is the first
    # draw of its child seed.
    child = np.random.SeedSequence(3).spawn(1)[0]
    cubes = assets.joint_cube_centres(morph(assets, sample_identity(np.random.default_rng(child))))
    with h5py.File(folder / "truth" / "subjects" / "s00.h5", "r") as h5:
        rest = dict(zip(_names(h5["rest_joints/names"]), h5["rest_joints/positions"][()]))
        offsets = dict(zip(_names(h5["joint_offsets/names"]), h5["joint_offsets/values"][()]))
    assert {"joint-l-upper-leg", "joint-r-shoulder", "joint-l-elbow", "joint-spine-2"} <= set(offsets)
    for cube, centre in rest.items():
        assert np.allclose(centre - cubes[cube], offsets.get(cube, np.zeros(3)), atol=1e-9), cube
    moved = np.array([np.linalg.norm(offsets[c]) for c in ("joint-l-upper-leg", "joint-r-upper-leg")])
    assert np.all(moved > 1e-4) and np.all(moved < 0.06)
    # Posed truth joints are these moved centres carried rigidly: the hip-to-knee distance of
    # every scan is the rest one.
    thigh = np.linalg.norm(rest["joint-l-upper-leg"] - rest["joint-l-knee"])
    for _, _, truth in _scans(folder):
        pos = dict(zip([n.decode() if isinstance(n, bytes) else str(n) for n in truth["joints/names"]],
                       truth["joints/positions"]))
        assert np.linalg.norm(pos["joint-l-upper-leg"] - pos["joint-l-knee"]) == pytest.approx(thigh, abs=1e-9)


def test_joint_offsets_have_the_literature_spread():
    rng = np.random.default_rng(0)
    draws = [draw_joint_offsets(rng) for _ in range(4000)]
    hip_l = np.array([d["joint-l-upper-leg"] for d in draws])
    hip_r = np.array([d["joint-r-upper-leg"] for d in draws])
    knee = np.array([d["joint-l-knee"] for d in draws])
    # 10 mm per axis at the hip (3-D RMS ~17 mm), 5 mm at the knee.
    assert np.allclose(hip_l.std(axis=0), 0.010, rtol=0.05)
    assert np.allclose(knee.std(axis=0), 0.005, rtol=0.05)
    assert np.sqrt(np.mean(np.sum(hip_l**2, axis=1))) == pytest.approx(0.010 * np.sqrt(3), rel=0.05)
    # Left and right share half their variance, mirrored across the mid-plane.
    corr = [np.corrcoef(hip_l[:, k], hip_r[:, k])[0, 1] for k in range(3)]
    assert corr[0] == pytest.approx(-0.5, abs=0.05) and corr[1] == pytest.approx(0.5, abs=0.05)
    spine = np.array([d["joint-spine-2"] for d in draws])
    assert np.all(spine[:, 0] == 0)


def test_the_pose_library_means_the_same_pose_on_either_rig(assets):
    rest = morph(assets, sample_identity(np.random.default_rng(1)))
    default, game = build_rig(assets, rest, "default"), build_rig(assets, rest, "game_engine")
    for kind in ("bent-elbows", "raised-arms", "any"):
        centres = []
        for rig in (default, game):
            pose = random_pose(rig, np.random.default_rng(4), "p", kind)
            frames = forward_kinematics(rig, pose.local_matrices(rig))
            centres.append(joint_centres(rig, frames))
        common = sorted(set(centres[0]) & set(centres[1]))
        err = np.array([np.linalg.norm(centres[0][c] - centres[1][c]) for c in common])
        # Same angles, two rigs: the joints agree to the rigs' own differences in axes and
        # spine layout (a couple of centimetres at the hands), not to a different pose.
        assert np.sqrt(np.mean(err**2)) < 0.015 and err.max() < 0.03, (kind, err.max())


def test_twists_and_the_spine_bend_are_spread_over_the_rigs_bones(assets):
    rest = morph(assets, sample_identity(np.random.default_rng(1)))
    rig = build_rig(assets, rest, "default")
    pose = anatomical_pose(rig, "p", {"shoulder_twist_l": 40.0, "spine_flex": 20.0})
    for bone in ("upperarm01.L", "upperarm02.L"):
        assert np.allclose(pose.rotations[bone], [0.0, np.radians(20.0), 0.0], atol=1e-9)
    for bone in ("spine04", "spine03", "spine02", "spine01"):
        assert np.linalg.norm(pose.rotations[bone]) == pytest.approx(np.radians(5.0), abs=1e-9)
    assert "spine05" not in pose.rotations and "upperarm01.R" not in pose.rotations
