"""Marker IK on synthetic subjects made with our own FK: exact recovery, robustness, Jacobians."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scanfit.body.skeleton import Skeleton, forward_kinematics, joint_centres
from scanfit.body.skinning import rigid_points
from scanfit.io.assets import MakeHumanAssets
from scanfit.learning import ik, ik_energy, joint_regressor, levenberg_marquardt, marker_model

# Priors too weak to bias an exact fit; the quaternion gauge is kept.
LOOSE = ik.IkSettings(use_prior=False, offset_sigma_m=1e3, pose_sigma_rad=1e3, clavicle_sigma_rad=1e3,
                      carrying_sigma_rad=1e3, bone_sigma_rel=1e3, tolerance=1e-12, max_iterations=60, min_markers=10)


@pytest.fixture(scope="module")
def skel() -> Skeleton:
    return Skeleton.from_assets(MakeHumanAssets())


def rest_centres(skel: Skeleton, b: np.ndarray) -> np.ndarray:
    return joint_centres(forward_kinematics(skel, skel.zero_pose()[None], b))[0]


@pytest.fixture(scope="module")
def world(skel):
    """Two markers on every joint that may carry markers, a regressor of the joints from
    synthetic bodies, and a subject in five poses with bones 5 % longer than the template's."""
    rng = np.random.default_rng(0)
    carriers = [j for j, n in enumerate(skel.joint_names) if n not in marker_model._NO_MARKERS]
    joint = np.repeat(carriers, 2)
    offsets = rng.normal(0.0, 0.06, (len(joint), 3))
    rest = rest_centres(skel, skel.rest_bones())[joint] + offsets
    # Regressor training: each body's markers and joints at the zero pose, random bones.
    joints = tuple(dict.fromkeys(skel.cube_names))
    rows = [skel.cube_names.index(c) for c in joints]
    bodies = [skel.rest_bones() * rng.uniform(0.9, 1.1) for _ in range(30)]
    landmarks = np.stack([rest_centres(skel, b)[joint] + offsets * b[0] / skel.rest_bones()[0] for b in bodies])
    centres = np.stack([rest_centres(skel, b)[rows] for b in bodies])
    support = joint_regressor.regressor_support(skel, joint, rest, joints, 6)
    weights = joint_regressor.fit_joint_regressor(landmarks, centres, support, 1e-3)
    rms = joint_regressor.cross_validated_rms(landmarks, centres, support, 1e-3)
    regressor = joint_regressor.JointRegressor(joints, weights, landmarks, centres, 1e-3, rms)
    model = marker_model.MarkerModel(joint, regressor)

    b = skel.rest_bones() * 1.05
    b[[k for k, n in enumerate(skel.bone_dof_names) if n.endswith("carrying")]] = [0.05, -0.03, 0.02, -0.04]
    q = rng.normal(0.0, 0.25, (5, skel.n_pose_dofs))
    q[0, 7:] = 0.0  # the standard scan stands in the dress pose
    q[:, :3] = rng.normal(0.0, 0.1, (5, 3))
    q[:, 3:7] = rng.normal(0.0, 0.2, (5, 4))
    l_true = offsets * 1.05
    measured = rigid_points(forward_kinematics(skel, q, b), joint, l_true)
    return {"model": model, "rest": rest, "b": b, "q": q, "measured": measured}


def fit(skel, w, measured, settings=LOOSE, standard=None):
    return ik.fit_skeleton(skel, w["model"], w["rest"], measured, standard, settings)


def test_recovers_bones_and_poses_without_noise(skel, world):
    """Markers fit exactly; bones and joints come back to within 0.5 mm (the pelvis's tilt is
    pinned only by the waist's bone direction and the hips' symmetry, so convergence along
    it is slow)."""
    result = fit(skel, world, world["measured"])
    assert result.rms_m.max() < 1e-5 and (result.status == ik.USED).all()
    np.testing.assert_allclose(result.bones, world["b"], atol=5e-4)
    truth = joint_centres(forward_kinematics(skel, world["q"], world["b"]))
    np.testing.assert_allclose(result.joint_centres, truth, atol=5e-4)


def test_missing_markers_are_allowed(skel, world):
    measured = world["measured"].copy()
    measured[1, 20:25] = np.nan
    result = fit(skel, world, measured)
    assert (result.status[1, 20:25] == ik.ABSENT).all() and np.isnan(result.residuals[1, 20:25]).all()
    np.testing.assert_allclose(result.bones, world["b"], atol=5e-4)


SWAP_SETTINGS = ik.IkSettings(min_markers=10)


@pytest.fixture(scope="module")
def clean_fit(skel, world):
    """The unaltered subject fitted with the prior (shared by the swap cases: fits are slow)."""
    return fit(skel, world, world["measured"], SWAP_SETTINGS, standard=0)


