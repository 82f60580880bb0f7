"""Marker IK with bone estimation and the joint-centre prior of Allen et al. 2006 (§4.1.1, eq. 9).

One subject at a time (:func:`fit_skeleton`): its bones are shared by all of its scans, each
scan has its own pose, and the markers' local offsets are estimated too, by minimising the
energy of :mod:`scanfit.learning.ik_energy` with Levenberg-Marquardt
(:mod:`scanfit.learning.levenberg_marquardt`): poses first (guided by joint centres placed
segment by segment), then everything; markers whose residual stays above a threshold are then
rejected (mislabelled) and the prior is re-predicted without them. The standard scan's
landmarks are checked against their neighbours before they make the prior.

Shapes: S scans of the subject, M markers (the template's), C regressed joint centres,
J joints, Q pose DOFs, B bone DOFs. Metres and radians.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from scanfit.body.skeleton import Skeleton, forward_kinematics, joint_centres, rest_joint_centres
from scanfit.errors import ScanfitError
from scanfit.geometry.similarity import fit_similarity
from scanfit.learning.ik_energy import IkSettings, Problem, terms
from scanfit.learning.joint_regressor import JointRegressor, cube_rows
from scanfit.learning.levenberg_marquardt import levenberg_marquardt
from scanfit.learning.marker_model import MarkerModel, rest_offsets

# Joints whose markers define the subject's rigid placement (the torso).
_TORSO = ("root", "waist", "back")


@dataclass
class SkeletonFit:
    """The marker IK result of one subject: its bones and a pose per scan.

    bones (B,); poses (S, Q); offsets (M, 3) local marker offsets; residuals (S, M, 3) fitted
    minus measured marker, NaN where the marker is absent; status (S, M) int8 (0 absent,
    1 used, 2 rejected as an outlier); joint_centres (S, J, 3) from the fitted b and q;
    prior_joints (C,) bool: regressed joint centres used by eq. 9 (all False without prior);
    cost: final energy; iterations: LM iterations over all rounds; converged: the last solve
    met the tolerance; rms_m (S,) RMS of the used markers' residuals per scan.
    """

    bones: np.ndarray
    poses: np.ndarray
    offsets: np.ndarray
    residuals: np.ndarray
    status: np.ndarray
    joint_centres: np.ndarray
    prior_joints: np.ndarray
    cost: float
    iterations: int
    converged: bool
    rms_m: np.ndarray = field(default_factory=lambda: np.zeros(0))


ABSENT, USED, REJECTED = 0, 1, 2


def check_scan(markers: np.ndarray, settings: IkSettings) -> str | None:
    """Why a scan's markers (M, 3), NaN where absent, cannot be fitted; None if they can."""
    n = int(np.isfinite(markers).all(axis=1).sum())
    if n < settings.min_markers:
        return f"only {n} markers (at least {settings.min_markers} needed to fit a pose)"
    return None


