import numpy as np
import pytest

from scanfit.body import regions
from scanfit.body import skeleton as sk
from scanfit.body.template import triangulate_quads
from scanfit.body.template_build import build_template
from scanfit.io.assets import MakeHumanAssets


@pytest.fixture(scope="module")
def body():
    """The HM08 body itself as a stand-in template: (assets, skeleton, vertices, faces, source)."""
    assets = MakeHumanAssets()
    source = assets.body_vertices
    index = np.full(len(assets.vertices), -1)
    index[source] = np.arange(len(source))
    faces = index[triangulate_quads(assets.vertices, assets.body_faces)]
    return assets, sk.Skeleton.from_assets(assets), assets.vertices[source], faces, source


@pytest.fixture(scope="module")
def influence(body):
    assets, skel, vertices, faces, source = body
    return regions.influence_regions(vertices, faces, source, skel, assets)


def test_influence_covers_and_is_symmetric(body, influence):
    assets, skel, vertices, _, source = body
    masks, names = influence
    assert masks.shape == (len(vertices), skel.n_joints) and masks.dtype == bool
    assert names == list(skel.joint_names)
    assert masks.any(axis=1).all()
    assert masks.any(axis=0).all()
    mirror = regions.template_mirror(source, assets)
    np.testing.assert_allclose(vertices[mirror] * [-1, 1, 1], vertices, atol=1e-9)
    np.testing.assert_array_equal(masks[mirror][:, list(skel.joint_mirror)], masks)


def test_regions_follow_the_bones(body, influence):
    _, skel, vertices, _, _ = body
    masks, _ = influence
    centre = lambda name: vertices[masks[:, skel.index(name)]].mean(axis=0)
    assert centre("head")[1] > centre("neck")[1] > centre("back")[1] > centre("waist")[1]
    assert centre("wrist_l")[0] > 0.35 and centre("wrist_r")[0] < -0.35
    assert centre("ankle_l")[1] < centre("knee_l")[1] < centre("hip_l")[1]


def test_twist_regions_split_along_the_bone(body, influence):
    _, skel, vertices, _, _ = body
    masks, _ = influence
    rest = sk.joint_centres(sk.forward_kinematics(skel, skel.zero_pose()[None], skel.rest_bones()))[0]
    for upper, lower, a, b in (("shoulder_twist50_l", "shoulder_twist100_l", "shoulder_l", "elbow_l"),
                               ("forearm_twist50_r", "forearm_twist100_r", "elbow_r", "wrist_r")):
        start, end = rest[skel.index(a)], rest[skel.index(b)]
        t = (vertices - start) @ (end - start) / np.sum((end - start) ** 2)
        t_upper = t[masks[:, skel.index(upper)]]
        t_lower = t[masks[:, skel.index(lower)]]
        assert np.median(t_upper) < 0.5 < np.median(t_lower)
        # The halves overlap only through the dilation: a band around the split.
        both = masks[:, skel.index(upper)] & masks[:, skel.index(lower)]
        assert both.any() and np.all(np.abs(t[both] - 0.5) < 0.25)
    # Elevation/abduction and elbow flexion take the upper halves of their bones.
    np.testing.assert_array_equal(masks[:, skel.index("shoulder_l")], masks[:, skel.index("shoulder_twist50_l")])
    np.testing.assert_array_equal(masks[:, skel.index("elbow_l")], masks[:, skel.index("forearm_twist50_l")])


def test_deformation_regions_contain_influence_and_are_symmetric(body, influence):
    assets, skel, _, _, source = body
    masks, _ = influence
    deform, names = regions.deformation_regions(masks, skel)
    assert names == list(regions.CORRECTIVE_JOINTS)
    mirror = regions.template_mirror(source, assets)
    for k, name in enumerate(names):
        own = masks[:, skel.index(name)]
        assert np.all(deform[own, k]) and deform[:, k].sum() > own.sum()
        m = names.index(skel.joint_names[skel.joint_mirror[skel.index(name)]])
        np.testing.assert_array_equal(deform[mirror, m], deform[:, k])
    shoulder = deform[:, names.index("shoulder_twist100_l")]
    for part in ("clavicle_l", "shoulder_l", "shoulder_twist50_l", "elbow_l"):
        assert np.all(shoulder[masks[:, skel.index(part)]])


def test_regions_on_the_real_template(body):
    assets, skel, _, _, _ = body
    template = build_template(assets)
    masks, _ = regions.influence_regions(template.vertices, template.faces, template.source_vertex,
                                         skel, assets)
    np.testing.assert_array_equal(regions.template_mirror(template.source_vertex, assets), template.mirror)
    assert masks.any(axis=1).all()
    np.testing.assert_array_equal(masks[template.mirror][:, list(skel.joint_mirror)], masks)