@pytest.mark.parametrize("scan", [0, 2], ids=["standard", "other"])
def test_swapped_marker_pair_is_rejected(skel, world, clean_fit, scan):
    """Two far-apart markers with their names swapped in one scan, the standard one (whose
    landmarks also make the eq. 9 prior) or another, move no joint centre by more than 10 mm,
    and both are flagged as rejected."""
    left, right = (skel.index(n) for n in ("wrist_l", "ankle_r"))
    a = int(np.flatnonzero(world["model"].marker_joint == left)[0])
    c = int(np.flatnonzero(world["model"].marker_joint == right)[0])
    swapped = world["measured"].copy()
    swapped[scan, [a, c]] = swapped[scan, [c, a]]
    result = fit(skel, world, swapped, SWAP_SETTINGS, standard=0)
    assert (result.status[scan, [a, c]] == ik.REJECTED).all()
    assert np.linalg.norm(result.joint_centres - clean_fit.joint_centres, axis=2).max() < 0.010


def test_inconsistent_landmarks_flags_a_swapped_pair_only(skel, world):
    """On a moved and scaled copy of the rest markers nothing is flagged; swapping a wrist and
    an ankle marker flags exactly that pair."""
    rot = Rotation.from_rotvec([0.1, 0.5, -0.2]).as_matrix()
    scan = 1.05 * world["rest"] @ rot.T + [0.3, 0.9, -0.1]
    assert not ik.inconsistent_landmarks(world["rest"], scan, 0.1).any()
    pair = [int(np.flatnonzero(world["model"].marker_joint == skel.index(n))[0]) for n in ("wrist_l", "ankle_r")]
    scan[pair] = scan[pair[::-1]]
    assert np.flatnonzero(ik.inconsistent_landmarks(world["rest"], scan, 0.1)).tolist() == sorted(pair)


def test_check_scan_refuses_too_few_markers():
    markers = np.full((73, 3), np.nan)
    markers[:12] = 0.0
    assert "only 12 markers" in ik.check_scan(markers, ik.IkSettings(min_markers=30))
    assert ik.check_scan(np.zeros((73, 3)), ik.IkSettings()) is None


def test_regressor_refits_without_missing_landmarks(world):
    r = world["model"].regressor
    body = r.train_landmarks[3]
    usable = np.ones(len(body), dtype=bool)
    usable[np.flatnonzero(r.weights[0])[0]] = False
    partial, ok = r.predict(body, usable)
    assert ok.all()
    refit = joint_regressor.fit_joint_regressor(r.train_landmarks, r.train_centres, (r.weights != 0) & usable,
                                                r.noise_m)
    np.testing.assert_allclose(partial, refit @ body, atol=1e-9)
    assert (refit[:, ~usable] == 0).all()
    np.testing.assert_allclose(r.weights.sum(axis=1), 1.0)


def noisy_problem(skel, world, n_scans, standard):
    """A problem on the first scans' noisy markers, eq. 9 targets spread over them, and a
    state x away from the truth."""
    rng = np.random.default_rng(1)
    model = world["model"]
    measured = world["measured"][:n_scans] + rng.normal(0, 0.01, world["measured"][:n_scans].shape)
    rows, targets, sigmas, _ = ik._prior_targets(skel, model.regressor, measured[0],
                                                 np.ones(len(measured[0]), bool), 0.003)
    assert len(rows) == len(model.regressor.joints)
    problem = ik_energy.Problem(skel, model.marker_joint, measured, world["rest"] * 0.1, ik.IkSettings(),
                          np.arange(len(rows)) % n_scans, rows, targets, sigmas,
                          *ik.bone_prior(skel, 1.02, 0.15), standard)
    x = problem.join(world["b"], world["q"][:n_scans] + rng.normal(0, 0.05, (n_scans, skel.n_pose_dofs)),
                     rng.normal(0, 0.05, (len(model.marker_joint), 3)))
    return problem, x, rng


@pytest.mark.parametrize("standard", [1, None], ids=["standard", "no_standard"])
def test_block_step_equals_the_dense_solve(skel, world, standard):
    """The damped normal equations solved scan block by scan block (Schur complement) give
    the dense solution, over all unknowns and over the poses alone."""
    problem, x, _ = noisy_problem(skel, world, 4, standard)
    active = np.ones(problem.measured.shape[:2], dtype=bool)
    terms = ik_energy.terms(problem, x, active)
    n_b, n_q = skel.n_bone_dofs, skel.n_pose_dofs
    poses_only = np.zeros(len(x), dtype=bool)
    poses_only[n_b:n_b + 4 * n_q] = True
    for free in (np.ones(len(x), dtype=bool), poses_only):
        blocks, shared = levenberg_marquardt.pose_blocks(problem, free)
        assert len(blocks) == (3 if standard is not None else 4)
        jac = terms.jac[:, free]
        h, g = (jac.T @ jac).tocsr(), jac.T @ terms.r
        dense = h.toarray() + 0.01 * np.diag(h.diagonal() + 1e-9)
        expected = np.linalg.solve(dense, -g)
        step = levenberg_marquardt.damped_step(h, g, 0.01, blocks, shared)
        assert np.abs(step - expected).max() < 1e-9 * np.abs(expected).max()


