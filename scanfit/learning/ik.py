"""Marker IK with bone estimation and the joint-centre prior of Allen et al. 2006 (§4.1.1, eq. 9).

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

where h_j are the heuristic joint centres: linear combinations of the standard scan's landmarks,
learned once from MakeHuman bodies whose joint centres are known (:class:`JointRegressor`).
It is minimised by Levenberg-Marquardt on iteratively reweighted normal equations with analytic
Jacobians (:func:`scanfit.body.skinning.rigid_points_jacobian`), poses first (guided by joint
centres placed segment by segment), then everything; markers whose residual stays above a
threshold are then rejected (mislabelled) and the prior is re-predicted without them. The
standard scan's landmarks are checked against their neighbours before they make the prior.

Shapes: S scans of the subject, M markers (the template's), C regressed joint centres,
J joints, Q pose DOFs, B bone DOFs, N training bodies. Metres and radians.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from scanfit.body.skeleton import (
    Skeleton,
    dof_support,
    forward_kinematics,
    forward_kinematics_jacobian,
    joint_centres,
)
from scanfit.body.skinning import Kinematics, rigid_points_jacobian
from scanfit.errors import ScanfitError

if TYPE_CHECKING:
    from scanfit.body.template import Template
    from scanfit.io.assets import MakeHumanAssets

# The frames a marker may ride on: the shoulder and elbow frames without twist are left out,
# because skin on the upper arm and forearm follows (part of) the twist (§2.2).
_NO_MARKERS = ("shoulder_l", "shoulder_r", "elbow_l", "elbow_r")
# Joints whose markers define the subject's rigid placement (the torso).
_TORSO = ("root", "waist", "back")
# Landmarks on the shoulder girdle, which this skeleton's clavicle stands for: the acromion is
# a point of the scapula, but MakeHuman's upper-arm weights cover it, and riding on the
# humerus it swings with a raised arm that the scapula does not follow, is rejected as
# mislabelled and leaves the shoulder unconstrained (measured: 45-70 mm shoulder errors).
_ON_CLAVICLE = {"Lt. Acromion": "clavicle_l", "Rt. Acromion": "clavicle_r"}


# --- marker attachment ------------------------------------------------------------------------

def marker_joints(template: Template, skeleton: Skeleton, assets: MakeHumanAssets) -> np.ndarray:
    """(M,) int64: the joint each template marker rides on.

    The joint with the largest MakeHuman game_engine weight at the marker (barycentric blend of
    its face's corners), with the upper arm and forearm split into their 50 % / 100 % twist
    halves as the influence regions are (:mod:`scanfit.body.regions`); the acromions ride on the
    clavicles (:data:`_ON_CLAVICLE`).
    """
    from scanfit.body.regions import split_joint_weights

    weights = split_joint_weights(template.vertices, template.source_vertex, skeleton, assets)
    weights[:, [skeleton.index(n) for n in _NO_MARKERS]] = 0.0
    m = template.markers
    at_marker = np.einsum("mk,mkj->mj", m.bary, weights[template.faces[m.face]])
    joint = np.argmax(at_marker, axis=1).astype(np.int64)
    for name, clavicle in _ON_CLAVICLE.items():
        if name in m.names:
            joint[m.names.index(name)] = skeleton.index(clavicle)
    return joint


def rest_offsets(skeleton: Skeleton, marker_joint: np.ndarray, rest_markers: np.ndarray) -> np.ndarray:
    """(M, 3) local offsets of markers at rest positions (M, 3) on the rest skeleton.

    The dress frames are pure translations, so a local offset is the marker minus its joint.
    """
    centres = joint_centres(forward_kinematics(skeleton, skeleton.zero_pose()[None], skeleton.rest_bones()))[0]
    return rest_markers - centres[marker_joint]


def _cube_rows(skeleton: Skeleton) -> dict[str, int]:
    """Cube name -> the first joint sitting at it (twist frames share their base's cube)."""
    rows: dict[str, int] = {}
    for j, cube in enumerate(skeleton.cube_names):
        rows.setdefault(cube, j)
    return rows


# --- the joint-centre regressor (the heuristic prior of eq. 9) --------------------------------

@dataclass(frozen=True, eq=False)
class JointRegressor:
    """Joint centres as fixed affine combinations of landmark positions.

    joints: (C,) MakeHuman joint-cube names; weights: (C, M), each row summing to 1 (so the
    prediction moves rigidly with the body) and non-zero only on a few nearby landmarks.
    train_landmarks (N, M, 3) and train_centres (N, C, 3): the training samples (bodies in
    several postures, :func:`posed_copies`), kept so that a
    scan missing some landmarks gets the best combination of those it has (:meth:`predict`).
    noise_m: the landmark noise level (metres) the fit was regularised for. rms_m: (C,)
    cross-validated RMS error (metres, 3-D) of each joint on held-out training bodies; it sets
    that joint's sigma in eq. 9.
    """

    joints: tuple[str, ...]
    weights: np.ndarray
    train_landmarks: np.ndarray
    train_centres: np.ndarray
    noise_m: float
    rms_m: np.ndarray

    def predict(self, landmarks: np.ndarray, usable: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
        """Joint centres (C, 3) from landmarks (M, 3), and a (C,) bool of those predictable.

        usable: (M,) bool, landmarks that may be used (absent or rejected ones not); a joint
        whose support loses landmarks is refitted on the rest of its support, and is not
        predictable when fewer than two remain.
        """
        usable = np.isfinite(landmarks).all(axis=1) if usable is None else np.asarray(usable, bool)
        support = (self.weights != 0) & usable[None, :]
        ok = support.sum(axis=1) >= 2
        weights = self.weights.copy()
        changed = ok & (support != (self.weights != 0)).any(axis=1)
        if changed.any():
            weights[changed] = fit_joint_regressor(self.train_landmarks, self.train_centres[:, changed],
                                                   support[changed], self.noise_m)
        safe = np.where(usable[:, None], landmarks, 0.0)
        return np.where(ok[:, None], weights @ safe, np.nan), ok


def fit_joint_regressor(train_landmarks: np.ndarray, train_centres: np.ndarray, support: np.ndarray,
                        noise_m: float) -> np.ndarray:
    """Affine landmark weights (C, M) predicting each joint centre, by constrained ridge.

    train_landmarks (N, M, 3), train_centres (N, C, 3) metres; support (C, M) bool: the
    landmarks each joint may use. Per joint, minimises over w (sum w = 1, zero off support)

        sum_n |sum_k w_k p_nk - c_n|^2 + 3 N noise_m^2 |w|^2,

    the second term being the expected error from independent landmark noise of noise_m per
    axis: it keeps the combination from extrapolating far beyond its landmarks.
    """
    n = len(train_landmarks)
    out = np.zeros(support.shape)
    for c, keep in enumerate(support):
        idx = np.flatnonzero(keep)
        # sum_k w_k p_nk - c_n = sum_k w_k (p_nk - c_n) when the weights sum to one.
        d = train_landmarks[:, idx] - train_centres[:, c, None]           # (N, K, 3)
        a = np.einsum("nka,nla->kl", d, d) + 3 * n * noise_m**2 * np.eye(len(idx))
        kkt = np.block([[a, np.ones((len(idx), 1))], [np.ones((1, len(idx))), np.zeros((1, 1))]])
        rhs = np.concatenate([np.zeros(len(idx)), [1.0]])
        out[c, idx] = np.linalg.solve(kkt, rhs)[:-1]
    return out


def regressor_support(skeleton: Skeleton, marker_joint: np.ndarray, rest_landmarks: np.ndarray,
                      joints: tuple[str, ...], k: int, reach: int = 2) -> np.ndarray:
    """(C, M) bool: the k landmarks nearest each joint (template rest pose) among those riding
    on segments at most ``reach`` joints away from it, so that the combination survives
    posing (no hand landmark predicts the hip, however close the hand hangs to it)."""
    rows = _cube_rows(skeleton)
    cube_of = np.array([rows[c] for c in skeleton.cube_names])
    # Adjacency of the cube graph: a joint's cube and its parent's.
    adjacent = np.eye(skeleton.n_joints, dtype=bool)
    for j, p in enumerate(skeleton.parents):
        if p >= 0:
            adjacent[cube_of[j], cube_of[p]] = adjacent[cube_of[p], cube_of[j]] = True
    within = np.linalg.matrix_power(adjacent.astype(np.int64), reach) > 0
    centres = joint_centres(forward_kinematics(skeleton, skeleton.zero_pose()[None], skeleton.rest_bones()))[0]
    out = np.zeros((len(joints), len(marker_joint)), dtype=bool)
    for c, cube in enumerate(joints):
        j = rows[cube]
        allowed = np.flatnonzero(within[j, cube_of[marker_joint]])
        dist = np.linalg.norm(rest_landmarks[allowed] - centres[j], axis=1)
        out[c, allowed[np.argsort(dist)[:k]]] = True
    return out


def training_bodies(assets: MakeHumanAssets, template: Template, joints: tuple[str, ...], n_bodies: int,
                    seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks (N, M, 3) and true joint-cube centres (N, C, 3) of sampled MakeHuman bodies.

    Identities come from the sample world's distribution (:func:`scanfit.world.identity.sample_identity`)
    with their own seed; landmarks are the template markers on each morphed HM08 body. As in
    :func:`scanfit.world.identity.morph`, a body is the base mesh plus its weighted targets, but
    only on the HM08 vertices the markers and joint cubes use, and all bodies at once: one
    (N, T) x (T, K*3) product instead of N full-mesh morphs.
    """
    from scanfit.world import identity as ident

    rng = np.random.default_rng(seed)
    m = template.markers
    corners = template.source_vertex[m.mesh_faces[m.face]]                 # (M, 3) HM08 vertices
    groups = [assets.vertex_groups[c] for c in joints]
    needed = np.unique(np.concatenate([corners.ravel()] + [np.asarray(g) for g in groups]))
    column = np.full(len(assets.vertices), -1)
    column[needed] = np.arange(len(needed))
    available = set(ident.available_targets(assets))
    weights = [ident.macro_target_weights(ident.sample_identity(rng), assets.macro_definition, available)
               for _ in range(n_bodies)]
    paths = sorted(set().union(*weights))
    offsets = np.zeros((len(paths), len(needed), 3))
    for t, path in enumerate(paths):
        target = ident.cached_target(assets, path)
        keep = column[target.indices] >= 0
        np.add.at(offsets[t], column[target.indices[keep]], target.offsets[keep])
    w = np.array([[body.get(path, 0.0) for path in paths] for body in weights])    # (N, T)
    bodies = assets.vertices[needed] + np.einsum("nt,tka->nka", w, offsets)        # (N, K, 3)
    landmarks = np.einsum("mk,nmka->nma", m.bary, bodies[:, column[corners]])
    centres = np.stack([bodies[:, column[g]].mean(axis=1) for g in groups], axis=1)
    return landmarks, centres


def posed_copies(skeleton: Skeleton, marker_joint: np.ndarray, joints: tuple[str, ...], landmarks: np.ndarray,
                 centres: np.ndarray, copies: int, sigma_rad: float, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Training bodies (N, M, 3) / (N, C, 3) in ``copies`` postures each near their rest pose.

    The standard scan is a standing A-pose, not the template's rest pose (arms lower, elbows
    straighter, legs apart), so a regressor trained at rest alone favours landmarks far down
    the limbs and underestimates its own error (eq. 9's sigma). Every joint cube turns by a
    random rotation (rotation vector ~ N(0, sigma_rad^2 I)) about its true centre, carrying
    its descendants and the landmarks riding on it (``marker_joint`` (M,)); the root stays.
    Returns landmarks (N * copies, M, 3) and centres (N * copies, C, 3), body-major.
    """
    cube = np.array([joints.index(c) for c in skeleton.cube_names])      # (J,) cube of each joint
    n = len(landmarks)
    rotations = Rotation.from_rotvec(rng.normal(0.0, sigma_rad, (copies * n * len(joints), 3))
                                     ).as_matrix().reshape(copies, n, len(joints), 3, 3)
    rotations[:, :, cube[0]] = np.eye(3)
    c = np.broadcast_to(centres, (copies,) + centres.shape)               # (K, N, C, 3)
    # Frame j maps rest x to R_j x + t_j; a joint turns about its cube centre within its parent.
    rot = np.empty((copies, n, skeleton.n_joints, 3, 3))
    trans = np.empty((copies, n, skeleton.n_joints, 3))
    for j, parent in enumerate(skeleton.parents):
        local_r = rotations[:, :, cube[j]]
        centre = c[:, :, cube[j]]
        local_t = centre - np.einsum("knab,knb->kna", local_r, centre)
        if parent < 0:
            rot[:, :, j], trans[:, :, j] = local_r, local_t
        else:
            rot[:, :, j] = rot[:, :, parent] @ local_r
            trans[:, :, j] = np.einsum("knab,knb->kna", rot[:, :, parent], local_t) + trans[:, :, parent]
    posed = np.einsum("knmab,nmb->knma", rot[:, :, marker_joint], landmarks) + trans[:, :, marker_joint]
    # A cube's centre is fixed in its parent's frame (the root's in its own).
    first = np.array([skeleton.cube_names.index(name) for name in joints])
    carrier = np.array([max(skeleton.parents[j], 0) for j in first])
    posed_c = np.einsum("kncab,kncb->knca", rot[:, :, carrier], c) + trans[:, :, carrier]
    return (posed.transpose(1, 0, 2, 3).reshape(-1, *landmarks.shape[1:]),
            posed_c.transpose(1, 0, 2, 3).reshape(-1, *centres.shape[1:]))


@dataclass(frozen=True, eq=False)
class MarkerModel:
    """What marker IK needs from the template: marker -> joint, and the eq. 9 regressor.

    marker_joint: (M,) int64 joint index per template marker; regressor: :class:`JointRegressor`.
    """

    marker_joint: np.ndarray
    regressor: JointRegressor

    def datasets(self, skeleton: Skeleton) -> dict[str, np.ndarray]:
        """The template artifact's ``ik/`` datasets (see ``SCHEMAS['template']``)."""
        r = self.regressor
        return {"ik/marker_joint": [skeleton.joint_names[j] for j in self.marker_joint],
                "ik/regressor_joints": list(r.joints), "ik/regressor_weights": r.weights,
                "ik/regressor_rms": r.rms_m, "ik/regressor_noise": np.float64(r.noise_m),
                "ik/train_landmarks": r.train_landmarks, "ik/train_centres": r.train_centres}

    @classmethod
    def from_datasets(cls, datasets: dict[str, np.ndarray], skeleton: Skeleton) -> "MarkerModel":
        """Inverse of :meth:`datasets`."""
        joint = np.array([skeleton.index(n) for n in datasets["ik/marker_joint"]], dtype=np.int64)
        regressor = JointRegressor(tuple(datasets["ik/regressor_joints"]), datasets["ik/regressor_weights"],
                                   datasets["ik/train_landmarks"], datasets["ik/train_centres"],
                                   float(datasets["ik/regressor_noise"]), datasets["ik/regressor_rms"])
        return cls(joint, regressor)


def build_marker_model(assets: MakeHumanAssets, template: Template, skeleton: Skeleton,
                       n_bodies: int = 40, ks: tuple[int, ...] = (4, 6, 8, 11, 14, 18), noise_m: float = 0.004,
                       seed: int = 2006, copies: int = 4, posture_sigma_rad: float = 0.15) -> MarkerModel:
    """Attach the markers and learn the joint-centre regressor from ``n_bodies`` MakeHuman bodies.

    ks: candidate numbers of landmarks per joint centre, chosen per joint by cross-validation;
    noise_m: landmark noise per axis the fit is regularised for (metres); copies and
    posture_sigma_rad: postures per body near rest (:func:`posed_copies`).
    """
    marker_joint = marker_joints(template, skeleton, assets)
    joints = tuple(_cube_rows(skeleton))
    rest = template.markers.positions(template.vertices)
    landmarks, centres = training_bodies(assets, template, joints, n_bodies, seed)
    landmarks, centres = posed_copies(skeleton, marker_joint, joints, landmarks, centres, copies,
                                      posture_sigma_rad, np.random.default_rng(seed + 1))
    supports = np.stack([regressor_support(skeleton, marker_joint, rest, joints, k) for k in ks])
    # Folds by body: a body's postures are not independent of each other.
    body = np.repeat(np.arange(n_bodies), copies)
    rms = np.stack([cross_validated_rms(landmarks, centres, sup, noise_m, body=body) for sup in supports])
    best = np.argmin(rms, axis=0)
    support = supports[best, np.arange(len(joints))]
    weights = fit_joint_regressor(landmarks, centres, support, noise_m)
    return MarkerModel(marker_joint, JointRegressor(joints, weights, landmarks, centres, noise_m,
                                                    rms[best, np.arange(len(joints))]))


def cross_validated_rms(train_landmarks: np.ndarray, train_centres: np.ndarray, support: np.ndarray,
                        noise_m: float, folds: int = 5, body: np.ndarray | None = None) -> np.ndarray:
    """(C,) RMS 3-D error (metres) of :func:`fit_joint_regressor` on held-out bodies, k-fold;
    body: (N,) body index of each sample (default: all distinct), kept within one fold."""
    fold = (np.arange(len(train_landmarks)) if body is None else np.asarray(body)) % folds
    sq = np.zeros(support.shape[0])
    for f in range(folds):
        w = fit_joint_regressor(train_landmarks[fold != f], train_centres[fold != f], support, noise_m)
        err = np.einsum("cm,nma->nca", w, train_landmarks[fold == f]) - train_centres[fold == f]
        sq += (err**2).sum(axis=(0, 2))
    return np.sqrt(sq / len(train_landmarks))


# --- the subject solve ------------------------------------------------------------------------

@dataclass(frozen=True)
class IkSettings:
    """Noise levels (the sigmas of the energy, metres / radians) and solver controls.

    robust_scale: Cauchy scale of marker residuals, in units of their sigma. prior_sigma_m:
    added in quadrature to each regressed joint's own cross-validated error (eq. 9's sigma_b).
    The prior is Gaussian, as in eq. 9: a robust one would give way exactly where the
    template's bone directions leave the subject's joints far from their regressed centres.
    reject_m: a marker whose residual stays above this after a solve is rejected as
    mislabelled. min_markers: scans with fewer markers are refused by :func:`check_scan`.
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
    # template's rest pose); see :func:`inconsistent_landmarks`.
    landmark_reject_m: float = 0.10
    # A weak prior on bones towards the template's, scaled by the subject's size: relative
    # sigma per bone. Two poses alone leave some bone lengths free; eq. 9 pins them, and this
    # only keeps a fit without it from running away (kept with eq. 9 too, for a fair comparison).
    bone_sigma_rel: float = 0.15
    # Sigma of the segment-wise joint centres guiding the first, poses-only solve
    # (:func:`segment_targets`): loose, they carry the template's marker placement.
    segment_sigma_m: float = 0.02
    use_prior: bool = True
    min_markers: int = 30
    max_iterations: int = 200
    tolerance: float = 1e-8
    rejection_rounds: int = 2


@dataclass
class SubjectFit:
    """The IK result of one subject.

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


def kabsch(model: np.ndarray, data: np.ndarray, scale: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising |s R model + t - data|^2 over (K, 3) point pairs (Umeyama)."""
    mu_m, mu_d = model.mean(axis=0), data.mean(axis=0)
    a, b = model - mu_m, data - mu_d
    u, sing, vt = np.linalg.svd(b.T @ a)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ d @ vt
    s = float(np.trace(np.diag(sing) @ d) / (a**2).sum()) if scale else 1.0
    return s, rot, mu_d - s * rot @ mu_m


def _robust_placement(model: np.ndarray, data: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """:func:`kabsch` with scale, refitted twice without pairs far off the fit (mislabels)."""
    keep = np.ones(len(model), dtype=bool)
    for _ in range(3):
        s, rot, t = kabsch(model[keep], data[keep], scale=True)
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


# Ranges of the skeleton's angle DOFs, degrees, (joint kind, DOF role) -> (low, high): only
# wide enough to rule out the wrong branches. A hinge's flexion counts from the straight limb
# (human: 0-150 deg at the elbow, 0-140 at the knee); the forearm turns within about +-90 deg
# of the rest pose's. The shoulder's Euler angles are left free (their twist departs from the
# anatomical one in a raised arm); :func:`canonical_shoulders` picks their branch instead.
RANGES_DEG: dict[tuple[str, str], tuple[float, float]] = {
    ("elbow", "flexion"): (-15.0, 160.0), ("knee", "flexion"): (-15.0, 160.0),
    ("forearm", "twist"): (-100.0, 100.0)}


def joint_ranges(skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """Low and high bounds (Q,) radians of each pose DOF (:data:`RANGES_DEG`); -inf / inf for
    the others (the root, the quaternion joints).

    A flexion's range is moved by the template's rest bend: the angle between the joint's bone
    and its parent's (the elbow rests bent by ~47 deg)."""
    low, high = np.full(skeleton.n_pose_dofs, -np.inf), np.full(skeleton.n_pose_dofs, np.inf)
    centres = joint_centres(forward_kinematics(skeleton, skeleton.zero_pose()[None], skeleton.rest_bones()))[0]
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
class _Problem:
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
class _Terms:
    """Residuals and Jacobian of the energy at one x, scaled by their sigmas; the first
    n_robust 3-row groups are the markers, whose loss is robust."""

    r: np.ndarray
    jac: sp.csr_matrix
    n_robust: int
    markers: np.ndarray           # (S, M, 3) fitted marker positions


def _terms(p: _Problem, x: np.ndarray, active: np.ndarray) -> _Terms:
    """All residuals and their analytic Jacobian; active (S, M) bool: markers in the fit."""
    sk, st = p.skeleton, p.settings
    n_b, n_s, n_m = p.sizes
    n_q = sk.n_pose_dofs
    b, q, l = p.split(x)
    # Markers ride rigidly on their joints, so the dress frames (half of what
    # :func:`scanfit.body.skinning.kinematics` computes) are not needed.
    kin = Kinematics(*forward_kinematics_jacobian(sk, q, b), dress_frames=None, ddress_db=None)
    pos, d_q, d_b, d_l = rigid_points_jacobian(kin, p.marker_joint, l)
    col_q, col_l = n_b, n_b + n_s * n_q
    rows, cols, vals, res = [], [], [], []
    n_rows = 0

    def block(r: np.ndarray, parts: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]) -> None:
        """Append residual groups r (G, 3) with Jacobian parts [(values (G, 3, K), cols (G, K),
        keep (G, K) bool or None for all)]; entries not kept are zero by structure."""
        nonlocal n_rows
        g = len(r)
        row = n_rows + np.arange(3 * g).reshape(g, 3)
        for v, c, keep in parts:
            if keep is None:
                rows.append(np.broadcast_to(row[:, :, None], v.shape).ravel())
                cols.append(np.broadcast_to(c[:, None, :], v.shape).ravel())
                vals.append(v.ravel())
            else:
                gi, ki = np.nonzero(keep)
                rows.append(row[gi].ravel())
                cols.append(np.repeat(c[gi, ki], 3))
                vals.append(v[gi, :, ki].ravel())
        res.append(r.ravel())
        n_rows += 3 * g

    # A joint's position depends only on its own and its ancestors' DOFs: the Jacobian keeps
    # those columns alone (a third of them on a limb), so the normal equations cost less.
    moves_q, moves_b = dof_support(sk)
    s_idx, m_idx = np.nonzero(active)
    m_joint = p.marker_joint[m_idx]
    inv = 1.0 / st.marker_sigma_m
    block((pos[s_idx, m_idx] - p.measured[s_idx, m_idx]) * inv,
          [(d_b[s_idx, m_idx] * inv, np.broadcast_to(np.arange(n_b), (len(s_idx), n_b)), moves_b[m_joint]),
           (d_q[s_idx, m_idx] * inv, col_q + s_idx[:, None] * n_q + np.arange(n_q), moves_q[m_joint]),
           (d_l[s_idx, m_idx] * inv, col_l + 3 * m_idx[:, None] + np.arange(3), None)])
    n_robust = len(s_idx)
    if len(p.prior_rows):
        s0, jr, inv = p.prior_scans, p.prior_rows, 1.0 / p.prior_sigmas[:, None]
        g = len(jr)
        block((kin.frames[s0, jr, :3, 3] - p.prior_targets) * inv,
              [(kin.dframes_db[s0, jr, :, :3, 3].transpose(0, 2, 1) * inv[..., None],
                np.broadcast_to(np.arange(n_b), (g, n_b)), moves_b[jr]),
               (kin.dframes_dq[s0, jr, :, :3, 3].transpose(0, 2, 1) * inv[..., None],
                col_q + s0[:, None] * n_q + np.arange(n_q), moves_q[jr])])
    # Offsets near the template's: identity Jacobian blocks.
    inv = 1.0 / st.offset_sigma_m
    block((l - p.offsets_prior) * inv,
          [(np.broadcast_to(np.eye(3) * inv, (n_m, 3, 3)), col_l + 3 * np.arange(n_m)[:, None] + np.arange(3), None)])
    # Scalar priors, padded to 3-row groups by stacking them as (G, 3): pose angles and
    # carrying angles towards zero.
    scalar_r, scalar_c, scalar_v = [], [], []
    root_dofs = set(range(3)) | set(sk.rotations[0][0].dofs)
    angles = np.array([k for k in range(n_q) if k not in root_dofs])
    inv = 1.0 / np.where([sk.pose_dof_names[k].startswith("clavicle") for k in angles],
                         st.clavicle_sigma_rad, st.pose_sigma_rad)
    scalar_r.append((q[:, angles] * inv).ravel())
    scalar_c.append((col_q + np.arange(n_s)[:, None] * n_q + angles).ravel())
    scalar_v.append(np.tile(inv, n_s))
    low, high = p.ranges
    bounded = np.flatnonzero(np.isfinite(low))
    excess = q[:, bounded] - np.clip(q[:, bounded], low[bounded], high[bounded])           # (S, n)
    scalar_r.append((excess / st.range_sigma_rad).ravel())
    scalar_c.append((col_q + np.arange(n_s)[:, None] * n_q + bounded).ravel())
    scalar_v.append(np.where(excess != 0.0, 1.0 / st.range_sigma_rad, 0.0).ravel())
    carrying = np.array([k for k, n in enumerate(sk.bone_dof_names) if n.endswith(".carrying")])
    scalar_r.append(b[carrying] / st.carrying_sigma_rad)
    scalar_c.append(carrying)
    scalar_v.append(np.full(len(carrying), 1.0 / st.carrying_sigma_rad))
    scalar_r.append((b[p.bone_rows] - p.bone_targets) / p.bone_sigmas)
    scalar_c.append(p.bone_rows)
    scalar_v.append(1.0 / p.bone_sigmas)
    r_s, c_s, v_s = (np.concatenate(a) for a in (scalar_r, scalar_c, scalar_v))
    rows.append(n_rows + np.arange(len(r_s)))
    cols.append(c_s)
    vals.append(v_s)
    res.append(r_s)
    n_rows += len(r_s)
    if p.standard is not None and n_s > 1:
        # Clavicles near the standard scan's: their neutral turn is the subject's (the bone
        # direction to the shoulder is the template's), but they move little between poses,
        # and no marker rides on them to say how much.
        clav = np.array([k for k in angles if sk.pose_dof_names[k].startswith("clavicle")])
        others = np.array([s for s in range(n_s) if s != p.standard])
        inv = 1.0 / st.clavicle_motion_sigma_rad
        r_c = ((q[others][:, clav] - q[p.standard, clav]) * inv).ravel()
        own = (col_q + others[:, None] * n_q + clav).ravel()
        ref = np.tile(col_q + p.standard * n_q + clav, len(others))
        k_rows = n_rows + np.arange(len(r_c))
        rows += [k_rows, k_rows]
        cols += [own, ref]
        vals += [np.full(len(r_c), inv), np.full(len(r_c), -inv)]
        res.append(r_c)
        n_rows += len(r_c)
    # Unit quaternions: the offset parametrisation has a free scale (a gauge) that this fixes.
    qd = _quaternion_dofs(sk)
    quat = q[:, qd] + np.array([1.0, 0.0, 0.0, 0.0])                    # (S, K, 4)
    norm = np.linalg.norm(quat, axis=2)
    inv = 1.0 / st.quaternion_sigma
    n_k = qd.shape[0] * n_s
    rows.append(np.repeat(n_rows + np.arange(n_k), 4))
    cols.append((col_q + np.arange(n_s)[:, None, None] * n_q + qd[None]).ravel())
    vals.append((quat / norm[..., None] * inv).ravel())
    res.append(((norm - 1.0) * inv).ravel())
    n_rows += n_k
    jac = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                        shape=(n_rows, len(x)))
    return _Terms(np.concatenate(res), jac, n_robust, pos)


def _robust(t: _Terms, kappa: float) -> tuple[float, np.ndarray]:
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


def _pose_blocks(p: _Problem, free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How the normal equations over the columns ``free`` (bool) split: the positions among
    the free columns (S', Q) of the pose DOFs of each scan whose pose only its own terms touch
    (every free scan's but the standard one's, which the clavicle term of :func:`_terms` ties
    to every other scan's), and the positions (G,) of the rest (bones, offsets, the standard
    pose), shared by all scans."""
    n_b, n_s, _ = p.sizes
    n_q = p.skeleton.n_pose_dofs
    tied = p.standard if p.standard is not None and n_s > 1 else None
    cols = n_b + np.arange(n_s)[:, None] * n_q + np.arange(n_q)               # (S, Q)
    own = free[cols].all(axis=1) & (np.arange(n_s) != tied)
    blocks = (np.cumsum(free) - 1)[cols[own]]
    shared = np.ones(int(free.sum()), dtype=bool)
    shared[blocks.ravel()] = False
    return blocks, np.flatnonzero(shared)


def _damped_step(h: sp.csr_matrix, g: np.ndarray, lam: float, blocks: np.ndarray, shared: np.ndarray
                 ) -> np.ndarray:
    """The step solving (H + lam diag(diag H + 1e-9)) step = -g, H (n, n) symmetric and
    block-diagonal on ``blocks`` (S', K) apart from the ``shared`` columns (:func:`_pose_blocks`).

    The blocks are eliminated first (a Schur complement onto the shared columns): with
    A_s = L_s L_s^T and [Z_s | z_s] = L_s^-1 [C_s | r_s] (C_s the block's coupling to the
    shared columns), the shared step solves (D - sum Z_s^T Z_s) x = r - sum Z_s^T z_s, and
    each block's is L_s^-T (z_s - Z_s x). The factorisations cost linear in the number of
    scans, where one of the dense H is cubic (a 69-pose subject has ~5000 unknowns).
    Raises LinAlgError if the damped matrix is not positive definite.
    """
    damping = lam * (h.diagonal() + 1e-9)
    rhs = -g
    n_blocks, k = blocks.shape
    local = blocks.ravel()
    rows = h[local]
    own = rows[:, local].tocoo()                      # block-diagonal by construction
    a = np.zeros((n_blocks, k, k))
    a[own.row // k, own.row % k, own.col % k] = own.data
    a[:, np.arange(k), np.arange(k)] += damping[blocks]
    chol = np.linalg.cholesky(a)
    coupled = np.concatenate([rows[:, shared].toarray(), rhs[local, None]], axis=1)
    z = np.linalg.solve(chol, coupled.reshape(n_blocks, k, -1))               # (S', K, G + 1)
    flat = z.reshape(n_blocks * k, -1)
    step = np.empty(len(g))
    if len(shared):
        reduced = h[shared][:, shared].toarray() - flat[:, :-1].T @ flat[:, :-1]
        reduced[np.diag_indices_from(reduced)] += damping[shared]
        step[shared] = scipy.linalg.cho_solve(scipy.linalg.cho_factor(reduced, overwrite_a=True),
                                              rhs[shared] - flat[:, :-1].T @ flat[:, -1])
    back = z[..., -1] - z[..., :-1] @ step[shared]
    step[local] = np.linalg.solve(np.swapaxes(chol, -1, -2), back[..., None])[..., 0].ravel()
    return step


def _levenberg_marquardt(p: _Problem, x: np.ndarray, active: np.ndarray, free: np.ndarray,
                         kappa: float) -> tuple[np.ndarray, float, int, bool]:
    """Minimise the energy with Cauchy scale ``kappa`` over the columns ``free`` (bool) from x.

    Each iteration reweights (IRLS), solves the damped normal equations (by scan blocks,
    :func:`_damped_step`) and keeps the step only if the robust energy drops.
    Returns x, energy, iterations and whether the relative decrease fell below tolerance.
    """
    st = p.settings
    blocks, shared = _pose_blocks(p, free)
    terms = _terms(p, x, active)
    cost, w = _robust(terms, kappa)
    lam = 1e-3
    for it in range(1, st.max_iterations + 1):
        jw = sp.diags(np.sqrt(w)) @ terms.jac[:, free]
        h = (jw.T @ jw).tocsr()
        g = jw.T @ (np.sqrt(w) * terms.r)
        while True:
            try:
                step = _damped_step(h, g, lam, blocks, shared)
            except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
                step = None
            if step is not None:
                trial = x.copy()
                trial[free] += step
                t_new = _terms(p, trial, active)
                c_new, w_new = _robust(t_new, kappa)
                if c_new < cost:
                    break
            lam *= 4.0
            if lam > 1e12:
                return x, cost, it, True  # no step lowers the energy: a minimum to precision
        decrease = cost - c_new
        x, terms, cost, w = trial, t_new, c_new, w_new
        lam = max(lam / 3.0, 1e-9)
        if decrease <= st.tolerance * max(cost, 1.0):
            return x, cost, it, True
    return x, cost, st.max_iterations, False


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


def _wrapped(angles: np.ndarray) -> np.ndarray:
    """Angles (radians) in (-pi, pi]."""
    return np.pi - np.mod(np.pi - angles, 2.0 * np.pi)


def _with_canonical_shoulders(p: _Problem, x: np.ndarray) -> np.ndarray:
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
    rest = scale * joint_centres(forward_kinematics(skeleton, skeleton.zero_pose()[None], skeleton.rest_bones()))[0]
    model = scale * rest_markers
    out_s, out_j, out_c = [], [], []
    for j in np.unique(marker_joint):
        idx = np.flatnonzero(marker_joint == j)
        for s in np.flatnonzero(active[:, idx].sum(axis=1) >= 3):
            use = idx[active[s, idx]]
            _, rot, t = kabsch(model[use], measured[s, use], scale=False)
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
    rows = _cube_rows(skeleton)
    sigma = np.hypot(regressor.rms_m[ok] / np.sqrt(3.0), floor_m)
    return (np.array([rows[c] for c in np.asarray(regressor.joints)[ok]], dtype=np.int64),
            centres[ok], sigma, ok)


def fit_subject(skeleton: Skeleton, model: MarkerModel, rest_markers: np.ndarray, measured: np.ndarray,
                standard: int | None, settings: IkSettings = IkSettings()) -> SubjectFit:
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
    use_prior = settings.use_prior and standard is not None
    scale = placements[standard][0] if standard is not None else float(np.median([p[0] for p in placements]))
    offsets = scale * rest_offsets(skeleton, model.marker_joint, rest_markers)
    n_b = skeleton.n_bone_dofs
    poses_only = np.zeros(n_b + q0.size + offsets.size, dtype=bool)
    poses_only[n_b:n_b + q0.size] = True
    iterations = 0
    for _ in range(settings.rejection_rounds + 1):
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
        problem = _Problem(skeleton, np.asarray(model.marker_joint), measured, offsets, settings,
                           np.full(len(rows), standard if use_prior else 0, dtype=np.int64), rows, targets,
                           sigmas, *bone_prior(skeleton, scale, settings.bone_sigma_rel), standard)
        # Poses alone first, guided by the segment-wise joint centres, in plain least squares:
        # from the standing initial guess a seated leg or a raised arm is far off, and a
        # robust loss would discount exactly the markers that must pull it into place.
        seg_s, seg_j, seg_c = segment_targets(skeleton, problem.marker_joint, rest_markers, scale, measured, active)
        guided = dataclasses.replace(
            problem, prior_scans=np.concatenate([problem.prior_scans, seg_s]),
            prior_rows=np.concatenate([rows, seg_j]), prior_targets=np.concatenate([targets, seg_c]),
            prior_sigmas=np.concatenate([sigmas, np.full(len(seg_j), settings.segment_sigma_m)]))
        x, _, its, _ = _levenberg_marquardt(guided, problem.join(b, q0, offsets), active, poses_only, np.inf)
        x = _with_canonical_shoulders(problem, x)
        x, cost, its_all, converged = _levenberg_marquardt(problem, x, active, np.ones_like(poses_only),
                                                           settings.robust_scale)
        iterations += its + its_all
        residuals = _terms(problem, x, active).markers - measured
        error = np.where(active, np.linalg.norm(np.nan_to_num(residuals), axis=2), 0.0)
        # Only the worst offenders: a mislabelled marker drags its neighbours (and, in the
        # standard scan, the prior) along, and those must not be rejected with it.
        bad = (error > settings.reject_m) & (error >= 0.5 * error.max())
        if not bad.any():
            break
        # Start again without them: a mislabelled marker may have led the first fit astray,
        # and the prior is re-predicted from the standard scan's remaining landmarks.
        active &= ~bad
    b, q, offsets = problem.split(x)
    status = np.where(active, USED, np.where(present, REJECTED, ABSENT)).astype(np.int8)
    sq = np.where(active, (np.nan_to_num(residuals)**2).sum(axis=2), 0.0)
    rms = np.sqrt(sq.sum(axis=1) / np.maximum(active.sum(axis=1), 1))
    return SubjectFit(b, q, offsets, residuals, status,
                      joint_centres(forward_kinematics(skeleton, q, b)), used, cost, iterations, converged, rms)
