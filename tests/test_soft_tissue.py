"""The sample world's identity-dependent soft tissue and the bench figure of its size."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pymeshlab
import pytest
from scipy.spatial import cKDTree

import scanfit.world.soft_tissue as soft_tissue_module
from scanfit.bench.world import arm_vertices, identity_pose_dependent_figures, soft_tissue_picture
from scanfit.errors import ScanfitError
from scanfit.io.assets import default_assets
from scanfit.io.population import morph, sample_identity
from scanfit.world.build import Preset, build_world, subject_body
from scanfit.world.novel import body_triangles
from scanfit.world.poses import anatomical_pose, random_pose
from scanfit.world.posing import (
    dual_quaternion_skinning,
    joint_angles,
    pose_body,
    pose_dependent_offsets,
    weight_matrix,
)
from scanfit.world.rig import build_rig, skinning_transforms
from scanfit.world.scanner import ScannerConfig
from scanfit.world.soft_tissue import (
    BODY_VERTICES,
    FIELDS,
    field_weights,
    soft_tissue,
    soft_tissue_offsets,
    tissue_fields,
)

SIDES = ("l", "r")
REST = {f"{k}_{s}": 0.0 for k in ("elbow", "knee", "hip", "arm_raise", "spine_bend", "neck_twist", "spine_twist",
                                   "arm_forward") for s in SIDES} | {
    "spine_flex": 0.0, "neck_flex": 0.0, "neck_extend": 0.0, "spine_extend": 0.0}
SEATED = REST | {"hip_l": np.radians(88), "hip_r": np.radians(88), "knee_l": np.radians(88),
                 "knee_r": np.radians(88), "elbow_l": np.radians(35), "elbow_r": np.radians(35),
                 "spine_flex": np.radians(8)}
BENT = REST | {"elbow_l": np.radians(90), "elbow_r": np.radians(90), "arm_raise_l": np.radians(30)}


@pytest.fixture(scope="module")
def assets():
    return default_assets()


def _identity(**values):
    return replace(sample_identity(np.random.default_rng(5)), **values)


def test_parameters_follow_the_build():
    lean, heavy = soft_tissue(_identity(weight=0.2, gender=1.0)), soft_tissue(_identity(weight=0.9, gender=1.0))
    assert heavy.bmi > lean.bmi and heavy.fat > lean.fat
    man, woman = soft_tissue(_identity(weight=0.6, gender=1.0)), soft_tissue(_identity(weight=0.6, gender=0.0))
    assert woman.body_fat > man.body_fat  # Deurenberg: 10.8 points for sex
    assert man.abdominal_fat / man.fat > woman.abdominal_fat / woman.fat
    assert woman.gluteofemoral_fat / woman.fat > man.gluteofemoral_fat / man.fat
    assert soft_tissue(_identity(muscle=0.9)).muscle > soft_tissue(_identity(muscle=0.2)).muscle


def test_no_deformation_at_rest_and_continuous_in_pose(assets):
    identity = _identity()
    fields = tissue_fields(assets, morph(assets, identity))
    offsets, _ = soft_tissue_offsets(fields, soft_tissue(identity), REST)
    assert np.abs(offsets).max() == 0.0
    assert np.abs(offsets[BODY_VERTICES:]).max() == 0.0
    steps = [soft_tissue_offsets(fields, soft_tissue(identity), REST | {"elbow_l": a})[0]
             for a in np.radians([40.0, 40.01, 90.0])]
    assert np.abs(steps[1] - steps[0]).max() < 1e-5       # no jump for a hundredth of a degree
    assert np.abs(steps[2]).max() > np.abs(steps[0]).max()


def test_mirrored_poses_give_mirrored_deformations(assets):
    # MakeHuman's base mesh is left/right symmetric: vertex i mirrors to its reflection's neighbour.
    rest = assets.vertices
    body = rest[:BODY_VERTICES]
    mirror = cKDTree(body).query(body * [-1.0, 1.0, 1.0])[1]
    fields = tissue_fields(assets, rest)
    tissue = soft_tissue(_identity())
    left, _ = soft_tissue_offsets(fields, tissue, BENT)
    flipped = {(k[:-1] + {"l": "r", "r": "l"}[k[-1]] if k.endswith(("_l", "_r")) else k): v for k, v in BENT.items()}
    right, _ = soft_tissue_offsets(fields, tissue, flipped)
    reflected = right[:BODY_VERTICES][mirror] * [-1.0, 1.0, 1.0]
    assert np.abs(left[:BODY_VERTICES]).max() > 5e-3
    assert np.abs(reflected - left[:BODY_VERTICES]).max() < 1e-3


def test_biceps_grows_with_muscle_and_belly_with_fat(assets):
    bulge = [field_weights(soft_tissue(_identity(muscle=m)), BENT)["biceps_l"] for m in (0.1, 0.5, 0.9)]
    assert bulge[0] < bulge[1] < bulge[2] and bulge[2] > 0.012 and bulge[0] < 0.006
    thin = field_weights(soft_tissue(_identity(weight=0.15, gender=1.0)), SEATED)["belly"]
    heavy = field_weights(soft_tissue(_identity(weight=0.92, gender=1.0, age=0.6)), SEATED)["belly"]
    assert thin < 0.01 and 0.01 < heavy < 0.035
    # The field's peak is where a vertex moves that far, along its normal, outwards.
    identity = _identity(weight=0.92, gender=1.0, age=0.6)
    rest = morph(assets, identity)
    offsets, _ = soft_tissue_offsets(tissue_fields(assets, rest), soft_tissue(identity),
                                     REST | {"hip_l": np.radians(88), "hip_r": np.radians(88)} | {"spine_flex": 0.2})
    front = offsets[:BODY_VERTICES, 2].max()
    assert 0.01 < front < 0.04


RAISED = REST | {"arm_raise_l": np.radians(110), "arm_raise_r": np.radians(110)}


def test_breasts_lift_with_raised_arms_by_their_size(assets):
    small = soft_tissue(_identity(gender=0.0, cupsize=0.2, weight=0.3))
    large = soft_tissue(_identity(gender=0.0, cupsize=0.85, weight=0.85))
    man = soft_tissue(_identity(gender=1.0, cupsize=0.85, weight=0.85))
    assert man.breast == 0.0 and 0.0 < small.breast < large.breast
    lift = {k: field_weights(t, RAISED)["breast_lift"] for k, t in (("small", small), ("large", large), ("man", man))}
    assert lift["man"] < 0.003 < lift["small"] < lift["large"] and 0.02 < lift["large"] < 0.035
    assert field_weights(large, REST)["breast_lift"] == 0.0
    # The field moves the breasts upwards (MakeHuman's breast-trans-up): the front of the chest
    # (the body spans y -0.82 .. 0.85 m), nothing else.
    identity = _identity(gender=0.0, cupsize=0.85, weight=0.85)
    rest = morph(assets, identity)
    fields = tissue_fields(assets, rest, large)
    basis = fields.bases[fields.names.index("breast_lift")]
    moved = np.linalg.norm(basis, axis=1) > 0.5
    chest = rest[moved]
    assert basis[moved, 1].mean() > 0.5 and 0.1 < chest[:, 1].min() and chest[:, 1].max() < 0.5
    assert chest[:, 2].mean() > np.median(rest[:BODY_VERTICES, 2])


def test_deep_elbow_flexion_squeezes_more_arm_fat_out(assets):
    lean, heavy = soft_tissue(_identity(weight=0.2, gender=0.0)), soft_tissue(_identity(weight=0.9, gender=0.0))
    fold = [field_weights(t, BENT)["elbow_fold_l"] for t in (lean, heavy)]
    assert 0.0 < fold[0] < fold[1] and fold[1] - fold[0] > 0.006
    # Its region is the left elbow's flanks: near the elbow cube, none on the right arm.
    fields = tissue_fields(assets, assets.vertices, heavy)
    moved = np.linalg.norm(fields.bases[fields.names.index("elbow_fold_l")], axis=1) > 0.3
    elbow = assets.joint_cube_centres(assets.vertices)["joint-l-elbow"]
    assert moved.any() and np.linalg.norm(assets.vertices[moved] - elbow, axis=1).max() < 0.12


def test_shoulder_blade_tissue_bunches_on_the_back_with_raised_arms(assets):
    lean, heavy = soft_tissue(_identity(weight=0.2, muscle=0.3)), soft_tissue(_identity(weight=0.9, muscle=0.8))
    bunch = [field_weights(t, RAISED)["scapula_l"] for t in (lean, heavy)]
    assert 0.0 < bunch[0] < bunch[1] and field_weights(heavy, REST)["scapula_l"] == 0.0
    fields = tissue_fields(assets, assets.vertices, heavy)
    basis = fields.bases[fields.names.index("scapula_l")]
    moved = np.linalg.norm(basis, axis=1)[:BODY_VERTICES] > 0.5
    body = assets.vertices[:BODY_VERTICES]
    # Outwards on the back (-z) of the left upper trunk (up to the spine, where both sides blend).
    assert basis[:BODY_VERTICES][moved, 2].mean() < -0.5 and body[moved, 0].min() > -0.01
    assert body[moved, 2].max() < np.median(body[:, 2])


def _self_intersecting_faces(vertices: np.ndarray) -> int:
    mesh_set = pymeshlab.MeshSet()
    mesh_set.add_mesh(pymeshlab.Mesh(vertices[:BODY_VERTICES], body_triangles()))
    mesh_set.apply_filter("compute_selection_by_self_intersections_per_face")
    return mesh_set.current_mesh().selected_face_number()


def self_intersections_with_and_without(assets, monkeypatch, seed: int, build: dict, names: tuple[str, ...],
                                        poses) -> list[tuple[int, int]]:
    """Self-intersecting faces of a drawn subject of macro values ``build`` posed in each pose of
    ``poses(rig, rng)``, with every field and with the fields named (by prefix) in ``names`` off."""
    rng = np.random.default_rng(seed)
    drawn = subject_body(assets, rng)
    identity = replace(drawn.identity, **build)
    rest = morph(assets, identity)
    rig = build_rig(assets, rest, drawn.rig.rig, drawn.joint_offsets)
    weights = weight_matrix(assets, rig)
    off = tuple(replace(f, magnitude=lambda t: 0.0) if f.name.startswith(names) else f for f in FIELDS)
    out = []
    for pose in poses(rig, rng):
        counts = []
        for fields in (FIELDS, off):
            monkeypatch.setattr(soft_tissue_module, "FIELDS", fields)
            counts.append(_self_intersecting_faces(pose_body(assets, identity, rest, rig, weights, pose).vertices))
        out.append((counts[0], counts[1]))
    return out


def test_new_fields_hardly_add_self_intersections(assets, monkeypatch):
    # A heavy woman (the largest breast, elbow and shoulder-blade fields) in a bent-elbow and a
    # raised-arm pose: the body posed with every field against the same without the three.
    counts = self_intersections_with_and_without(
        assets, monkeypatch, 11, {"weight": 0.9, "gender": 0.0, "cupsize": 0.85, "muscle": 0.6},
        ("breast_lift", "scapula_", "elbow_fold_"),
        lambda rig, rng: [random_pose(rig, rng, kind, kind) for kind in ("bent-elbows", "raised-arms")])
    for with_all, without in counts:
        assert with_all <= 1.1 * without + 10, counts


def _write_truth(folder: Path, assets, identities, scans: dict[str, tuple[str, dict]]) -> list[np.ndarray]:
    """A truth folder with just what the figure reads; returns the subjects' rest meshes."""
    (folder / "truth" / "subjects").mkdir(parents=True)
    (folder / "truth" / "scans").mkdir(parents=True)
    rests = []
    for k, identity in enumerate(identities):
        rest = morph(assets, identity)
        rests.append(rest)
        values = identity.as_dict()
        with h5py.File(folder / "truth" / "subjects" / f"s{k:02d}.h5", "w") as h5:
            h5["identity/names"] = np.array(list(values), dtype=h5py.string_dtype())
            h5["identity/values"] = np.array(list(values.values()))
            h5["rest_hm08_body"] = rest[:BODY_VERTICES].astype(np.float32)
    for scan_id, (pose_name, angles) in scans.items():
        k = int(scan_id[1:3])
        try:
            weights = pose_dependent_offsets(assets, identities[k], angles, rests[k])[1]
        except KeyError:  # an older world's angles: no weights of this version to record
            weights = {}
        with h5py.File(folder / "truth" / "scans" / f"{scan_id}.h5", "w") as h5:
            h5.attrs["pose_name"] = pose_name
            h5["pose/angle_names"] = np.array(list(angles), dtype=h5py.string_dtype())
            h5["pose/angles"] = np.array(list(angles.values()))
            h5["pose/target_names"] = np.array(list(weights), dtype=h5py.string_dtype())
            h5["pose/target_weights"] = np.array(list(weights.values()), dtype=float)
    return rests