def test_jacobian_matches_finite_differences(skel, world):
    problem, x, rng = noisy_problem(skel, world, 2, 0)
    measured = problem.measured
    # The standard scan's forearms and elbows beyond their ranges, so that those rows count.
    low, high = ik_energy.joint_ranges(skel)
    names = skel.pose_dof_names
    n_b = skel.n_bone_dofs
    for name, value in (("forearm_l.twist", high), ("forearm_r.twist", low), ("elbow_l.flexion", low)):
        k = names.index(name)
        x[n_b + k] = value[k] + np.sign(value[k]) * 0.3
    active = np.ones(measured.shape[:2], dtype=bool)
    terms = ik_energy.terms(problem, x, active)
    h = 1e-6
    # Every bone DOF, every pose DOF of the standard scan, the other scan's clavicles (held
    # near the standard's), a sample of the offsets.
    n_b, n_q = skel.n_bone_dofs, skel.n_pose_dofs
    clavicles = [n_b + n_q + k for k, n in enumerate(skel.pose_dof_names) if n.startswith("clavicle")]
    cols = np.concatenate([np.arange(n_b + n_q), clavicles,
                           rng.choice(np.arange(n_b + 2 * n_q, len(x)), 12, replace=False)])
    eye = np.eye(len(x))
    numeric = np.stack([(ik_energy.terms(problem, x + h * eye[k], active).r
                         - ik_energy.terms(problem, x - h * eye[k], active).r) / (2 * h) for k in cols], axis=1)
    analytic = terms.jac.toarray()[:, cols]
    assert np.abs(analytic - numeric).max() < 1e-5 * max(1.0, np.abs(numeric).max())


def test_joint_ranges_bound_hinges_from_the_straight_limb_and_the_forearm_twist(skel):
    low, high = ik_energy.joint_ranges(skel)
    names = skel.pose_dof_names
    rest = rest_centres(skel, skel.rest_bones())
    shoulder, elbow, wrist = (rest[skel.index(n)] for n in ("shoulder_l", "elbow_l", "wrist_l"))
    u, v = elbow - shoulder, wrist - elbow
    rest_bend = np.arccos(u @ v / np.linalg.norm(u) / np.linalg.norm(v))
    k = names.index("elbow_l.flexion")
    assert np.isclose(low[k], np.radians(-15.0) - rest_bend) and np.isclose(high[k], np.radians(160.0) - rest_bend)
    assert 0.5 < rest_bend < 1.2        # the template's elbows rest bent
    k = names.index("forearm_r.twist")
    assert np.isclose(high[k], np.radians(100.0)) and np.isclose(low[k], -np.radians(100.0))
    free = [n for n, lo in zip(names, low) if not np.isfinite(lo)]
    assert "shoulder_l.twist" in free and "root.tx" in free and "hip_l.qw" in free


def test_canonical_shoulders_keep_every_marker_frame_and_the_smaller_angles(skel):
    rng = np.random.default_rng(3)
    q = rng.normal(0.0, 2.5, (40, skel.n_pose_dofs))
    q[:, :7] = 0.0
    canon = ik.canonical_shoulders(skel, q)
    before, after = (forward_kinematics(skel, p, skel.rest_bones()) for p in (q, canon))
    half_twist = [skel.index(f"shoulder{t}_{s}") for s in "lr" for t in ("", "_twist50")]
    others = [j for j in range(skel.n_joints) if j not in half_twist]
    np.testing.assert_allclose(after[:, others], before[:, others], atol=1e-12)
    cols = [skel.pose_dof_names.index(f"shoulder_{s}.{r}") for s in "lr" for r in ("elevation", "abduction", "twist")]
    assert (np.abs(canon[:, cols]) <= np.pi + 1e-12).all()
    rest_cols = np.setdiff1d(np.arange(skel.n_pose_dofs), cols)
    assert (canon[:, rest_cols] == q[:, rest_cols]).all()
    # The branch kept is the one nearer the rest pose: canonical twice is canonical once.
    np.testing.assert_allclose(ik.canonical_shoulders(skel, canon), canon, atol=1e-12)
    assert not np.allclose(after[:, half_twist], before[:, half_twist])
