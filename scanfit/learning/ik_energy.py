"""The marker IK energy of Allen et al. 2006 (§4.1.1, eq. 9): residuals and analytic Jacobian.

One subject at a time: its bones b are shared by all of its scans, each scan has its own pose q,
and every marker rides rigidly on one skeleton joint at a local offset that is estimated too.
The energy (all residuals divided by their sigma, so the cost is a negative log-likelihood)::

    sum_scans sum_markers  rho(|M_{q,b,j(m)} l_m - p_m|^2 / sigma_marker^2)      robust (Cauchy)
  + sum_j  |M_{q_std,b,j} [0 0 0 1]^T - h_j|^2 / sigma_b,j^2                      eq. 9, standard scan
  + |l_m - l̄_m|^2 / sigma_offset^2        offsets near the template's (two poses alone cannot
                                           separate a longer bone from a deeper marker)
  + |q_angles|^2 / sigma_pose^2 + |b_carrying|^2 / sigma_carrying^2 + quaternion norms = 1
  + sum_{s != std} |q_s,clavicle - q_std,clavicle|^2 / sigma_clavicle_motion^2   the shoulder
                                           girdle moves little from its standing turn
  + |b_lengths - s b̄|^2 / (sigma_rel s |b̄|)^2   bones weakly near the template's, scaled by the
                                           subject's size s (what holds b without eq. 9)

where h_j are the heuristic joint centres (:mod:`scanfit.learning.joint_regressor`). The
Jacobians are analytic (:func:`scanfit.body.skinning.rigid_points_jacobian`).

Shapes: S scans of the subject, M markers (the template's), J joints, Q pose DOFs, B bone DOFs.
Metres and radians.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from scanfit.body.skeleton import Skeleton, dof_support, forward_kinematics_jacobian, rest_joint_centres
from scanfit.body.skinning import Kinematics, rigid_points_jacobian


@dataclass(frozen=True)
class IkSettings:
    """Noise levels (the sigmas of the energy, metres / radians) and solver controls.

    robust_scale: Cauchy scale of marker residuals, in units of their sigma. prior_sigma_m:
    added in quadrature to each regressed joint's own cross-validated error (eq. 9's sigma_b).
    The prior is Gaussian, as in eq. 9: a robust one would give way exactly where the
    template's bone directions leave the subject's joints far from their regressed centres.
    reject_m: a marker whose residual stays above this after a solve is rejected as
    mislabelled. min_markers: scans with fewer markers are refused by :func:`scanfit.learning.ik.check_scan`.
    """

    marker_sigma_m: float = 0.005
    prior_sigma_m: float = 0.003
    offset_sigma_m: float = 0.030
    pose_sigma_rad: float = 1.0
    # The clavicle carries one marker (the acromion), on skin that a raised arm drags along,
    # so only a stiffer prior stops it from taking up the arm's rotation; anatomically it
    # moves a few tens of degrees at most.
    clavicle_sigma_rad: float = 0.2
    # Sigma of each clavicle quaternion component's departure from the standard scan's:
    # the shoulder girdle moves little between poses, and without it the clavicle takes up
    # whatever the arm's skin markers disagree on (the acromion, when it is rejected).
    clavicle_motion_sigma_rad: float = 0.05
    carrying_sigma_rad: float = 0.2
    # Sigma of an angle's excursion beyond its joint's range (:func:`joint_ranges`): markers
    # do not see a limb's twist about its own axis, so without it the half-twist frames
    # (that carry the skin between the markers) may take a full turn too many.
    range_sigma_rad: float = 0.05
    quaternion_sigma: float = 0.01
    robust_scale: float = 3.0
    reject_m: float = 0.04
    # Landmarks of the standard scan further than this from where their template neighbours
    # put them are mislabelled (clean ones stay within ~65 mm: the standing pose is not the
    # template's rest pose); see :func:`scanfit.learning.ik.inconsistent_landmarks`.
    landmark_reject_m: float = 0.10
    # A weak prior on bones towards the template's, scaled by the subject's size: relative
    # sigma per bone. Two poses alone leave some bone lengths free; eq. 9 pins them, and this
    # only keeps a fit without it from running away (kept with eq. 9 too, for a fair comparison).
    bone_sigma_rel: float = 0.15
    # Sigma of the segment-wise joint centres guiding the first, poses-only solve
    # (:func:`scanfit.learning.ik.segment_targets`): loose, they carry the template's marker placement.
    segment_sigma_m: float = 0.02
    use_prior: bool = True
    min_markers: int = 30
    max_iterations: int = 200
    tolerance: float = 1e-8
    rejection_rounds: int = 2


# Ranges of the skeleton's angle DOFs, degrees, (joint kind, DOF role) -> (low, high): only
# wide enough to rule out the wrong branches. A hinge's flexion counts from the straight limb
# (human: 0-150 deg at the elbow, 0-140 at the knee); the forearm turns within about +-90 deg
# of the rest pose's. The shoulder's Euler angles are left free (their twist departs from the
# anatomical one in a raised arm); :func:`scanfit.learning.ik.canonical_shoulders` picks their branch instead.
RANGES_DEG: dict[tuple[str, str], tuple[float, float]] = {
    ("elbow", "flexion"): (-15.0, 160.0), ("knee", "flexion"): (-15.0, 160.0),
    ("forearm", "twist"): (-100.0, 100.0)}


def joint_ranges(skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """Low and high bounds (Q,) radians of each pose DOF (:data:`RANGES_DEG`); -inf / inf for
    the others (the root, the quaternion joints).

    A flexion's range is moved by the template's rest bend: the angle between the joint's bone
    and its parent's (the elbow rests bent by ~47 deg)."""
    low, high = np.full(skeleton.n_pose_dofs, -np.inf), np.full(skeleton.n_pose_dofs, np.inf)
    centres = rest_joint_centres(skeleton)
    children = {p: j for j, p in enumerate(skeleton.parents) if p >= 0}
    for k, name in enumerate(skeleton.pose_dof_names):
        joint, _, role = name.partition(".")
        bounds = RANGES_DEG.get((joint.split("_")[0], role))
        if bounds is None:
            continue
        low[k], high[k] = np.radians(bounds)
        if role == "flexion":
            j = skeleton.index(joint)
            u = centres[j] - centres[skeleton.parents[j]]
            v = centres[_segment_end(centres, children, j)] - centres[j]
            rest_bend = np.arccos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1.0, 1.0))
            low[k], high[k] = low[k] - rest_bend, high[k] - rest_bend
    return low, high