def test_identity_pose_dependent_figure_recomputed(tmp_path, assets):
    identities = [_identity(muscle=0.2, weight=0.3, gender=0.0), _identity(muscle=0.85, weight=0.8, gender=1.0)]
    rests = _write_truth(tmp_path, assets, identities,
                         {"s00_standing": ("standing", REST), "s00_seated": ("seated", SEATED),
                          "s01_bent": ("pose02-bent-elbows", BENT)})
    figures = identity_pose_dependent_figures(tmp_path, assets)
    assert figures["identity_pose_dependent_n_poses"] == 2
    # With two subjects each one's distance from their mean is half their difference.
    source, arm = arm_vertices(assets)
    squared, squared_arm, biceps, targets = [], [], [], []
    for angles in (SEATED, BENT):
        a, b = (pose_dependent_offsets(assets, i, angles, r)[0][source] for i, r in zip(identities, rests))
        half = np.sum(((a - b) / 2) ** 2, axis=1)
        squared.append(half.mean())
        squared_arm.append(half[arm].mean())
        # One field alone (both sides), and the MakeHuman targets: the offsets without the fields.
        tissue = [soft_tissue(i) for i in identities]
        fields = [tissue_fields(assets, r, t) for r, t in zip(rests, tissue)]
        own = [sum(field_weights(t, angles)[n] * f.bases[f.names.index(n)][source] for n in ("biceps_l", "biceps_r"))
               for t, f in zip(tissue, fields)]
        biceps.append(np.sum(((own[0] - own[1]) / 2) ** 2, axis=1).mean())
        plain = [o - soft_tissue_offsets(f, t, angles)[0][source] for o, f, t in zip((a, b), fields, tissue)]
        targets.append(np.sum(((plain[0] - plain[1]) / 2) ** 2, axis=1).mean())
    assert figures["identity_pose_dependent_rms_mm"] == pytest.approx(1e3 * np.sqrt(np.mean(squared)), rel=1e-9)
    assert figures["identity_pose_dependent_rms_mm_arm"] == pytest.approx(1e3 * np.sqrt(np.mean(squared_arm)),
                                                                          rel=1e-9)
    assert figures["identity_pose_dependent_rms_mm_arm"] > 1.0
    by_field = figures["identity_pose_dependent_by_field"]
    assert by_field["biceps"] == pytest.approx(1e3 * np.sqrt(np.mean(biceps)), rel=1e-9) and by_field["biceps"] > 0.5
    assert by_field["targets"] == pytest.approx(1e3 * np.sqrt(np.mean(targets)), rel=1e-9)
    assert "biceps_l" not in by_field and by_field["chin"] == 0.0     # no neck flexion in these poses
    by_kind = figures["identity_pose_dependent_by_kind"]
    assert set(by_kind) == {"seated", "bent-elbows"}
    assert by_kind["seated"]["rms_mm"] == pytest.approx(1e3 * np.sqrt(squared[0]), rel=1e-9)
    assert by_kind["bent-elbows"] == {"rms_mm": pytest.approx(1e3 * np.sqrt(squared[1]), rel=1e-9), "n_poses": 1}
    regions = figures["identity_pose_dependent_by_region"]
    assert sum(r["share"] for r in regions.values()) == pytest.approx(1.0)
    assert sum(r["vertex_fraction"] for r in regions.values()) == pytest.approx(1.0)
    # No field acts on the head, hands or feet in these poses (no neck flexion): they only dilute.
    assert max(regions[r]["share"] for r in ("head_neck", "hands", "feet")) < 0.01
    assert regions["head_neck"]["vertex_fraction"] > 0.1


