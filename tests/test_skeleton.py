import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scanfit.body import skeleton as sk
from scanfit.body.rotations import quaternion_offset
from scanfit.io.assets import MakeHumanAssets


@pytest.fixture(scope="module")
def assets():
    return MakeHumanAssets()


@pytest.fixture(scope="module")
def skel(assets):
    return sk.Skeleton.from_assets(assets)


def random_state(skel, n_poses, seed=0):
    rng = np.random.default_rng(seed)
    q = 0.4 * rng.standard_normal((n_poses, skel.n_pose_dofs))
    b = skel.rest_bones() * (1 + 0.1 * rng.standard_normal(skel.n_bone_dofs))
    carrying = [i for i, n in enumerate(skel.bone_dof_names) if n.endswith(".carrying")]
    b[carrying] = 0.2 * rng.standard_normal(len(carrying))
    return q, b


def relative_error(analytic, numeric):
    return np.abs(analytic - numeric).max() / max(np.abs(numeric).max(), 1e-300)


def test_dof_counts_and_tables(skel):
    assert skel.n_joints == 27
    assert skel.n_pose_dofs == 67
    assert skel.n_bone_dofs == 19
    assert len(set(skel.pose_dof_names)) == skel.n_pose_dofs
    for j, p in enumerate(skel.parents):
        assert p < j
    for j, m in enumerate(skel.joint_mirror):
        assert skel.joint_mirror[m] == j
        assert skel.kinds[m] == skel.kinds[j]


def test_rest_pose_hits_joint_cubes(assets, skel):
    frames = sk.forward_kinematics(skel, skel.zero_pose()[None], skel.rest_bones())
    cubes = assets.joint_cube_centres()
    expected = np.stack([cubes[c] for c in skel.cube_names])
    np.testing.assert_allclose(sk.joint_centres(frames)[0], expected, rtol=0, atol=1e-15)
    # Dress frames are pure translations.
    np.testing.assert_array_equal(frames[0, :, :3, :3], np.broadcast_to(np.eye(3), (27, 3, 3)))
    carrying = [n for n in skel.bone_dof_names if n.endswith(".carrying")]
    assert all(skel.rest_bones()[skel.bone_dof_names.index(n)] == 0 for n in carrying)


def test_jacobian_matches_central_differences(skel):
    q, b = random_state(skel, 2)
    frames, dq, db = sk.forward_kinematics_jacobian(skel, q, b)
    np.testing.assert_array_equal(frames, sk.forward_kinematics(skel, q, b))
    h = 1e-5  # central differences: truncation ~h^2 = 1e-10, rounding ~1e-16/h = 1e-11
    num_q = np.zeros_like(dq)
    for k in range(skel.n_pose_dofs):
        e = np.zeros(skel.n_pose_dofs)
        e[k] = h
        num_q[:, :, k] = (sk.forward_kinematics(skel, q + e, b) - sk.forward_kinematics(skel, q - e, b)) / (2 * h)
    num_b = np.zeros_like(db)
    for k in range(skel.n_bone_dofs):
        e = np.zeros(skel.n_bone_dofs)
        e[k] = h
        num_b[:, :, k] = (sk.forward_kinematics(skel, q, b + e) - sk.forward_kinematics(skel, q, b - e)) / (2 * h)
    assert relative_error(dq, num_q) < 1e-6
    assert relative_error(db, num_b) < 1e-6