def _robust_placement(model: np.ndarray, data: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """:func:`fit_similarity` with scale, refitted twice without pairs far off the fit (mislabels)."""
    keep = np.ones(len(model), dtype=bool)
    for _ in range(3):
        s, rot, t = fit_similarity(model[keep], data[keep], scale=True)
        err = np.linalg.norm(s * model @ rot.T + t - data, axis=1)
        keep = err <= max(3.0 * np.median(err), 0.02)
    return s, rot, t


def bone_prior(skeleton: Skeleton, scale: float, sigma_rel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The weak bone prior: length DOF indices (B',), targets (B',) and sigmas (B',), metres.

    Targets are the template's rest bones times the subject's size ``scale``; a bone given by
    a 3-vector (the clavicle's and hip's offsets) has one sigma, relative to its length, on
    each component, so a component that is zero at rest is not pinned harder than the others.
    """
    rest = skeleton.rest_bones()
    rows = np.array([k for k, n in enumerate(skeleton.bone_dof_names) if not n.endswith(".carrying")])
    group = np.array([skeleton.bone_dof_names[k].split(".")[0] for k in rows])
    length = np.array([np.linalg.norm(rest[rows[group == g]]) for g in group])
    return rows, scale * rest[rows], sigma_rel * scale * length


def inconsistent_landmarks(rest_markers: np.ndarray, scan: np.ndarray, reject_m: float, k: int = 7
                           ) -> np.ndarray:
    """(M,) bool: markers of a standing scan (M, 3), NaN absent, that disagree with their
    neighbours: mislabelled (e.g. two names swapped).

    Each present marker is predicted from its ``k`` nearest template neighbours (rest markers
    (M, 3)), placed on the scan by a robust similarity; the worst marker further than
    ``reject_m`` (metres) from its prediction is flagged, and the test repeated without it,
    one at a time, because a mislabelled marker also spoils its neighbours' predictions.
    Meant for the standard scan, whose pose is close enough to the template's rest pose for
    a local similarity to hold.
    """
    bad = ~np.isfinite(scan).all(axis=1)
    dist = np.linalg.norm(rest_markers[:, None] - rest_markers[None], axis=2)
    np.fill_diagonal(dist, np.inf)
    while True:
        good = np.flatnonzero(~bad)
        if len(good) <= k:
            return bad & np.isfinite(scan).all(axis=1)
        near = good[np.argsort(dist[np.ix_(good, good)], axis=1)[:, :k]]       # (G, k)
        err = np.empty(len(good))
        for g, (m, nb) in enumerate(zip(good, near)):
            s, rot, t = _robust_placement(rest_markers[nb], scan[nb])
            err[g] = np.linalg.norm(s * rot @ rest_markers[m] + t - scan[m])
        worst = int(np.argmax(err))
        if err[worst] <= reject_m:
            return bad & np.isfinite(scan).all(axis=1)
        bad[good[worst]] = True


def canonical_shoulders(skeleton: Skeleton, q: np.ndarray, sides: tuple[str, ...] = ("l", "r")) -> np.ndarray:
    """Poses q (S, Q) with each shoulder's Euler angles (elevation, abduction, twist about
    orthogonal axes) on the branch nearest the rest pose.

    (a, b, c) and (a + pi, pi - b, c + pi) give the same rotation, so every marker (they ride
    below the full twist) stays where it is, and the angles are wrapped to (-pi, pi]; only the
    shoulder's frames before the full twist, which carry skin but no marker, tell the
    branches apart. Of the two,
    the smaller |angles|^2 is kept: the lower energy under the pose prior."""
    q = np.array(q, dtype=np.float64)
    names = skeleton.pose_dof_names
    for side in sides:
        cols = [names.index(f"shoulder_{side}.{role}") for role in ("elevation", "abduction", "twist")]
        a, b, c = q[:, cols].T
        first = _wrapped(np.stack([a, b, c], axis=1))
        second = _wrapped(np.stack([a + np.pi, np.pi - b, c + np.pi], axis=1))
        pick = ((second ** 2).sum(axis=1) < (first ** 2).sum(axis=1))[:, None]
        q[:, cols] = np.where(pick, second, first)
    return q


def _wrapped(angles: np.ndarray) -> np.ndarray:
    """Angles (radians) in (-pi, pi]."""
    return np.pi - np.mod(np.pi - angles, 2.0 * np.pi)


def _place_scans(skeleton: Skeleton, model: MarkerModel, rest_markers: np.ndarray, measured: np.ndarray
                 ) -> tuple[np.ndarray, list[tuple[float, np.ndarray, np.ndarray]]]:
    """Initial poses (S, Q), only the root set, and each scan's similarity (s, R, t) placing
    the template there: a robust alignment of the template's torso markers to the scan's."""
    torso = np.isin(model.marker_joint, [skeleton.index(n) for n in _TORSO])
    q = np.zeros((len(measured), skeleton.n_pose_dofs))
    placements = []
    root = skeleton.root_position
    for s, scan in enumerate(measured):
        use = torso & np.isfinite(scan).all(axis=1)
        if use.sum() < 4:
            raise ScanfitError(f"scan {s}: fewer than 4 torso markers, cannot place the body")
        scale, rot, t = _robust_placement(rest_markers[use], scan[use])
        wxyz = np.roll(Rotation.from_matrix(rot).as_quat(), 1)
        wxyz *= np.sign(wxyz[0]) or 1.0
        q[s, list(skeleton.rotations[0][0].dofs)] = wxyz - np.array([1.0, 0.0, 0.0, 0.0])
        # The scaled template's root lands at s R root + t = root + q_t.
        q[s, :3] = scale * rot @ root + t - root
        placements.append((scale, rot, t))
    return q, placements


def _with_canonical_shoulders(p: Problem, x: np.ndarray) -> np.ndarray:
    """x with its poses' shoulders on their :func:`canonical_shoulders` branch, on the sides
    where no marker rides on the frames that tell the branches apart (then the marker energy
    is the same on both)."""
    b, q, l = p.split(x)
    sk = p.skeleton
    sides = tuple(s for s in ("l", "r") if not np.isin(
        [sk.index(f"shoulder_{s}"), sk.index(f"shoulder_twist50_{s}")], p.marker_joint).any())
    return p.join(b, canonical_shoulders(sk, q, sides), l)


def segment_targets(skeleton: Skeleton, marker_joint: np.ndarray, rest_markers: np.ndarray, scale: float,
                    measured: np.ndarray, active: np.ndarray, max_rms_m: float = 0.03
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint centres placed segment by segment: scans (G,), joints (G,) and centres (G, 3).

    For every scan and every joint carrying at least three active markers (``active`` (S, M)
    of ``measured`` (S, M, 3)), the template's markers of that joint, scaled by the subject's
    size ``scale``, are aligned rigidly to the scan's and carry the joint's rest origin along.
    A segment whose markers do not fit rigidly within ``max_rms_m`` (a mislabel, a twist) is
    left out. These are only a starting guide: they locate a raised forearm or a bent thigh
    that the marker fit, starting from the standing pose, would approach from the wrong side.
    """
    rest = scale * rest_joint_centres(skeleton)
    model = scale * rest_markers
    out_s, out_j, out_c = [], [], []
    for j in np.unique(marker_joint):
        idx = np.flatnonzero(marker_joint == j)
        for s in np.flatnonzero(active[:, idx].sum(axis=1) >= 3):
            use = idx[active[s, idx]]
            _, rot, t = fit_similarity(model[use], measured[s, use], scale=False)
            rms = np.sqrt(((model[use] @ rot.T + t - measured[s, use])**2).sum(axis=1).mean())
            if rms <= max_rms_m:
                out_s.append(s)
                out_j.append(j)
                out_c.append(rot @ rest[j] + t)
    return (np.array(out_s, dtype=np.int64), np.array(out_j, dtype=np.int64),
            np.asarray(out_c, dtype=np.float64).reshape(-1, 3))


def _prior_targets(skeleton: Skeleton, regressor: JointRegressor, landmarks: np.ndarray, usable: np.ndarray,
                   floor_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 9 from the standard scan: joint rows (C',), centres (C', 3), per-axis sigmas (C',)
    and a (C,) bool of the joints used. A joint's sigma is its cross-validated regressor error
    per axis, combined with ``floor_m`` for the landmark noise and posture the training
    bodies do not have."""
    centres, ok = regressor.predict(landmarks, usable)
    rows = cube_rows(skeleton)
    sigma = np.hypot(regressor.rms_m[ok] / np.sqrt(3.0), floor_m)
    return (np.array([rows[c] for c in np.asarray(regressor.joints)[ok]], dtype=np.int64),
            centres[ok], sigma, ok)


def fit_skeleton(skeleton: Skeleton, model: MarkerModel, rest_markers: np.ndarray, measured: np.ndarray,
                 standard: int | None, settings: IkSettings = IkSettings()) -> SkeletonFit:
    """Marker IK for one subject: shared bones, a pose per scan, estimated marker offsets.

    rest_markers: (M, 3) template markers at rest; measured: (S, M, 3) scan markers, NaN where
    absent (every scan should pass :func:`check_scan`); standard: index of the standard
    standing scan, whose regressed joint centres form the eq. 9 prior (None, or
    ``settings.use_prior`` False: markers alone).

    Stages: landmarks of the standard scan inconsistent with their neighbours are dropped;
    root placement per scan; poses alone with the initial bones and offsets (plain least
    squares, guided by :func:`segment_targets`); everything together (robust, eq. 9 but no
    segment guide). Markers left further than ``reject_m`` from
    their fit are then rejected as mislabelled and the fit starts again without them.
    """
    measured = np.asarray(measured, dtype=np.float64)
    present = np.isfinite(measured).all(axis=2)
    active = present.copy()
    if standard is not None:
        # A mislabelled landmark of the standard scan would corrupt the eq. 9 prior before the
        # fit can reject it: drop those inconsistent with their neighbours first.
        active[standard] &= ~inconsistent_landmarks(rest_markers, measured[standard], settings.landmark_reject_m)
    q0, placements = _place_scans(skeleton, model, rest_markers, measured)
    scale = placements[standard][0] if standard is not None else float(np.median([p[0] for p in placements]))
    offsets = scale * rest_offsets(skeleton, model.marker_joint, rest_markers)
    iterations = 0
    for _ in range(settings.rejection_rounds + 1):
        problem, b, used = _round_problem(skeleton, model, measured, offsets, settings, standard, active,
                                          placements, scale)
        x, cost, its, converged = _solve(problem, rest_markers, scale, active, problem.join(b, q0, offsets))
        iterations += its
        residuals = terms(problem, x, active).markers - measured
        bad = _worst_markers(residuals, active, settings.reject_m)
        if not bad.any():
            break
        # Start again without them: a mislabelled marker may have led the first fit astray,
        # and the prior is re-predicted from the standard scan's remaining landmarks.
        active &= ~bad
    b, q, offsets = problem.split(x)
    status = np.where(active, USED, np.where(present, REJECTED, ABSENT)).astype(np.int8)
    sq = np.where(active, (np.nan_to_num(residuals)**2).sum(axis=2), 0.0)
    rms = np.sqrt(sq.sum(axis=1) / np.maximum(active.sum(axis=1), 1))
    return SkeletonFit(b, q, offsets, residuals, status,
                       joint_centres(forward_kinematics(skeleton, q, b)), used, cost, iterations, converged, rms)


def _round_problem(skeleton: Skeleton, model: MarkerModel, measured: np.ndarray, offsets: np.ndarray,
                   settings: IkSettings, standard: int | None, active: np.ndarray,
                   placements: list[tuple[float, np.ndarray, np.ndarray]], scale: float
                   ) -> tuple[Problem, np.ndarray, np.ndarray]:
    """One rejection round's energy on the ``active`` (S, M) markers, its initial bones (B,)
    and the (C,) bool of the regressed joints eq. 9 uses: the rest bones scaled by the
    subject's size, or, with the prior, the bones of the joint centres regressed from the
    standard scan's active landmarks."""
    use_prior = settings.use_prior and standard is not None
    # Lengths scale with the body; the carrying angles (rest value 0) do not.
    b = skeleton.rest_bones() * scale
    rows, targets, sigmas = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
    used = np.zeros(len(model.regressor.joints), dtype=bool)
    if use_prior:
        rows, targets, sigmas, used = _prior_targets(skeleton, model.regressor, measured[standard],
                                                     active[standard], settings.prior_sigma_m)
        _, rot, t = placements[standard]
        # Bones of the regressed centres seen in the template's orientation ((h - t) R = R^T (h - t)).
        b = skeleton.bones_from_joint_centres(
            {skeleton.cube_names[j]: (c - t) @ rot for j, c in zip(rows, targets)})
    problem = Problem(skeleton, np.asarray(model.marker_joint), measured, offsets, settings,
                      np.full(len(rows), standard if use_prior else 0, dtype=np.int64), rows, targets,
                      sigmas, *bone_prior(skeleton, scale, settings.bone_sigma_rel), standard)
    return problem, b, used


def _solve(problem: Problem, rest_markers: np.ndarray, scale: float, active: np.ndarray, x0: np.ndarray
           ) -> tuple[np.ndarray, float, int, bool]:
    """Minimise the energy from x0 on the ``active`` (S, M) markers: poses alone, then
    everything. Returns x, energy, iterations of both solves, and whether the last converged."""
    settings, n_b = problem.settings, problem.skeleton.n_bone_dofs
    n_q = problem.measured.shape[0] * problem.skeleton.n_pose_dofs
    poses_only = np.zeros(len(x0), dtype=bool)
    poses_only[n_b:n_b + n_q] = True
    # Poses alone first, guided by the segment-wise joint centres, in plain least squares:
    # from the standing initial guess a seated leg or a raised arm is far off, and a
    # robust loss would discount exactly the markers that must pull it into place.
    seg_s, seg_j, seg_c = segment_targets(problem.skeleton, problem.marker_joint, rest_markers, scale,
                                          problem.measured, active)
    guided = dataclasses.replace(
        problem, prior_scans=np.concatenate([problem.prior_scans, seg_s]),
        prior_rows=np.concatenate([problem.prior_rows, seg_j]),
        prior_targets=np.concatenate([problem.prior_targets, seg_c]),
        prior_sigmas=np.concatenate([problem.prior_sigmas, np.full(len(seg_j), settings.segment_sigma_m)]))
    x, _, its, _ = levenberg_marquardt(guided, x0, active, poses_only, np.inf)
    x = _with_canonical_shoulders(problem, x)
    x, cost, its_all, converged = levenberg_marquardt(problem, x, active, np.ones_like(poses_only),
                                                      settings.robust_scale)
    return x, cost, its + its_all, converged


def _worst_markers(residuals: np.ndarray, active: np.ndarray, reject_m: float) -> np.ndarray:
    """(S, M) bool: the active markers to reject, from the fit's residuals (S, M, 3) metres.

    Only the worst offenders: a mislabelled marker drags its neighbours (and, in the standard
    scan, the prior) along, and those must not be rejected with it.
    """
    error = np.where(active, np.linalg.norm(np.nan_to_num(residuals), axis=2), 0.0)
    return (error > reject_m) & (error >= 0.5 * error.max())