def test_identity_pose_dependent_figure_holds_in_posed_space(tmp_path, assets):
    # The figure compares offsets in rest space; posed, each vertex's offset turns with its
    # blended bone rotation, which differs between the subjects' rigs only: the identity part
    # of the posed deformation, DQS(rest + offsets) - DQS(rest), is nearly the same size.
    identities = [_identity(muscle=0.2, weight=0.25, gender=0.0, cupsize=0.8),
                  _identity(muscle=0.9, weight=0.85, gender=1.0)]
    rests = [morph(assets, i) for i in identities]
    rigs = [build_rig(assets, r, "default") for r in rests]
    pose = anatomical_pose(rigs[0], "pose02-any", {"elbow_flex_l": 80.0, "shoulder_raise_r": 100.0,
                                                    "shoulder_flex_l": 50.0, "spine_twist": 20.0,
                                                    "neck_twist": -30.0, "spine_flex": 15.0})
    angles = joint_angles(rigs[0], pose.local_matrices(rigs[0]))
    _write_truth(tmp_path, assets, identities, {"s00_pose02-any": ("pose02-any", angles)})
    figure = identity_pose_dependent_figures(tmp_path, assets)["identity_pose_dependent_rms_mm"]
    source, _ = arm_vertices(assets)
    posed = []
    for identity, rest, rig in zip(identities, rests, rigs):
        offsets = pose_dependent_offsets(assets, identity, angles, rest)[0]
        weights, transforms = weight_matrix(assets, rig), skinning_transforms(rig, pose.local_matrices(rig))
        posed.append((dual_quaternion_skinning(rest + offsets, weights, transforms)
                      - dual_quaternion_skinning(rest, weights, transforms))[source])
    in_posed_space = 1e3 * np.sqrt(np.mean(np.sum(((posed[0] - posed[1]) / 2) ** 2, axis=1)))
    assert figure > 2.0 and in_posed_space == pytest.approx(figure, rel=0.1)