def _segment_end(centres: np.ndarray, children: dict[int, int], joint: int) -> int:
    """The first joint below ``joint`` (along ``children``: parent -> a child) away from its
    centre (J, 3): twist frames share the elbow's origin."""
    j = children[joint]
    while np.linalg.norm(centres[j] - centres[joint]) < 1e-6 and j in children:
        j = children[j]
    return j


def _quaternion_dofs(skeleton: Skeleton) -> np.ndarray:
    """(K, 4) pose DOF indices of every quaternion factor."""
    return np.array([f.dofs for fs in skeleton.rotations for f in fs if f.axis is None], dtype=np.int64)


@dataclass(frozen=True, eq=False)
class Problem:
    """Fixed data of one subject's energy; x = [b (B), q (S*Q), l (M*3)]."""

    skeleton: Skeleton
    marker_joint: np.ndarray      # (M,)
    measured: np.ndarray          # (S, M, 3), NaN absent
    offsets_prior: np.ndarray     # (M, 3)
    settings: IkSettings
    prior_scans: np.ndarray       # (C',) scan index of each joint-centre target
    prior_rows: np.ndarray        # (C',) joint index of each target (eq. 9, or segment-wise)
    prior_targets: np.ndarray     # (C', 3)
    prior_sigmas: np.ndarray      # (C',) metres per axis
    bone_rows: np.ndarray         # (B',) bone DOFs with a prior (the lengths, not carrying angles)
    bone_targets: np.ndarray      # (B',) metres
    bone_sigmas: np.ndarray       # (B',) metres
    standard: int | None = None   # the standard scan, whose clavicles the others stay near

    @property
    def sizes(self) -> tuple[int, int, int]:
        return self.skeleton.n_bone_dofs, self.measured.shape[0], self.measured.shape[1]

    @property
    def offset_column(self) -> int:
        """Column of x where the offsets l start (the poses start at column B)."""
        n_b, n_s, _ = self.sizes
        return n_b + n_s * self.skeleton.n_pose_dofs

    @cached_property
    def ranges(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`joint_ranges` of the skeleton, once per problem rather than per evaluation."""
        return joint_ranges(self.skeleton)

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n_b, n_s, n_m = self.sizes
        n_q = self.skeleton.n_pose_dofs
        return x[:n_b], x[n_b:n_b + n_s * n_q].reshape(n_s, n_q), x[n_b + n_s * n_q:].reshape(n_m, 3)

    def join(self, b: np.ndarray, q: np.ndarray, l: np.ndarray) -> np.ndarray:
        return np.concatenate([b, q.ravel(), l.ravel()])


@dataclass
class Terms:
    """Residuals and Jacobian of the energy at one x, scaled by their sigmas; the first
    n_robust 3-row groups are the markers, whose loss is robust."""

    r: np.ndarray
    jac: sp.csr_matrix
    n_robust: int
    markers: np.ndarray           # (S, M, 3) fitted marker positions


class _Rows:
    """The energy's residuals and sparse Jacobian entries, appended term by term."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []
        self.res: list[np.ndarray] = []
        self.n_rows = 0

    def groups(self, r: np.ndarray, parts: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]) -> None:
        """Append residual groups r (G, 3) with Jacobian parts [(values (G, 3, K), cols (G, K),
        keep (G, K) bool or None for all)]; entries not kept are zero by structure."""
        g = len(r)
        row = self.n_rows + np.arange(3 * g).reshape(g, 3)
        for v, c, keep in parts:
            if keep is None:
                self.rows.append(np.broadcast_to(row[:, :, None], v.shape).ravel())
                self.cols.append(np.broadcast_to(c[:, None, :], v.shape).ravel())
                self.vals.append(v.ravel())
            else:
                gi, ki = np.nonzero(keep)
                self.rows.append(row[gi].ravel())
                self.cols.append(np.repeat(c[gi, ki], 3))
                self.vals.append(v[gi, :, ki].ravel())
        self.res.append(r.ravel())
        self.n_rows += 3 * g

    def scalars(self, r: np.ndarray, rows: np.ndarray, cols: np.ndarray, vals: np.ndarray) -> None:
        """Append residuals r (K,) with Jacobian entries vals at (rows, cols), rows counted
        from the first of r."""
        self.rows.append(self.n_rows + rows)
        self.cols.append(cols)
        self.vals.append(vals)
        self.res.append(r)
        self.n_rows += len(r)

    def matrix(self, n_cols: int) -> sp.csr_matrix:
        return sp.csr_matrix((np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols))),
                             shape=(self.n_rows, n_cols))


