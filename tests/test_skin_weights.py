"""Initial enveloping weights (§4.1.2): constraints, smoothness, symmetry, twist chains (§2.2)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from scanfit.bench.skin_init import fit_pose
from scanfit.body.skeleton import forward_kinematics, joint_centres
from scanfit.body.skinning import lbs
from scanfit.geometry import mesh
from scanfit.learning import skin_weights as sw


def grid_strip(nx: int = 41, ny: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A triangulated unit-length strip, mirror-symmetric about x = 1/2.

    Returns vertices (nx * ny, 3) with vertex k = iy * nx + ix, faces, and the mirror (V,).
    """
    x, y = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 0.1, ny))
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    ix, iy = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1))
    k, left = (iy * nx + ix).ravel(), (ix < (nx - 1) // 2).ravel()
    # Diagonals mirror too: / on the left half, \ on the right.
    a = np.where(left, k, k + 1)
    b, c = np.where(left, k + 1, k + nx + 1), np.where(left, k + nx + 1, k + nx)
    d = np.where(left, k + nx, k)
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    index = np.arange(len(vertices))
    mirror = index // nx * nx + (nx - 1 - index % nx)
    return vertices, faces, mirror


def test_strip_two_overlapping_regions_give_a_smooth_monotone_transition():
    vertices, faces, mirror = grid_strip()
    x = vertices[:, 0]
    regions = np.stack([x < 0.7 + 1e-9, x > 0.3 - 1e-9], axis=1)
    umbrella = mesh.umbrella(faces)
    w = sw.initial_weights(umbrella, regions, nonnegative=False).toarray()
    assert np.all(w[~regions] == 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    # The strip is symmetric under x -> 1 - x with the regions swapped.
    np.testing.assert_allclose(w[:, 0], w[mirror, 1], atol=1e-9)
    profile = np.array([w[np.isclose(x, xi), 0].mean() for xi in np.unique(x)])
    assert np.all(np.diff(profile) <= 1e-9), "weight of the left region must fall monotonically"
    assert profile[0] == 1.0 and profile[-1] == 0.0
    assert abs(profile[len(profile) // 2] - 0.5) < 1e-9
    assert sw.umbrella_energy(umbrella, w) < sw.umbrella_energy(umbrella, sw.normalised_regions(regions))


def test_identical_regions_split_equally():
    vertices, faces, _ = grid_strip()
    x = vertices[:, 0]
    left = x < 0.7 + 1e-9
    w = sw.initial_weights(mesh.umbrella(faces), np.stack([left, left, x > 0.3 - 1e-9], axis=1)).toarray()
    # The normal equations of U² have a condition number ~1e10: the minimiser is good to ~1e-7
    # (the constraints, built in, are exact).
    np.testing.assert_allclose(w[:, 0], w[:, 1], atol=1e-6)


def test_a_region_covering_everything_is_refused():
    vertices, faces, _ = grid_strip(11, 3)
    regions = np.stack([np.ones(len(vertices), bool), vertices[:, 0] > 0.5], axis=1)
    with pytest.raises(ValueError, match="whole mesh"):
        sw.initial_weights(mesh.umbrella(faces), regions)


@pytest.fixture(scope="module")
def solved(template_bundle):
    bundle = template_bundle
    t = bundle.template
    return bundle, sw.skinning_weights(t.vertices, t.umbrella, bundle.influence, bundle.skeleton)


def test_template_weights_keep_the_constraints(solved):
    bundle, weights = solved
    t = bundle.template
    f = sw.weight_figures(weights, bundle.influence, t.mirror, bundle.skeleton.joint_mirror)
    assert weights.shape == bundle.influence.shape
    assert f["max_outside_region"] == 0.0
    assert f["max_sum_error"] < 1e-9
    assert f["min_weight"] >= 0.0 and f["max_weight"] <= 1.0 + 1e-12
    assert f["max_asymmetry"] < 1e-9


def test_template_weights_are_smoother_than_the_normalised_regions(solved):
    bundle, weights = solved
    u = bundle.template.umbrella
    before = sw.umbrella_energy(u, sw.normalised_regions(bundle.influence))
    assert sw.umbrella_energy(u, weights) < 0.1 * before


def test_twist_grows_along_the_upper_arm_and_forearm(solved):
    bundle, weights = solved
    s, w = bundle.skeleton, weights.toarray()
    centres = joint_centres(forward_kinematics(s, s.zero_pose()[None], s.rest_bones()))[0]
    for (frames, start, end, _), side in itertools.product(sw.TWIST_CHAINS.values(), ("_l", "_r")):
        cols = [s.index(f + side) for f in frames]
        a, b = centres[s.index(start + side)], centres[s.index(end + side)]
        t = (bundle.template.vertices - a) @ (b - a) / ((b - a) @ (b - a))
        chain = w[:, cols].sum(axis=1)
        twist = w[:, cols] @ sw.TWIST_FRACTIONS / np.where(chain > 0, chain, 1.0)
        on = chain > 0.5
        near, middle, far = (twist[on & (t >= lo) & (t < hi)].mean()
                             for lo, hi in ((-0.2, 0.1), (0.3, 0.45), (0.8, 1.0)))
        assert near < 0.2 < middle < 0.8 < far, (frames, near, middle, far)
        # Every frame of the chain carries real weight somewhere.
        assert w[:, cols].max(axis=0).min() > 0.5


def test_bench_pose_fit_recovers_a_pose_lbs_made(solved):
    bundle, weights = solved
    s, dress = bundle.skeleton, bundle.template.vertices
    rng = np.random.default_rng(3)
    q = s.zero_pose() + rng.normal(0, 0.15, s.n_pose_dofs)
    q[:3] = [0.3, -0.1, 0.2]
    frames = forward_kinematics(s, np.stack([q, s.zero_pose()]), s.rest_bones())
    target = lbs(dress, weights, frames[:1], frames[1])[0]
    sub = np.arange(0, len(dress), 7)
    fitted = fit_pose(s, s.rest_bones(), dress[sub], weights[sub], target[sub])
    frames = forward_kinematics(s, np.stack([fitted, s.zero_pose()]), s.rest_bones())
    assert np.abs(lbs(dress, weights, frames[:1], frames[1])[0] - target).max() < 1e-6