def test_picture_of_two_identities_is_a_png(tmp_path, assets):
    # Two subjects, each standing and seated, scanned coarsely.
    preset = Preset("pair", (), 2, replace(ScannerConfig(), edge_m=0.02, surface_samples_per_m2=60_000.0))
    build_world(tmp_path / "w", preset, seed=4, assets=assets, progress=False)
    out = soft_tissue_picture(tmp_path / "w", tmp_path / "pictures" / "soft_tissue.png", assets)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    figures = identity_pose_dependent_figures(tmp_path / "w", assets)
    assert figures["identity_pose_dependent_n_poses"] == 2 and figures["identity_pose_dependent_rms_mm"] > 0.5


def test_fat_fields_spread_further_on_more_fat(assets):
    rest = assets.vertices
    lean, heavy = soft_tissue(_identity(weight=0.15)), soft_tissue(_identity(weight=0.9))
    k = [f.name for f in FIELDS].index("buttock_l")
    support = [int((np.linalg.norm(tissue_fields(assets, rest, t).bases[k], axis=1) > 0.1).sum())
               for t in (lean, heavy)]
    assert support[1] > 1.15 * support[0]
    # Muscle fields keep their shape: only their size follows the build.
    b = [f.name for f in FIELDS].index("biceps_l")
    assert np.array_equal(tissue_fields(assets, rest, lean).bases[b], tissue_fields(assets, rest, heavy).bases[b])


