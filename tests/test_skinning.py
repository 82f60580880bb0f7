import numpy as np
import pytest
import scipy.sparse as sp

from scanfit.body import skeleton as sk
from scanfit.body import skinning
from scanfit.io.assets import MakeHumanAssets

H = 1e-6  # central differences of smooth float64 maps: error ~h^2 + 1e-16/h, well under 1e-6


@pytest.fixture(scope="module")
def skel():
    return sk.Skeleton.from_assets(MakeHumanAssets())


@pytest.fixture(scope="module")
def setup(skel):
    """A small synthetic skinned point cloud: 40 points near the joints, 3 weights each."""
    rng = np.random.default_rng(0)
    n_v, n_j = 40, skel.n_joints
    rest = sk.joint_centres(sk.forward_kinematics(skel, skel.zero_pose()[None], skel.rest_bones()))[0]
    owner = rng.integers(0, n_j, n_v)
    dress = rest[owner] + 0.05 * rng.standard_normal((n_v, 3))
    cols = np.stack([owner, rng.integers(0, n_j, n_v), rng.integers(0, n_j, n_v)], 1)
    dense = np.zeros((n_v, n_j))
    np.add.at(dense, (np.repeat(np.arange(n_v), 3), cols.ravel()), rng.random(3 * n_v))
    weights = sp.csr_matrix(dense / dense.sum(1, keepdims=True))
    q = 0.4 * rng.standard_normal((2, skel.n_pose_dofs))
    b = skel.rest_bones() * (1 + 0.1 * rng.standard_normal(skel.n_bone_dofs))
    carrying = [i for i, n in enumerate(skel.bone_dof_names) if n.endswith(".carrying")]
    b[carrying] = 0.2 * rng.standard_normal(len(carrying))
    grad_out = rng.standard_normal((2, n_v, 3))
    return dress, weights, q, b, grad_out


def posed(skel, dress, weights, q, b):
    frames = sk.forward_kinematics(skel, q, b)
    dress_frames = sk.forward_kinematics(skel, skel.zero_pose()[None], b)[0]
    return skinning.lbs(dress, weights, frames, dress_frames)


def central(f, x, h=H):
    """Central-difference gradient of a scalar f at x (any shape)."""
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = h
        g[i] = (f(x + e) - f(x - e)) / (2 * h)
    return g


def relative_error(analytic, numeric):
    return np.abs(analytic - numeric).max() / np.abs(numeric).max()


def test_rest_pose_reproduces_dress(skel, setup):
    dress, weights, _, b, _ = setup
    for bones in (skel.rest_bones(), b):  # also with carrying angles: dress frames then rotate
        out = posed(skel, dress, weights, skel.zero_pose()[None], bones)
        np.testing.assert_allclose(out[0], dress, rtol=0, atol=1e-15)


def test_batch_equals_one_by_one(skel, setup):
    dress, weights, q, b, _ = setup
    batch = posed(skel, dress, weights, q, b)
    for p in range(len(q)):
        np.testing.assert_allclose(batch[p], posed(skel, dress, weights, q[p:p + 1], b)[0], atol=1e-15)


def test_rigid_weights_move_points_rigidly(skel, setup):
    dress, _, q, b, _ = setup
    joint = np.full(len(dress), skel.index("wrist_l"))
    one_hot = sp.csr_matrix((np.ones(len(dress)), (np.arange(len(dress)), joint)), shape=(len(dress), skel.n_joints))
    kin = skinning.kinematics(skel, q, b)
    local = np.einsum("mab,mb->ma", skinning.rigid_inverse(kin.dress_frames)[joint], np.c_[dress, np.ones(len(dress))])[:, :3]
    np.testing.assert_allclose(skinning.lbs(dress, one_hot, kin.frames, kin.dress_frames),
                               skinning.rigid_points(kin.frames, joint, local), atol=1e-14)


def test_vjp_matches_central_differences(skel, setup):
    dress, weights, q, b, grad_out = setup
    kin = skinning.kinematics(skel, q, b)
    g_dress, g_weights, g_q, g_b = skinning.lbs_vjp(dress, weights, kin, grad_out)

    def loss(dress=dress, data=weights.data, q=q, b=b):
        w = sp.csr_matrix((data, weights.indices, weights.indptr), shape=weights.shape)
        return np.sum(grad_out * posed(skel, dress, w, q, b))

    def loss_fixed_frames(dress=dress, data=weights.data):
        w = sp.csr_matrix((data, weights.indices, weights.indptr), shape=weights.shape)
        return np.sum(grad_out * skinning.lbs(dress, w, kin.frames, kin.dress_frames))

    assert relative_error(g_dress, central(lambda x: loss_fixed_frames(dress=x), dress)) < 1e-6
    assert relative_error(g_weights, central(lambda x: loss_fixed_frames(data=x), weights.data)) < 1e-6
    assert relative_error(g_q, central(lambda x: loss(q=x), q)) < 1e-6  # per pose: loss sums them
    assert relative_error(g_b, central(lambda x: loss(b=x), b)) < 1e-6


def test_point_jacobian_matches_central_differences(skel, setup):
    dress, weights, q, b, _ = setup
    points, w = dress[:6], weights[:6]
    kin = skinning.kinematics(skel, q, b)
    positions, d_q, d_b = skinning.lbs_point_jacobian(points, w, kin)
    np.testing.assert_allclose(positions, posed(skel, points, w, q, b), atol=1e-15)
    for k in range(skel.n_pose_dofs):
        e = np.zeros_like(q)
        e[:, k] = H  # poses are independent, so perturb DOF k in every pose at once
        num = (posed(skel, points, w, q + e, b) - posed(skel, points, w, q - e, b)) / (2 * H)
        assert np.abs(d_q[..., k] - num).max() <= 1e-6 * max(np.abs(d_q).max(), 1e-12)
    num_b = np.stack([(posed(skel, points, w, q, b + e) - posed(skel, points, w, q, b - e)) / (2 * H)
                      for e in H * np.eye(skel.n_bone_dofs)], axis=-1)
    assert relative_error(d_b, num_b) < 1e-6


def test_rigid_point_jacobian_matches_central_differences(skel, setup):
    _, _, q, b, _ = setup
    rng = np.random.default_rng(5)
    joint = rng.integers(0, skel.n_joints, 8)
    local = 0.05 * rng.standard_normal((8, 3))
    kin = skinning.kinematics(skel, q, b)
    positions, d_q, d_b, d_local = skinning.rigid_points_jacobian(kin, joint, local)

    def at(q=q, b=b, local=local):
        return skinning.rigid_points(sk.forward_kinematics(skel, q, b), joint, local)

    np.testing.assert_array_equal(positions, at())
    num_q = np.stack([(at(q=q + e) - at(q=q - e)) / (2 * H) for e in H * np.eye(skel.n_pose_dofs)], -1)
    # Each pose's points depend only on that pose's DOFs: perturbing all poses at once is exact.
    assert relative_error(d_q, num_q) < 1e-6
    num_b = np.stack([(at(b=b + e) - at(b=b - e)) / (2 * H) for e in H * np.eye(skel.n_bone_dofs)], -1)
    assert relative_error(d_b, num_b) < 1e-6
    for a in range(3):
        e = np.zeros_like(local)
        e[:, a] = H
        num = (at(local=local + e) - at(local=local - e)) / (2 * H)
        assert relative_error(d_local[..., a], num) < 1e-6
