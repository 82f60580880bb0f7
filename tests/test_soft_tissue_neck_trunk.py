"""The soft-tissue fields of the neck, the twisting trunk and the arm brought forward, and the
joint angles that drive them (scanfit.world.soft_tissue, scanfit.world.posing.joint_angles)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from scanfit.io.assets import default_assets
from scanfit.io.population import sample_identity
from scanfit.world.poses import anatomical_pose
from scanfit.world.posing import joint_angles
from scanfit.world.rig import build_rig
from scanfit.world.soft_tissue import (
    BODY_VERTICES,
    field_weights,
    soft_tissue,
    soft_tissue_offsets,
    tissue_fields,
)
from tests.test_soft_tissue import REST, self_intersections_with_and_without

NEW = ("sternocleidomastoid_", "trapezius_", "oblique_", "pectoral_", "breast_press", "breast_fall")


@pytest.fixture(scope="module")
def assets():
    return default_assets()


@pytest.fixture(scope="module")
def rig(assets):
    return build_rig(assets, assets.vertices, "default")


def _identity(**values):
    return replace(sample_identity(np.random.default_rng(5)), **values)


def _angles(rig, **anatomical) -> dict[str, float]:
    """Driving angles (degrees) of an anatomical pose (keys of poses.JOINT_LIMITS)."""
    pose = anatomical_pose(rig, "test", anatomical)
    return {k: float(np.degrees(v)) for k, v in joint_angles(rig, pose.local_matrices(rig)).items()}


def test_new_angles_vanish_at_rest_and_follow_their_joint(rig):
    rest = _angles(rig)
    assert max(rest.values()) < 1e-6
    left = _angles(rig, neck_twist=30.0)
    right = _angles(rig, neck_twist=-30.0)
    # Seen about the trunk's vertical rather than the forward-leaning neck's own axis: a little less.
    assert 25.0 < left["neck_twist_l"] < 31.0 and left["neck_twist_r"] == 0.0
    assert right["neck_twist_r"] == pytest.approx(left["neck_twist_l"], abs=0.1) and right["neck_twist_l"] == 0.0
    trunk = _angles(rig, spine_twist=20.0)
    assert trunk["spine_twist_l"] == pytest.approx(20.0, abs=1.0) and trunk["spine_twist_r"] == 0.0
    assert trunk["neck_twist_l"] < 0.5                  # the trunk's turn is not the neck's
    assert _angles(rig, neck_flex=-20.0)["neck_extend"] == pytest.approx(20.0, abs=1.0)
    assert _angles(rig, neck_flex=30.0)["neck_flex"] == pytest.approx(30.0, abs=1.0)
    assert _angles(rig, spine_flex=-12.0)["spine_extend"] == pytest.approx(12.0, abs=1.0)
    # Flexion at the shoulder swings the arm forwards; abduction in the frontal plane does not.
    forward = _angles(rig, shoulder_flex_l=60.0)
    assert 25.0 < forward["arm_forward_l"] < 65.0 and forward["arm_forward_r"] < 1e-6
    assert _angles(rig, shoulder_raise_l=80.0)["arm_forward_l"] < 1.0
    mirrored = _angles(rig, shoulder_flex_r=60.0)
    assert mirrored["arm_forward_r"] == pytest.approx(forward["arm_forward_l"], abs=1e-6)


def test_the_trunk_and_neck_angles_are_the_same_on_either_rig(assets, rig):
    # The default rig bends the spine over four bones and the neck over three, game_engine over
    # three and one: the same pose, the same driving angles (the chest's and the head's, not
    # those of the bones that stand for game_engine's spine_03 and neck_01).
    other = build_rig(assets, assets.vertices, "game_engine")
    poses = ({"neck_flex": -20.0}, {"neck_flex": 30.0}, {"neck_twist": 30.0}, {"spine_flex": 24.0},
             {"spine_flex": -12.0}, {"spine_bend": 12.0}, {"spine_twist": 20.0})
    keys = ("neck_flex", "neck_extend", "neck_twist_l", "spine_flex", "spine_extend", "spine_bend_l",
            "spine_twist_l")
    for pose in poses:
        angles = [_angles(r, **pose) for r in (rig, other)]
        for key in keys:
            # The twist about three inclined bones tilts the head a little: within 3.5°.
            assert angles[0][key] == pytest.approx(angles[1][key], abs=3.5 if "twist" in key else 1.5), (pose, key)


def _weight(identity, angles: dict[str, float], name: str) -> float:
    return field_weights(soft_tissue(identity), REST | {k: np.radians(v) for k, v in angles.items()})[name]


def test_the_sternocleidomastoid_opposite_the_turn_works_more_on_more_muscle(assets):
    turned = {"neck_twist_l": 40.0}
    lean, strong = _identity(muscle=0.2), _identity(muscle=0.9)
    assert _weight(lean, turned, "sternocleidomastoid_l") == 0.0      # the left one turns the head right
    bulge = [_weight(i, turned, "sternocleidomastoid_r") for i in (lean, strong)]
    assert 0.0 < bulge[0] < bulge[1] and bulge[1] > 2 * bulge[0]
    fields = tissue_fields(assets, assets.vertices, soft_tissue(strong))
    basis = fields.bases[fields.names.index("sternocleidomastoid_r")]
    moved = np.linalg.norm(basis, axis=1) > 0.5
    cubes = assets.joint_cube_centres(assets.vertices)
    body = assets.vertices[moved]
    # The right side of the neck, between the neck's and the head's joint cubes, moving outwards.
    assert body[:, 0].max() < 0.0 and (basis[moved, 0] < 0).mean() > 0.9
    assert cubes["joint-neck"][1] - 0.03 < body[:, 1].min() and body[:, 1].max() < cubes["joint-head"][1] + 0.03


def _moved(assets, identity, name: str, threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    fields = tissue_fields(assets, assets.vertices, soft_tissue(identity))
    basis = fields.bases[fields.names.index(name)][:BODY_VERTICES]
    moved = np.linalg.norm(basis, axis=1) > threshold
    return assets.vertices[:BODY_VERTICES][moved], basis[moved]


def test_the_trapezius_bunches_on_top_of_the_raised_shoulder_with_muscle(assets):
    raised = {"arm_raise_l": 110.0}
    bulge = [_weight(_identity(muscle=m), raised, "trapezius_l") for m in (0.2, 0.9)]
    assert 0.0 < bulge[0] < bulge[1] and _weight(_identity(), raised, "trapezius_r") == 0.0
    body, basis = _moved(assets, _identity(muscle=0.9), "trapezius_l")
    cubes = assets.joint_cube_centres(assets.vertices)
    # The left side's slope from the neck to the shoulder, facing upwards.
    assert body[:, 0].min() > -0.01 and basis[:, 1].mean() > 0.2 and (basis[:, 1] > -0.2).mean() > 0.95
    assert body[:, 1].min() > cubes["joint-l-shoulder"][1] - 0.05


def test_the_oblique_fold_of_a_twisting_waist_grows_with_abdominal_fat(assets):
    twisted = {"spine_twist_l": 25.0}
    fold = [_weight(_identity(weight=w, gender=1.0), twisted, "oblique_l") for w in (0.15, 0.9)]
    assert 0.0 < fold[0] < fold[1] and fold[1] - fold[0] > 0.006
    assert _weight(_identity(weight=0.9), twisted, "oblique_r") == 0.0
    body, basis = _moved(assets, _identity(weight=0.9, gender=1.0), "oblique_l")
    cubes = assets.joint_cube_centres(assets.vertices)
    assert body[:, 0].min() > 0.0 and basis[:, 0].mean() > 0.4             # the left flank, outwards
    assert cubes["joint-pelvis"][1] - 0.05 < body[:, 1].min() and body[:, 1].max() < cubes["joint-spine-1"][1] + 0.1


def test_the_pectoral_bulges_on_the_front_of_the_chest_with_the_arm_forward(assets):
    forward = {"arm_forward_l": 60.0}
    bulge = [_weight(_identity(muscle=m), forward, "pectoral_l") for m in (0.2, 0.9)]
    assert 0.0 < bulge[0] < bulge[1] and _weight(_identity(), REST, "pectoral_l") == 0.0
    body, basis = _moved(assets, _identity(muscle=0.9), "pectoral_l")
    shoulder = assets.joint_cube_centres(assets.vertices)["joint-l-shoulder"]
    assert body[:, 0].min() > -0.01 and basis[:, 2].mean() > 0.5 and body[:, 2].min() > shoulder[2] + 0.02


def test_breasts_pressed_together_and_falling_forward_by_their_size(assets):
    small, large = _identity(gender=0.0, cupsize=0.2, weight=0.3), _identity(gender=0.0, cupsize=0.85, weight=0.85)
    man = _identity(gender=1.0, cupsize=0.85, weight=0.85)
    arms = {"arm_forward_l": 50.0, "arm_forward_r": 50.0}
    press = [_weight(i, arms, "breast_press") for i in (man, small, large)]
    fall = [_weight(i, {"spine_flex": 25.0}, "breast_fall") for i in (man, small, large)]
    for sizes in (press, fall):
        assert 0.0 < sizes[0] < 0.002 < sizes[1] < sizes[2] < 0.03
    assert _weight(large, REST, "breast_press") == 0.0 and _weight(large, REST, "breast_fall") == 0.0
    body, basis = _moved(assets, large, "breast_press")
    assert (body[:, 0] * basis[:, 0] < 0).mean() > 0.9                     # towards the midline
    body, basis = _moved(assets, large, "breast_fall")
    assert basis[:, 2].mean() > 0.3 and body[:, 2].min() > np.median(assets.vertices[:BODY_VERTICES, 2])


def test_the_new_fields_mirror_left_and_right(assets):
    body = assets.vertices[:BODY_VERTICES]
    mirror = cKDTree(body).query(body * [-1.0, 1.0, 1.0])[1]
    fields = tissue_fields(assets, assets.vertices)
    tissue = soft_tissue(_identity(weight=0.8, muscle=0.7, gender=0.0, cupsize=0.7))
    pose = REST | {"neck_twist_l": 0.5, "spine_twist_l": 0.3, "arm_forward_l": 0.8, "arm_raise_l": 1.2}
    flipped = {(k[:-1] + {"l": "r", "r": "l"}[k[-1]] if k.endswith(("_l", "_r")) else k): v for k, v in pose.items()}
    left, right = (soft_tissue_offsets(fields, tissue, p)[0][:BODY_VERTICES] for p in (pose, flipped))
    assert np.abs(left).max() > 5e-3
    assert np.abs(right[mirror] * [-1.0, 1.0, 1.0] - left).max() < 1e-3


def test_the_new_fields_hardly_add_self_intersections(assets, monkeypatch):
    # A heavy, muscular woman turning her head and trunk with both arms forward and one raised.
    turned = {"neck_twist": 40.0, "spine_twist": 25.0, "shoulder_flex_l": 80.0, "shoulder_flex_r": 60.0,
              "shoulder_raise_r": 60.0, "elbow_flex_l": 40.0}
    counts = self_intersections_with_and_without(
        assets, monkeypatch, 12, {"weight": 0.9, "gender": 0.0, "cupsize": 0.85, "muscle": 0.8}, NEW,
        lambda rig, rng: [anatomical_pose(rig, "turned", turned)])
    for with_all, without in counts:
        assert with_all <= 1.1 * without + 10, counts