def terms(p: Problem, x: np.ndarray, active: np.ndarray) -> Terms:
    """All residuals and their analytic Jacobian; active (S, M) bool: markers in the fit."""
    sk = p.skeleton
    n_s = p.sizes[1]
    b, q, l = p.split(x)
    # Markers ride rigidly on their joints, so the dress frames (half of what
    # :func:`scanfit.body.skinning.kinematics` computes) are not needed.
    kin = Kinematics(*forward_kinematics_jacobian(sk, q, b), dress_frames=None, ddress_db=None)
    pos, d_q, d_b, d_l = rigid_points_jacobian(kin, p.marker_joint, l)
    # A joint's position depends only on its own and its ancestors' DOFs: the Jacobian keeps
    # those columns alone (a third of them on a limb), so the normal equations cost less.
    moves = dof_support(sk)
    out = _Rows()
    n_robust = _marker_rows(out, p, active, pos, (d_q, d_b, d_l), moves)
    if len(p.prior_rows):
        _joint_target_rows(out, p, kin, moves)
    _offset_rows(out, p, l)
    root_dofs = set(range(3)) | set(sk.rotations[0][0].dofs)
    angles = np.array([k for k in range(sk.n_pose_dofs) if k not in root_dofs])
    _pose_prior_rows(out, p, q, angles)
    _bone_prior_rows(out, p, b)
    if p.standard is not None and n_s > 1:
        _clavicle_motion_rows(out, p, q, angles)
    _quaternion_rows(out, p, q)
    return Terms(np.concatenate(out.res), out.matrix(len(x)), n_robust, pos)