def reference_fk(skel, q, b):
    """The textbook recursion, one pose, joint and factor at a time: local frames L_j with
    dL_j/dx from the product rule over the rotation factors (scipy's rotations), then
    M_j = M_p L_j and dM_j = dM_p L_j + M_p dL_j. x = [q | b]; returns frames (P, J, 4, 4),
    dframes/dx (P, J, Q + B, 4, 4), local rotations (P, J, 3, 3) and dR/dx (P, J, Q + B, 3, 3)."""
    n_q, n_b = skel.n_pose_dofs, skel.n_bone_dofs
    frames = np.zeros((len(q), skel.n_joints, 4, 4))
    d_frames = np.zeros((len(q), skel.n_joints, n_q + n_b, 4, 4))
    rotations = np.zeros((len(q), skel.n_joints, 3, 3))
    d_rotations = np.zeros((len(q), skel.n_joints, n_q + n_b, 3, 3))
    for p, x in enumerate(np.concatenate([q, np.broadcast_to(b, (len(q), n_b))], axis=1)):
        for j, factors in enumerate(skel.rotations):
            mats, derivs = [], []                            # derivs: [(column, dR_factor)]
            for f in factors:
                if f.axis is None:
                    r, dr = quaternion_offset(x[None, list(f.dofs)])
                    mats.append(r[0])
                    derivs.append([(k, dr[0, i]) for i, k in enumerate(f.dofs)])
                else:
                    column = n_q + f.dofs[0] if f.bone else f.dofs[0]
                    axis = np.asarray(f.axis)
                    r = Rotation.from_rotvec(axis * f.scale * x[column]).as_matrix()
                    mats.append(r)
                    derivs.append([(column, f.scale * np.cross(axis, r, axisb=0, axisc=0))])   # K R
            local, d_local = np.eye(4), np.zeros((n_q + n_b, 4, 4))
            for i, group in enumerate(derivs):
                for column, dr in group:
                    d_local[column, :3, :3] += np.linalg.multi_dot([np.eye(3), *mats[:i], dr, *mats[i + 1:], np.eye(3)])
            local[:3, :3] = np.linalg.multi_dot([np.eye(3), *mats, np.eye(3)])
            for axis, k in zip(skel.offset_axes[j], skel.offset_dofs[j]):
                local[:3, 3] += axis * x[n_q + k]
                d_local[n_q + k, :3, 3] += axis
            if skel.kinds[j] == "root":
                local[:3, 3] += skel.root_position + x[:3]
                d_local[[0, 1, 2], [0, 1, 2], 3] += 1.0
            parent = skel.parents[j]
            m_p = frames[p, parent] if parent >= 0 else np.eye(4)
            d_p = d_frames[p, parent] if parent >= 0 else np.zeros_like(d_local)
            frames[p, j] = m_p @ local
            d_frames[p, j] = d_p @ local + m_p @ d_local
            rotations[p, j], d_rotations[p, j] = local[:3, :3], d_local[:, :3, :3]
    return frames, d_frames, rotations, d_rotations


