"""The 73 CAESAR landmarks on the template: names, symmetry, surface, anatomy."""
from __future__ import annotations

import numpy as np
import pytest

from scanfit.body import landmarks as lm
from scanfit.body.landmark_placement import mirror_markers
from scanfit.body.landmark_rules import hm08_landmarks
from scanfit.geometry import mesh
from scanfit.io.assets import default_assets


@pytest.fixture(scope="module")
def assets():
    return default_assets()


@pytest.fixture(scope="module")
def template(template_bundle):
    return template_bundle.template


@pytest.fixture(scope="module")
def p(template):
    """name -> (3,) marker position on the rest-pose template."""
    pos = template.markers.positions(template.vertices)
    return dict(zip(template.markers.names, pos))


def test_names():
    names = lm.CAESAR_LANDMARKS
    assert len(names) == 73 and len(set(names)) == 73
    assert names[0] == "Sellion" and names[-1] == "Crotch"
    assert "Waist, Preferred, Post." in names and "Rt. Thelion/Bustpoint" in names
    assert sum(n.startswith("Rt. ") for n in names) == sum(n.startswith("Lt. ") for n in names) == 32


def test_mirror_pairing():
    mi = lm.mirror_indices()
    np.testing.assert_array_equal(mi[mi], np.arange(73))
    names = lm.CAESAR_LANDMARKS
    assert names[mi[names.index("Rt. Gonion")]] == "Lt. Gonion"
    assert lm.mirror_name("Nuchale") == "Nuchale"
    assert {names[i] for i in np.nonzero(mi == np.arange(73))[0]} == {
        "Sellion", "Supramenton", "Nuchale", "Suprasternale", "Substernale", "Cervicale",
        "10th Rib Midspine", "Waist, Preferred, Post.", "Crotch"}


def test_markers_are_on_the_surface(template, assets):
    m = template.markers
    assert m.names == lm.CAESAR_LANDMARKS
    assert m.face.dtype == np.int64 and m.face.min() >= 0 and m.face.max() < len(template.faces)
    assert m.bary.min() >= 0 and np.allclose(m.bary.sum(1), 1.0)
    pos = m.positions(template.vertices)
    closest, _, _ = mesh.closest_points(template.vertices, template.faces, pos)
    assert np.linalg.norm(closest - pos, axis=1).max() < 1e-9
    # And close to the full-resolution HM08 points they were found as (left side and midline).
    truth = hm08_landmarks(assets)
    err = np.array([np.linalg.norm(pos[m.index(n)] - x) for n, x in truth.items()])
    assert err.max() < 0.005


def test_left_right_mirror(template, p):
    for name in lm.CAESAR_LANDMARKS:
        other = p[lm.mirror_name(name)]
        assert np.linalg.norm(other * [-1, 1, 1] - p[name]) < 1e-3, name
    for name in lm.CAESAR_LANDMARKS:
        if name.startswith("Lt. "):
            assert p[name][0] > 0, name  # the body's left is +x
        elif not name.startswith("Rt. "):
            assert p[name][0] == 0, name


def test_head_and_neck(p):
    assert p["Sellion"][1] > p["Lt. Infraorbitale"][1] > p["Supramenton"][1]
    assert p["Lt. Tragion"][1] > p["Lt. Gonion"][1] + 0.04  # jaw angle well below the ear
    assert p["Lt. Tragion"][2] < p["Lt. Gonion"][2] < p["Supramenton"][2] - 0.05
    assert p["Sellion"][2] > p["Lt. Tragion"][2] + 0.05  # ears well behind the nasal root
    assert p["Lt. Tragion"][0] > p["Lt. Infraorbitale"][0] + 0.03
    assert p["Supramenton"][1] > p["Suprasternale"][1]
    assert p["Nuchale"][2] < 0 < p["Suprasternale"][2]
    assert p["Sellion"][1] > p["Nuchale"][1] > p["Cervicale"][1] > p["Suprasternale"][1]