def _marker_rows(out: _Rows, p: Problem, active: np.ndarray, pos: np.ndarray,
                 jacobians: tuple[np.ndarray, np.ndarray, np.ndarray], moves: tuple[np.ndarray, np.ndarray]
                 ) -> int:
    """The active markers' residuals (fitted pos (S, M, 3) minus measured) and their Jacobian
    (d_q, d_b, d_l of :func:`rigid_points_jacobian`, on the DOFs that ``moves`` (moves_q,
    moves_b of :func:`dof_support`) lets move each joint); returns their number."""
    n_b, _, _ = p.sizes
    n_q = p.skeleton.n_pose_dofs
    d_q, d_b, d_l = jacobians
    moves_q, moves_b = moves
    s_idx, m_idx = np.nonzero(active)
    m_joint = p.marker_joint[m_idx]
    inv = 1.0 / p.settings.marker_sigma_m
    out.groups((pos[s_idx, m_idx] - p.measured[s_idx, m_idx]) * inv,
               [(d_b[s_idx, m_idx] * inv, np.broadcast_to(np.arange(n_b), (len(s_idx), n_b)), moves_b[m_joint]),
                (d_q[s_idx, m_idx] * inv, n_b + s_idx[:, None] * n_q + np.arange(n_q), moves_q[m_joint]),
                (d_l[s_idx, m_idx] * inv, p.offset_column + 3 * m_idx[:, None] + np.arange(3), None)])
    return len(s_idx)


def _joint_target_rows(out: _Rows, p: Problem, kin: Kinematics, moves: tuple[np.ndarray, np.ndarray]) -> None:
    """Joint centres near their targets (eq. 9, or the segment-wise guide)."""
    n_b, _, _ = p.sizes
    n_q = p.skeleton.n_pose_dofs
    moves_q, moves_b = moves
    s0, jr, inv = p.prior_scans, p.prior_rows, 1.0 / p.prior_sigmas[:, None]
    g = len(jr)
    out.groups((kin.frames[s0, jr, :3, 3] - p.prior_targets) * inv,
               [(kin.dframes_db[s0, jr, :, :3, 3].transpose(0, 2, 1) * inv[..., None],
                 np.broadcast_to(np.arange(n_b), (g, n_b)), moves_b[jr]),
                (kin.dframes_dq[s0, jr, :, :3, 3].transpose(0, 2, 1) * inv[..., None],
                 n_b + s0[:, None] * n_q + np.arange(n_q), moves_q[jr])])


def _offset_rows(out: _Rows, p: Problem, l: np.ndarray) -> None:
    """Offsets l (M, 3) near the template's: identity Jacobian blocks."""
    n_m = p.sizes[2]
    inv = 1.0 / p.settings.offset_sigma_m
    out.groups((l - p.offsets_prior) * inv,
               [(np.broadcast_to(np.eye(3) * inv, (n_m, 3, 3)),
                 p.offset_column + 3 * np.arange(n_m)[:, None] + np.arange(3), None)])


def _pose_prior_rows(out: _Rows, p: Problem, q: np.ndarray, angles: np.ndarray) -> None:
    """The pose angles (pose DOFs ``angles``: all but the root's) of q (S, Q) towards zero,
    and beyond their joints' ranges (:func:`joint_ranges`) towards the range."""
    sk, st = p.skeleton, p.settings
    n_b, n_s, _ = p.sizes
    n_q = sk.n_pose_dofs
    inv = 1.0 / np.where([sk.pose_dof_names[k].startswith("clavicle") for k in angles],
                         st.clavicle_sigma_rad, st.pose_sigma_rad)
    r = (q[:, angles] * inv).ravel()
    out.scalars(r, np.arange(len(r)), (n_b + np.arange(n_s)[:, None] * n_q + angles).ravel(), np.tile(inv, n_s))
    low, high = p.ranges
    bounded = np.flatnonzero(np.isfinite(low))
    excess = q[:, bounded] - np.clip(q[:, bounded], low[bounded], high[bounded])           # (S, n)
    r = (excess / st.range_sigma_rad).ravel()
    out.scalars(r, np.arange(len(r)), (n_b + np.arange(n_s)[:, None] * n_q + bounded).ravel(),
                np.where(excess != 0.0, 1.0 / st.range_sigma_rad, 0.0).ravel())


