"""The joint-centre regressor of eq. 9 (Allen et al. 2006, §4.1.1): heuristic joint centres h_j
as fixed affine combinations of a standing scan's landmarks.

It is learned once, at the template build, from bodies whose joint centres are known (sampled
MakeHuman bodies, passed in as arrays), posed near rest (:func:`posed_copies`); the number of
landmarks per joint is chosen by cross-validation (:func:`learn_joint_regressor`).

Shapes: M landmarks (the template's markers), C regressed joint centres (one per joint cube),
J skeleton joints, N training bodies. Metres and radians.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from scanfit.body.skeleton import Skeleton, rest_joint_centres


def cube_rows(skeleton: Skeleton) -> dict[str, int]:
    """Cube name -> the first joint sitting at it (twist frames share their base's cube)."""
    rows: dict[str, int] = {}
    for j, cube in enumerate(skeleton.cube_names):
        rows.setdefault(cube, j)
    return rows


def regressor_joints(skeleton: Skeleton) -> tuple[str, ...]:
    """(C,) the joint cubes the regressor predicts: every cube of the skeleton, in joint order."""
    return tuple(cube_rows(skeleton))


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
    rows = cube_rows(skeleton)
    cube_of = np.array([rows[c] for c in skeleton.cube_names])
    # Adjacency of the cube graph: a joint's cube and its parent's.
    adjacent = np.eye(skeleton.n_joints, dtype=bool)
    for j, p in enumerate(skeleton.parents):
        if p >= 0:
            adjacent[cube_of[j], cube_of[p]] = adjacent[cube_of[p], cube_of[j]] = True
    within = np.linalg.matrix_power(adjacent.astype(np.int64), reach) > 0
    centres = rest_joint_centres(skeleton)
    out = np.zeros((len(joints), len(marker_joint)), dtype=bool)
    for c, cube in enumerate(joints):
        j = rows[cube]
        allowed = np.flatnonzero(within[j, cube_of[marker_joint]])
        dist = np.linalg.norm(rest_landmarks[allowed] - centres[j], axis=1)
        out[c, allowed[np.argsort(dist)[:k]]] = True
    return out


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


def learn_joint_regressor(skeleton: Skeleton, marker_joint: np.ndarray, rest_landmarks: np.ndarray,
                          landmarks: np.ndarray, centres: np.ndarray, rng: np.random.Generator,
                          ks: tuple[int, ...] = (4, 6, 8, 11, 14, 18), noise_m: float = 0.004,
                          copies: int = 4, posture_sigma_rad: float = 0.15) -> JointRegressor:
    """The regressor learned from training bodies at rest: landmarks (N, M, 3) and true joint
    centres (N, C, 3) of the :func:`regressor_joints`, metres.

    marker_joint: (M,) joint each landmark rides on; rest_landmarks: (M, 3) the template's;
    rng: draws the postures (``copies`` per body, :func:`posed_copies`). ks: candidate numbers
    of landmarks per joint centre, chosen per joint by cross-validation; noise_m: landmark
    noise per axis the fit is regularised for (metres).
    """
    joints = regressor_joints(skeleton)
    n_bodies = len(landmarks)
    landmarks, centres = posed_copies(skeleton, marker_joint, joints, landmarks, centres, copies,
                                      posture_sigma_rad, rng)
    supports = np.stack([regressor_support(skeleton, marker_joint, rest_landmarks, joints, k) for k in ks])
    # Folds by body: a body's postures are not independent of each other.
    body = np.repeat(np.arange(n_bodies), copies)
    rms = np.stack([cross_validated_rms(landmarks, centres, sup, noise_m, body=body) for sup in supports])
    best = np.argmin(rms, axis=0)
    support = supports[best, np.arange(len(joints))]
    weights = fit_joint_regressor(landmarks, centres, support, noise_m)
    return JointRegressor(joints, weights, landmarks, centres, noise_m, rms[best, np.arange(len(joints))])