def test_torso(p):
    assert p["Lt. Acromion"][0] > p["Lt. Clavicale"][0] + 0.1
    assert p["Lt. Acromion"][1] > p["Lt. Axilla, Ant."][1]
    assert p["Lt. Axilla, Ant."][2] > p["Lt. Axilla, Post."][2] + 0.05
    assert p["Suprasternale"][1] > p["Substernale"][1] > p["10th Rib Midspine"][1]
    assert p["Lt. Thelion/Bustpoint"][2] > p["Lt. 10th Rib"][2]
    assert p["Lt. 10th Rib"][1] > p["Lt. Iliocristale"][1] > p["Lt. Trochanterion"][1] > p["Crotch"][1]
    assert p["Lt. ASIS"][2] > 0 > p["Lt. PSIS"][2]
    assert p["Lt. Trochanterion"][0] > p["Lt. ASIS"][0]
    assert p["Lt. Iliocristale"][0] > p["Lt. PSIS"][0]


def test_arm(template, assets, p):
    for name in ("Olecranon", "Humeral Lateral Epicn", "Humeral Medial Epicn", "Radiale"):
        assert np.linalg.norm(p["Lt. " + name] - assets.joint_cube_centres()["joint-l-elbow"]) < 0.06
    # Lateral epicondyle on the outer side of the abducted arm, medial on the inner side.
    assert p["Lt. Humeral Lateral Epicn"][1] > p["Lt. Humeral Medial Epicn"][1]
    # Hand breadth across the knuckles, wrist breadth across the styloids: a few centimetres.
    assert 0.04 < np.linalg.norm(p["Lt. Metacarpal-Phal. II"] - p["Lt. Metacarpal-Phal. V"]) < 0.12
    assert 0.03 < np.linalg.norm(p["Lt. Radial Styloid"] - p["Lt. Ulnar Styloid"]) < 0.08
    # Dactylion is the hand's lowest point when the arm hangs with the hand in line: the farthest
    # hand point along the hand's long axis (wrist to middle-finger knuckle).
    joints = assets.joint_cube_centres()
    hang = joints["joint-l-finger-3-1"] - joints["joint-l-hand"]
    hang /= np.linalg.norm(hang)
    weights = assets.skinning_weights("game_engine")
    hand_bones = [b for b in weights if b.endswith("_l") and b.startswith(
        ("hand", "thumb", "index", "middle", "ring", "pinky"))]
    hand = np.isin(template.source_vertex, np.concatenate([weights[b][0] for b in hand_bones]))
    reach = template.vertices[hand] @ hang
    assert p["Lt. Dactylion"] @ hang > reach.max() - 0.005


def test_leg_and_foot(template, assets, p):
    assert p["Lt. Femoral Lateral Epicn"][0] > p["Lt. Femoral Medial Epicn"][0] + 0.05
    assert p["Lt. Knee Crease"][2] < min(p["Lt. Femoral Lateral Epicn"][2], p["Lt. Femoral Medial Epicn"][2])
    assert p["Lt. Lateral Malleolus"][0] > p["Lt. Medial Malleolus"][0] + 0.04
    assert p["Lt. Medial Malleolus"][1] > p["Lt. Sphyrion"][1]
    assert p["Lt. Metatarsal-Phal. V"][0] > p["Lt. Metatarsal-Phal. I"][0] + 0.06
    assert p["Lt. Digit II"][2] > p["Lt. Metatarsal-Phal. I"][2] > p["Lt. Calcaneous, Post."][2]
    # Digit II is the most anterior point of the foot.
    weights = assets.skinning_weights("game_engine")
    foot = np.isin(template.source_vertex, np.concatenate([weights[b][0] for b in ("foot_l", "ball_l")]))
    assert p["Lt. Digit II"][2] > template.vertices[foot, 2].max() - 0.003
    below_ankle = template.vertices[:, 1] < assets.joint_cube_centres()["joint-l-ankle"][1]
    assert p["Lt. Calcaneous, Post."][2] < template.vertices[foot & below_ankle, 2].min() + 0.003
    ground = template.vertices[:, 1].min()
    for name in ("Metatarsal-Phal. I", "Metatarsal-Phal. V", "Calcaneous, Post.", "Digit II"):
        assert p["Lt. " + name][1] < ground + 0.05, name


def test_mirror_markers_round_trip(template):
    m = template.markers
    face, bary = mirror_markers(template, m.face, m.bary)
    face2, bary2 = mirror_markers(template, face, bary)
    np.testing.assert_array_equal(face2, m.face)
    np.testing.assert_allclose(bary2, m.bary)