def _bone_prior_rows(out: _Rows, p: Problem, b: np.ndarray) -> None:
    """The carrying angles of b (B,) towards zero, the bone lengths towards the subject-scaled
    template's (:attr:`Problem.bone_targets`)."""
    sk, st = p.skeleton, p.settings
    carrying = np.array([k for k, n in enumerate(sk.bone_dof_names) if n.endswith(".carrying")])
    out.scalars(b[carrying] / st.carrying_sigma_rad, np.arange(len(carrying)), carrying,
                np.full(len(carrying), 1.0 / st.carrying_sigma_rad))
    out.scalars((b[p.bone_rows] - p.bone_targets) / p.bone_sigmas, np.arange(len(p.bone_rows)), p.bone_rows,
                1.0 / p.bone_sigmas)


def _clavicle_motion_rows(out: _Rows, p: Problem, q: np.ndarray, angles: np.ndarray) -> None:
    """Clavicles near the standard scan's: their neutral turn is the subject's (the bone
    direction to the shoulder is the template's), but they move little between poses, and
    no marker rides on them to say how much."""
    sk = p.skeleton
    n_b, n_s, _ = p.sizes
    n_q = sk.n_pose_dofs
    clav = np.array([k for k in angles if sk.pose_dof_names[k].startswith("clavicle")])
    others = np.array([s for s in range(n_s) if s != p.standard])
    inv = 1.0 / p.settings.clavicle_motion_sigma_rad
    r_c = ((q[others][:, clav] - q[p.standard, clav]) * inv).ravel()
    own = (n_b + others[:, None] * n_q + clav).ravel()
    ref = np.tile(n_b + p.standard * n_q + clav, len(others))
    k_rows = np.arange(len(r_c))
    out.scalars(r_c, np.concatenate([k_rows, k_rows]), np.concatenate([own, ref]),
                np.concatenate([np.full(len(r_c), inv), np.full(len(r_c), -inv)]))


def _quaternion_rows(out: _Rows, p: Problem, q: np.ndarray) -> None:
    """Unit quaternions: the offset parametrisation has a free scale (a gauge) that this fixes."""
    n_b, n_s, _ = p.sizes
    n_q = p.skeleton.n_pose_dofs
    qd = _quaternion_dofs(p.skeleton)
    quat = q[:, qd] + np.array([1.0, 0.0, 0.0, 0.0])                    # (S, K, 4)
    norm = np.linalg.norm(quat, axis=2)
    inv = 1.0 / p.settings.quaternion_sigma
    n_k = qd.shape[0] * n_s
    out.scalars(((norm - 1.0) * inv).ravel(), np.repeat(np.arange(n_k), 4),
                (n_b + np.arange(n_s)[:, None, None] * n_q + qd[None]).ravel(), (quat / norm[..., None] * inv).ravel())


def robust_energy(t: Terms, kappa: float) -> tuple[float, np.ndarray]:
    """Energy and IRLS row weights: Cauchy on the squared norm of each robust 3-row group,
    rho(s) = kappa^2/2 log(1 + s/kappa^2) with weight 2 rho'(s); plain squares elsewhere
    (and everywhere when kappa is infinite)."""
    if np.isinf(kappa):
        return 0.5 * float(t.r @ t.r), np.ones(len(t.r))
    g = t.r[:3 * t.n_robust].reshape(-1, 3)
    s = (g**2).sum(axis=1)
    cost = 0.5 * kappa**2 * np.log1p(s / kappa**2).sum() + 0.5 * (t.r[3 * t.n_robust:]**2).sum()
    w = np.ones(len(t.r))
    w[:3 * t.n_robust] = np.repeat(1.0 / (1.0 + s / kappa**2), 3)
    return float(cost), w