def test_a_world_built_by_another_soft_tissue_is_refused(tmp_path, assets):
    identities = [_identity(muscle=0.2), _identity(muscle=0.8)]
    _write_truth(tmp_path, assets, identities, {"s01_bent": ("pose02-bent-elbows", BENT)})
    assert identity_pose_dependent_figures(tmp_path, assets)["identity_pose_dependent_n_poses"] == 1
    with h5py.File(tmp_path / "truth" / "scans" / "s01_bent.h5", "r+") as h5:
        names = [n.decode() for n in h5["pose/target_names"][()]]
        h5["pose/target_weights"][names.index("soft_tissue/biceps_l")] += 1e-3     # another biceps
    with pytest.raises(ScanfitError, match="s01_bent.h5: its pose-dependent target weights are not this"):
        identity_pose_dependent_figures(tmp_path, assets)


def test_a_world_without_the_soft_tissue_angles_is_refused(tmp_path, assets):
    identities = [_identity(muscle=0.2), _identity(muscle=0.8)]
    old = {k: v for k, v in SEATED.items() if not k.startswith(("spine_bend", "neck"))}
    _write_truth(tmp_path, assets, identities, {"s00_seated": ("seated", old)})
    with pytest.raises(ScanfitError, match="rebuild it"):
        identity_pose_dependent_figures(tmp_path, assets)