def test_vectorised_fk_equals_the_reference(skel):
    """Frames, derivatives and local rotations of the batched FK equal the one-at-a-time
    recursion to 1e-12 on random poses and bones (carrying angles included)."""
    q, b = random_state(skel, 3, seed=5)
    frames, dq, db = sk.forward_kinematics_jacobian(skel, q, b)
    ref, d_ref, _, _ = reference_fk(skel, q, b)
    n_q = skel.n_pose_dofs
    np.testing.assert_allclose(frames, ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(dq, d_ref[:, :, :n_q], rtol=0, atol=1e-12)
    np.testing.assert_allclose(db, d_ref[:, :, n_q:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(sk.forward_kinematics(skel, q, b), ref, rtol=0, atol=1e-12)
    # The local rotations read the pose alone (carrying angles at zero).
    carrying = np.char.endswith(skel.bone_dof_names, ".carrying")
    _, _, rot, d_rot = reference_fk(skel, q, np.where(carrying, 0.0, b))
    np.testing.assert_allclose(sk.local_rotations(skel, q), rot, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sk.local_rotations(skel, q.reshape(3, 1, -1))[:, 0], rot, rtol=0, atol=1e-12)
    for j in range(skel.n_joints):
        r, d_r = sk.local_rotation_jacobian(skel, q, j)
        np.testing.assert_allclose(r, rot[:, j], rtol=0, atol=1e-12)
        np.testing.assert_allclose(d_r, d_rot[:, j, :n_q], rtol=0, atol=1e-12)


def test_batch_equals_one_by_one(skel):
    q, b = random_state(skel, 4, seed=1)
    batch = sk.forward_kinematics_jacobian(skel, q, b)
    for p in range(len(q)):
        single = sk.forward_kinematics_jacobian(skel, q[p:p + 1], b)
        for whole, one in zip(batch, single):
            np.testing.assert_allclose(whole[p], one[0], rtol=0, atol=1e-14)


def test_twist_frames_rotate_half_and_full(skel):
    b = skel.rest_bones()
    for side in "lr":
        for limb, dof in (("shoulder", f"shoulder_{side}.twist"), ("forearm", f"forearm_{side}.twist")):
            q = skel.zero_pose()
            q[skel.pose_dof_names.index(dof)] = 0.8
            f = sk.forward_kinematics(skel, q[None], b)[0]
            base = skel.index(f"{limb}_twist100_{side}")
            half = skel.index(f"{limb}_twist50_{side}")
            # The axis is the bone: from the twist frame's centre to the next joint's.
            child = skel.index(f"{'elbow' if limb == 'shoulder' else 'wrist'}_{side}")
            axis = f[child, :3, 3] - f[base, :3, 3]
            axis /= np.linalg.norm(axis)
            parent = skel.parents[base]  # the clavicle, or the elbow flexion frame
            for j, angle in ((half, 0.4), (base, 0.8)):
                rel = f[parent, :3, :3].T @ f[j, :3, :3]
                assert np.isclose(np.degrees(np.arccos((np.trace(rel) - 1) / 2)), np.degrees(angle))
                np.testing.assert_allclose(rel @ axis, axis, atol=1e-12)  # rotates about the bone
            angs = sk.angles(skel, q, skel.zero_pose())
            assert np.isclose(angs[half], 0.4) and np.isclose(angs[base], 0.8)


def test_left_right_share_bones_but_not_carrying_angles(skel):
    names = skel.bone_dof_names
    for j, m in enumerate(skel.joint_mirror):
        shared = [names[k] for k in skel.bone_dofs[j] if not names[k].endswith(".carrying")]
        assert shared == [names[k] for k in skel.bone_dofs[m] if not names[k].endswith(".carrying")]
    b = skel.rest_bones()
    b[names.index("elbow.offset")] *= 1.2
    b[names.index("elbow_l.carrying")] = 0.3
    f = sk.joint_centres(sk.forward_kinematics(skel, skel.zero_pose()[None], b))[0]
    length = lambda a, c: np.linalg.norm(f[skel.index(a)] - f[skel.index(c)])
    assert np.isclose(length("shoulder_l", "elbow_l"), length("shoulder_r", "elbow_r"))
    assert np.isclose(length("shoulder_l", "elbow_l"), 1.2 * skel.rest_bones()[names.index("elbow.offset")])
    # The carrying angle moves only the left wrist, outward (+x), keeping the forearm length.
    mirror = np.array([-1.0, 1.0, 1.0])
    assert f[skel.index("wrist_l"), 0] > -f[skel.index("wrist_r"), 0] + 0.01
    np.testing.assert_allclose(f[skel.index("elbow_l")], mirror * f[skel.index("elbow_r")], atol=1e-15)
    assert np.isclose(length("elbow_l", "wrist_l"), length("elbow_r", "wrist_r"))
    # Knee carrying angles, also independent, swing the ankle outward too.
    b[names.index("knee_r.carrying")] = 0.1
    f = sk.joint_centres(sk.forward_kinematics(skel, skel.zero_pose()[None], b))[0]
    assert -f[skel.index("ankle_r"), 0] > f[skel.index("ankle_l"), 0] + 0.01


def test_mirrored_pose_mirrors_the_body(skel):
    # Same angles on both sides (mirrored axes) give mirror-image joint positions.
    q = skel.zero_pose()
    for side in "lr":
        for dof, v in (("shoulder_{}.elevation", 0.5), ("shoulder_{}.abduction", 0.3),
                       ("elbow_{}.flexion", 1.0), ("knee_{}.flexion", 0.7)):
            q[skel.pose_dof_names.index(dof.format(side))] = v
    f = sk.joint_centres(sk.forward_kinematics(skel, q[None], skel.rest_bones()))[0]
    np.testing.assert_allclose(f[list(skel.joint_mirror)] * [-1, 1, 1], f, atol=1e-14)
    # Positive flexion bends: the elbow's angle closes, the ankle goes backwards.
    rest = sk.joint_centres(sk.forward_kinematics(skel, skel.zero_pose()[None], skel.rest_bones()))[0]
    w, s = skel.index("wrist_l"), skel.index("shoulder_l")
    assert np.linalg.norm(f[w] - f[s]) < np.linalg.norm(rest[w] - rest[s])
    assert f[skel.index("ankle_l"), 2] < rest[skel.index("ankle_l"), 2] - 0.1


def test_quaternion_offset_is_normalised(skel):
    q = skel.zero_pose()
    q[skel.pose_slices[skel.index("neck")]] = [3.0, 0.0, 0.0, 0.0]  # (4, 0, 0, 0) is the identity
    f = sk.forward_kinematics(skel, q[None], skel.rest_bones())[0]
    np.testing.assert_allclose(f[skel.index("neck"), :3, :3], np.eye(3), atol=1e-15)


def test_bones_from_joint_centres_recovers_bones(assets, skel):
    q, b_true = random_state(skel, 1, seed=3)
    shift = np.zeros(skel.n_pose_dofs)
    shift[:3] = [0.1, -0.2, 0.05]
    centres = sk.joint_centres(sk.forward_kinematics(skel, shift[None], b_true))[0]
    given = {c: centres[j] for j, c in enumerate(skel.cube_names)}
    np.testing.assert_allclose(skel.bones_from_joint_centres(given), b_true, atol=1e-10)
    rest = skel.bones_from_joint_centres(assets.joint_cube_centres())
    np.testing.assert_allclose(rest, skel.rest_bones(), atol=1e-12)


def test_angles_broadcast(skel):
    q, _ = random_state(skel, 3, seed=4)
    keys = q[:2] + 0.01
    d = sk.angles(skel, q[:, None], keys[None])
    assert d.shape == (3, 2, skel.n_joints)
    np.testing.assert_allclose(d[0, 1], sk.angles(skel, q[0], keys[1]))
    assert np.all(sk.angles(skel, q, q) < 1e-7)
