"""The multi-identity model of Allen et al. 2006 (§4.2, eq. 13): c = W x + c̄ learned by a
winner-take-all EM through the corrective enveloping function.

Every subject beta (many-pose and two-pose alike) has a latent x_beta ~ N(0, I) (K dims); its
character vector is c_beta = W x_beta + c̄ = (v̄, b, k), the enveloping weights s are shared and
every scan a has its own pose q_a. The energy is eq. 8 with c replaced by W x + c̄, summed over
subjects, plus the latent prior::

    E = sum_beta [ data_beta / (2 sigma_v^2) + eq. 9_beta / (2 sigma_b^2) + eq. 11_beta / (2 sigma_k^2)
                   + |x_beta|^2 / 2 ] + |W|^2 / (2 tau^2)

(the last a weak Gaussian prior on the components, one tau per part of c so that no unit
dominates: with fewer subjects than components the MAP W is otherwise not unique).

The EM alternates blocks (§4.2.1), each kept only if it lowers E:

- ``basis``: the dress and offset rows of [c̄ W] given x, q, b, s. f is linear in them: each
  vertex's posed position is A_ai (v̄_i + sum_c omega_ac k_ci) + t_ai, so every vertex's mean,
  components and key offsets are one small least-squares problem over all scans of all
  subjects (A^T A taken as a multiple of I as in :func:`scanfit.fit.solve_offsets`, eq. 11
  linearised around the neighbours), then mirror-averaged;
- ``bones``: the bone rows of [c̄ W] by Levenberg-Marquardt (data and eq. 9, exact Jacobians);
- ``latents``: each subject's x by Levenberg-Marquardt (:func:`fit_latent`);
- ``poses``: each scan's q by :func:`scanfit.fit.solve_poses`.

x is initialised by PCA of the subjects' (IK) bone DOFs, each DOF standardised (§4.2.2); only
the first ``offset_components`` columns of W carry offsets k (§4.2.3: 3 of 9). The variances
are re-estimated in closed form (eq. 12) once, at the start of a chosen iteration. s is kept
at its initial value (the many-pose character's, or the initial weights).

Shapes: S subjects, T scans over all subjects, V vertices, B bone DOFs, Q pose DOFs, N offset
rows, K latent dims, Ko = offset components. Metres and radians.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from . import correctives as cv
from . import fit
from .body_model import BodyModel, Identity
from .skinning import kinematics

STEPS = ("basis", "bones", "latents", "poses")
# Prior standard deviations tau of the components' entries, by part (metres, metres / radians,
# metres): weak beside the data (a 1 mm noise weighs 1e6 per observation against 1e2 here).
TAU = {"dress": 0.1, "bones": 0.1, "offsets": 0.01}


@dataclass(frozen=True, eq=False)
class Subject:
    """One training (or new) subject: its id, matched scans and eq. 9 prior (:class:`fit.FitData`),
    the starting poses (T_beta, Q) and bones (B,) (marker IK) and its scans' ids."""

    id: str
    data: fit.FitData
    poses: np.ndarray
    bones: np.ndarray
    scan_ids: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class Basis:
    """[c̄ W] by part, row 0 the mean c̄, row m the component m: dress (K+1, V, 3), bones
    (K+1, B), offsets (Ko+1, N, 3) (the other components' offsets are zero)."""

    dress: np.ndarray
    bones: np.ndarray
    offsets: np.ndarray

    @property
    def n_latent(self) -> int:
        return len(self.dress) - 1

    @property
    def offset_components(self) -> int:
        return len(self.offsets) - 1

    def character(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """c = W x + c̄ for x (K,): dress (V, 3), bones (B,), offsets (N, 3)."""
        z = np.concatenate([[1.0], np.asarray(x, dtype=np.float64)])
        return (np.tensordot(z, self.dress, 1), z @ self.bones,
                np.tensordot(z[:len(self.offsets)], self.offsets, 1))

    def vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """c̄ (L,) and W (L, K) in the layout of :class:`scanfit.body_model.BodyModel`."""
        k, ko = self.n_latent, self.offset_components
        offsets = np.zeros((k + 1,) + self.offsets.shape[1:])
        offsets[:ko + 1] = self.offsets
        stacked = np.concatenate([self.dress.reshape(k + 1, -1), self.bones, offsets.reshape(k + 1, -1)], axis=1)
        return stacked[0], stacked[1:].T.copy()

    @classmethod
    def from_vectors(cls, mean: np.ndarray, components: np.ndarray, n_vertices: int, n_bones: int,
                     offset_components: int) -> "Basis":
        """Inverse of :meth:`vectors`."""
        stacked = np.concatenate([mean[None], components.T])
        n_d = 3 * n_vertices
        return cls(stacked[:, :n_d].reshape(len(stacked), n_vertices, 3), stacked[:, n_d:n_d + n_bones].copy(),
                   stacked[:offset_components + 1, n_d + n_bones:].reshape(offset_components + 1, -1, 3))


@dataclass
class PpcaState:
    """Where the EM is: iteration, step (index into :data:`STEPS` of the next block), the basis,
    latents (S, K), poses (T, Q) of every subject's scans in subject order, weights (Z,) on
    the model's pattern, variances and a log (rows: iteration, step, energy, RMS mm)."""

    iteration: int
    step: int
    basis: Basis
    latents: np.ndarray
    poses: np.ndarray
    weights: np.ndarray
    var: fit.Variances
    log: list[tuple[int, int, float, float]] = field(default_factory=list)


def _z(x: np.ndarray) -> np.ndarray:
    return np.concatenate([[1.0], x])


def subject_character(basis: Basis, x: np.ndarray, poses: np.ndarray, weights: np.ndarray) -> fit.Character:
    """The :class:`fit.Character` of latent x (K,) at poses (T_beta, Q) with weights (Z,)."""
    dress, bones, offsets = basis.character(x)
    return fit.Character(dress, bones, poses, weights, offsets)


def poser(model: fit.Model, weights: np.ndarray) -> BodyModel:
    """A K = 0 :class:`BodyModel` over the fit structure with weights (Z,): its real-time path
    (:class:`scanfit.body_model.Identity`) poses any character far faster than :func:`fit.posed`."""
    n_v, skel = len(model.mirror), model.skeleton
    char = fit.Character(np.zeros((n_v, 3)), skel.rest_bones(), np.zeros((0, skel.n_pose_dofs)), weights,
                         np.zeros((model.correctives.n_offsets, 3)))
    return BodyModel.from_character(model, char, np.zeros((0, 3), np.int64), skel.joint_names, "")


def subject_energy(model: fit.Model, shell: BodyModel, subject: Subject, char: fit.Character,
                   var: fit.Variances, x: np.ndarray) -> tuple[float, np.ndarray]:
    """The subject's share of E (data, eq. 9, eq. 11 and the latent prior) and its posed
    scans (T_beta, V, 3); shell: :func:`poser` of the weights."""
    ident = Identity.build(shell, char.dress, char.bones, char.offsets)
    posed = ident.pose(char.poses).reshape(len(char.poses), -1, 3)
    conf = subject.data.data_weights(True)
    diff = np.where(conf[..., None] > 0, posed - np.nan_to_num(subject.data.targets), 0.0)
    e = 0.5 * float((conf[..., None] * diff ** 2).sum()) / var.v
    data = subject.data
    if data.standard is not None and len(data.prior_joints):
        frames = ident.frames(char.poses[data.standard:data.standard + 1])[0][0]
        e += 0.5 * float(((frames[data.prior_joints, :3, 3] - data.prior_centres) ** 2).sum()) / var.b
    e += 0.5 * float(((model.smoothness @ char.offsets) ** 2).sum()) / var.k + 0.5 * float(x @ x)
    return e, posed


def _basis_prior(basis: Basis) -> float:
    return 0.5 * sum(float((getattr(basis, part)[1:] ** 2).sum()) / tau ** 2 for part, tau in TAU.items())


def _segments(subjects: list[Subject]) -> list[slice]:
    ends = np.cumsum([len(s.poses) for s in subjects])
    return [slice(int(e - len(s.poses)), int(e)) for s, e in zip(subjects, ends)]


def total_energy(model: fit.Model, subjects: list[Subject], state: PpcaState) -> tuple[float, float]:
    """E at ``state`` and the RMS (mm) of the model against the matched scans over the
    observed vertices (confidence > 0)."""
    e, sq, n = _basis_prior(state.basis), 0.0, 0
    shell = poser(model, state.weights)
    for s, seg, x in zip(subjects, _segments(subjects), state.latents):
        char = subject_character(state.basis, x, state.poses[seg], state.weights)
        e_s, posed = subject_energy(model, shell, s, char, state.var, x)
        e += e_s
        seen = s.data.data_weights(False) > 0
        sq += float(((posed - np.nan_to_num(s.data.targets))[seen] ** 2).sum())
        n += int(seen.sum())
    return e, 1e3 * np.sqrt(sq / max(n, 1))


# --- linearisations ---------------------------------------------------------------------------

def scan_linearisation(model: fit.Model, weights, bones: np.ndarray, pose: np.ndarray, dress: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LBS of one scan as an affine map of the corrected dress, and its bone Jacobian.

    weights (V, J) CSR; bones (B,); pose (Q,); dress (V, 3) the corrected dress shape of the
    pose. Returns the blended transforms (V, 3, 4) sum_j s_ij M_j M̄_j^-1 (posed vertex =
    blend[:, :, :3] @ dress + blend[:, :, 3]), the posed vertices (V, 3) and d posed / d b
    (V, 3, B), the dress frames M̄ depending on b too.
    """
    kin = kinematics(model.skeleton, pose[None], bones)
    inv_dress = np.linalg.inv(kin.dress_frames)
    transforms = kin.frames[0] @ inv_dress                                   # (J, 4, 4)
    # d(M D^-1)/db = dM/db D^-1 - M D^-1 dD/db D^-1.
    d_t = (kin.dframes_db[0] @ inv_dress[:, None]
           - transforms[:, None] @ kin.ddress_db @ inv_dress[:, None])        # (J, B, 4, 4)
    n_j, n_b = d_t.shape[:2]
    blend = np.asarray(weights @ transforms[:, :3, :].reshape(n_j, 12)).reshape(-1, 3, 4)
    d_blend = np.asarray(weights @ d_t[:, :, :3, :].reshape(n_j, n_b * 12)).reshape(-1, n_b, 3, 4)
    posed = np.einsum("vab,vb->va", blend[:, :, :3], dress) + blend[:, :, 3]
    d_b = (np.einsum("vkab,vb->vak", d_blend[..., :3], dress) + d_blend[..., 3].transpose(0, 2, 1))
    return blend, posed, d_b


def _omega(model: fit.Model, weights: np.ndarray, char: fit.Character, poses: np.ndarray) -> np.ndarray:
    """RBF weights omega (T, C) of poses (T, Q) (eq. 2) by the real-time path."""
    ident = Identity.build(poser(model, weights), char.dress, char.bones, char.offsets)
    return ident.rbf_weights(ident.frames(poses)[1])


def _prior_system(model: fit.Model, subject: Subject, bones: np.ndarray, poses: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 9 residual (3C,) and its Jacobian wrt b (3C, B), unscaled; empty without a prior."""
    data = subject.data
    if data.standard is None or not len(data.prior_joints):
        return np.zeros(0), np.zeros((0, model.skeleton.n_bone_dofs))
    kin = kinematics(model.skeleton, poses[data.standard:data.standard + 1], bones)
    r = kin.frames[0, data.prior_joints, :3, 3] - data.prior_centres
    jac = kin.dframes_db[0, data.prior_joints, :, :3, 3].transpose(0, 2, 1)
    return r.ravel(), jac.reshape(-1, jac.shape[-1])


def _subject_system(model: fit.Model, basis: Basis, subject: Subject, x: np.ndarray, poses: np.ndarray,
                    weights: np.ndarray, var: fit.Variances, wrt: str) -> tuple[np.ndarray, np.ndarray]:
    """Scaled residual r and Jacobian of the subject's data and eq. 9 terms (|r|^2 / 2 is their
    share of E) wrt x (``wrt='latents'``: (R, K)) or wrt the bone DOFs b (``'bones'``: (R, B))."""
    corr = model.correctives
    char = subject_character(basis, x, poses, weights)
    w = fit.weight_matrix(model, weights)
    omega = _omega(model, weights, char, poses)
    dress = cv.corrected_dress(corr, char.dress, char.offsets, omega)
    conf = subject.data.data_weights(True)
    targets = np.nan_to_num(subject.data.targets)
    rs, jacs = [], []
    for p in range(len(poses)):
        blend, posed, d_b = scan_linearisation(model, w, char.bones, poses[p], dress[p])
        scale = np.sqrt(conf[p] / var.v)[:, None]
        rs.append((scale * (posed - targets[p])).ravel())
        if wrt == "bones":
            jacs.append((scale[..., None] * d_b).reshape(-1, d_b.shape[-1]))
            continue
        # Columns m: A (v̄_m + sum_c omega_c k_m) + (d f / d b) b_m for component m.
        n_o = basis.offset_components
        comps = np.stack([cv.corrected_dress(corr, basis.dress[m], basis.offsets[m] if m <= n_o
                                             else np.zeros_like(char.offsets), omega[p:p + 1])[0]
                          for m in range(1, basis.n_latent + 1)])                 # (K, V, 3)
        j = np.einsum("vab,mvb->vam", blend[:, :, :3], comps) + d_b @ basis.bones[1:].T
        jacs.append((scale[..., None] * j).reshape(-1, basis.n_latent))
    r_prior, j_prior = _prior_system(model, subject, char.bones, poses)
    rs.append(r_prior / np.sqrt(var.b))
    jacs.append((j_prior if wrt == "bones" else j_prior @ basis.bones[1:].T) / np.sqrt(var.b))
    return np.concatenate(rs), np.concatenate(jacs)


# --- the blocks -----------------------------------------------------------------------------

def fit_latent(model: fit.Model, basis: Basis, subject: Subject, x: np.ndarray, poses: np.ndarray,
               weights: np.ndarray, var: fit.Variances, iterations: int = 3) -> np.ndarray:
    """Levenberg-Marquardt on one subject's latent x (K,) with everything else fixed: data,
    eq. 9 and eq. 11 through c = W x + c̄, and the prior |x|^2 / 2. Exact Jacobians of the data
    and eq. 9 terms (eq. 11 is quadratic in x and enters through its exact Gauss-Newton block);
    a step is kept only if it lowers the subject's energy."""
    x = np.asarray(x, dtype=np.float64).copy()
    if basis.n_latent == 0:
        return x
    n_o = basis.offset_components
    # Eq. 11 of k(x) = k̄ + sum_m x_m k_m: residual D k̄ + sum_m x_m D k_m.
    d_k = np.stack([model.smoothness @ basis.offsets[m] for m in range(n_o + 1)])   # (Ko+1, E', 3)
    k_jac = np.zeros((d_k[0].size, basis.n_latent))
    k_jac[:, :n_o] = d_k[1:].reshape(n_o, -1).T

    shell = poser(model, weights)

    def energy(x_):
        return subject_energy(model, shell, subject, subject_character(basis, x_, poses, weights), var, x_)[0]

    current = energy(x)
    lam = 1e-3
    for _ in range(iterations):
        r, jac = _subject_system(model, basis, subject, x, poses, weights, var, "latents")
        r_k = np.tensordot(_z(x)[:n_o + 1], d_k, 1).ravel() / np.sqrt(var.k)
        h = jac.T @ jac + k_jac.T @ k_jac / var.k + np.eye(len(x))
        g = jac.T @ r + k_jac.T @ r_k / np.sqrt(var.k) + x
        while lam < 1e8:
            trial = x - np.linalg.solve(h + lam * np.diag(np.diag(h)), g)
            e = energy(trial)
            if e < current:
                x, current, lam = trial, e, lam * 0.3
                break
            lam *= 10.0
        else:
            break
    return x


def solve_bones(model: fit.Model, subjects: list[Subject], state: PpcaState, iterations: int = 3) -> Basis:
    """Levenberg-Marquardt on the bone rows of [c̄ W] (B (K+1) unknowns), b_beta = W_b x_beta + b̄;
    the data and eq. 9 terms of every subject and the components' prior. Keeps only steps
    that lower E."""
    basis = state.basis
    n_b, n_z = basis.bones.shape[1], basis.n_latent + 1
    ridge = np.kron(np.diag(np.r_[0.0, np.full(n_z - 1, 1.0 / TAU["bones"] ** 2)]), np.eye(n_b))

    def energy(b: Basis) -> float:
        return total_energy(model, subjects, replace(state, basis=b))[0]

    current, lam = energy(basis), 1e-3
    for _ in range(iterations):
        h = ridge.copy()
        theta = basis.bones.ravel()
        g = ridge @ theta
        for s, seg, x in zip(subjects, _segments(subjects), state.latents):
            r, jac = _subject_system(model, basis, s, x, state.poses[seg], state.weights, state.var, "bones")
            z = _z(x)
            h += np.kron(np.outer(z, z), jac.T @ jac)
            g += np.kron(z, jac.T @ r)
        while lam < 1e8:
            trial = replace(basis, bones=(theta - np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-12), g)
                                          ).reshape(basis.bones.shape))
            e = energy(trial)
            if e < current:
                basis, current, lam = trial, e, lam * 0.3
                break
            lam *= 10.0
        else:
            break
    return basis


def solve_basis(model: fit.Model, subjects: list[Subject], state: PpcaState, chunk: int = 128,
                only_if_lower: bool = True) -> Basis:
    """The dress and offset rows of [c̄ W] minimising E given x, q, b and s (one block-Jacobi
    sweep: each vertex's dress mean and components and all its key offsets together, eq. 11
    linearised around the neighbours' current offsets), mirror-averaged; kept only if E drops.
    """
    corr, basis = model.correctives, state.basis
    n_v, n_k, n_o = len(basis.dress[0]), basis.n_latent, basis.offset_components
    segments = _segments(subjects)
    blends, rhs, conf, omega, zs = [], [], [], [], []
    shell = poser(model, state.weights)
    for s, seg, x in zip(subjects, segments, state.latents):
        char = subject_character(basis, x, state.poses[seg], state.weights)
        ident = Identity.build(shell, char.dress, char.bones, char.offsets)
        frames, rbf_rot = ident.frames(char.poses)
        transforms = (frames @ ident.inverse_dress)[:, :, :3, :]                   # (T_beta, J, 3, 4)
        c = s.data.data_weights(True) / state.var.v
        for p in range(len(char.poses)):
            blend = np.asarray(shell.weights @ transforms[p].reshape(len(transforms[p]), 12)).reshape(-1, 3, 4)
            a = blend[..., :3]
            blends.append((a ** 2).sum(axis=(1, 2)) / 3.0)
            rhs.append(np.einsum("vba,vb->va", a, np.nan_to_num(s.data.targets[p]) - blend[..., 3]))
            conf.append(c[p])
            zs.append(_z(x))
        omega.append(ident.rbf_weights(rbf_rot))
    ata, rhs, conf = np.stack(blends), np.stack(rhs), np.stack(conf)             # (T, V), (T, V, 3), (T, V)
    omega, zs = np.concatenate(omega), np.stack(zs)                               # (T, C), (T, K+1)
    zo = zs[:, :n_o + 1]
    z_subjects = np.stack([_z(x)[:n_o + 1] for x in state.latents])
    gram_z = z_subjects.T @ z_subjects                                            # eq. 11 summed over subjects
    # Each vertex's offset rows, padded to the largest count (as in fit.solve_offsets).
    order = np.argsort(corr.offset_vertex, kind="stable")
    counts = np.bincount(corr.offset_vertex, minlength=n_v)
    n_max = int(counts.max()) if len(counts) else 0
    rank = np.arange(len(order)) - np.repeat(np.cumsum(counts) - counts, counts)
    slots = np.full((n_v, n_max), -1)
    slots[corr.offset_vertex[order], rank] = order
    gram = model.smoothness.T @ model.smoothness
    diag = gram.diagonal()
    neighbours = np.stack([gram @ o - diag[:, None] * o for o in basis.offsets])    # (Ko+1, N, 3)
    n_d, n_e = n_k + 1, n_o + 1
    size = n_d + n_max * n_e
    prior = np.zeros(size)
    prior[1:n_d] = 1.0 / TAU["dress"] ** 2
    prior[n_d:] = np.tile(np.r_[0.0, np.full(n_o, 1.0 / TAU["offsets"] ** 2)], n_max)
    new_dress, new_offsets = np.zeros_like(basis.dress), basis.offsets.copy()
    for start in range(0, n_v, chunk):
        vs = np.arange(start, min(start + chunk, n_v))
        rows = slots[vs]
        present = rows >= 0
        safe = np.where(present, rows, 0)
        om = np.where(present[None], omega[:, corr.offset_key[safe]], 0.0)         # (T, v, n)
        phi = np.concatenate([np.broadcast_to(zs[:, None, :], (len(zs), len(vs), n_d)),
                              (om[..., None] * zo[:, None, None, :]).reshape(len(zs), len(vs), -1)], axis=2)
        cw = (conf[:, vs] * ata[:, vs])                                             # (T, v)
        pt = phi.transpose(1, 2, 0)                                                 # (v, P, T)
        h = (pt * cw.T[:, None, :]) @ phi.transpose(1, 0, 2)                        # (v, P, P)
        g = (pt * conf[:, vs].T[:, None, :]) @ rhs[:, vs].transpose(1, 0, 2)        # (v, P, 3)
        h[:, np.arange(size), np.arange(size)] += prior
        # Eq. 11 per subject, linearised: d_r k_r - (neighbours' sum), summed with z z^T.
        d_r = np.where(present, diag[safe], 0.0) / state.var.k                      # (v, n)
        block = d_r[:, :, None, None] * gram_z                                      # (v, n, e, e)
        nb = np.where(present[None, ..., None], neighbours[:, safe], 0.0)           # (e, v, n, 3)
        g_nb = -np.einsum("ef,fvna->vnea", gram_z, nb) / state.var.k
        for i in range(n_max):
            sl = slice(n_d + i * n_e, n_d + (i + 1) * n_e)
            h[:, sl, sl] += block[:, i]
            g[:, sl] += g_nb[:, i]
        # Absent slots: unit diagonal (their rows are otherwise empty; the solution there is 0).
        h[:, np.arange(n_d, size), np.arange(n_d, size)] += np.repeat(~present, n_e, axis=1)
        sol = np.linalg.solve(h, g)                                                 # (v, P, 3)
        new_dress[:, vs] = sol[:, :n_d].transpose(1, 0, 2)
        off = sol[:, n_d:].reshape(len(vs), n_max, n_e, 3)
        new_offsets[:, rows[present]] = off[present].transpose(1, 0, 2)
    md, mo = model.mirrors["dress"], model.mirrors["offsets"]
    trial = Basis(np.stack([md.expand(md.project(d.ravel())).reshape(d.shape) for d in new_dress]), basis.bones,
                  np.stack([mo.expand(mo.project(o.ravel())).reshape(o.shape) for o in new_offsets]))
    if not only_if_lower:
        return trial
    before = total_energy(model, subjects, state)[0]
    return trial if total_energy(model, subjects, replace(state, basis=trial))[0] < before else basis


# --- initialisation and the estimator ----------------------------------------------------------

def bone_latents(bones: np.ndarray, n_components: int, seed: int = 0) -> np.ndarray:
    """§4.2.2: x (S, K) from PCA of the subjects' bone DOFs (S, B), each DOF standardised so
    that lengths and carrying angles weigh alike; scores scaled to unit variance. Components
    beyond the data's rank start at small seeded random values (zero would be a fixed point
    of the alternation)."""
    bones = np.asarray(bones, dtype=np.float64)
    n_s = len(bones)
    std = bones.std(axis=0)
    centred = (bones - bones.mean(axis=0)) / np.where(std > 0, std, 1.0)
    u, sv, _ = np.linalg.svd(centred, full_matrices=False)
    x = np.random.default_rng(seed).normal(scale=0.1, size=(n_s, n_components))
    rank = int(min(n_components, (sv > 1e-9 * max(sv.max(initial=0.0), 1e-300)).sum()))
    x[:, :rank] = u[:, :rank] * np.sqrt(max(n_s - 1, 1))
    return x


class PPCA:
    """Winner-take-all EM for c = W x + c̄ (module docstring), scikit-learn style.

    n_components: K (the paper's 9); offset_components: leading components carrying k (3);
    iterations: EM sweeps over :data:`STEPS`; variance_iteration: the sweep at whose start
    eq. 12 re-estimates the variances (None: never); latent_iterations, bone_iterations,
    pose_iterations: Levenberg-Marquardt steps per subject / bone block / scan and sweep;
    seed: for the components beyond the bones' rank.
    Fitted attributes: ``basis_``, ``latents_`` (S, K), ``poses_`` (T, Q), ``variances_``, ``log_``.
    """

    def __init__(self, n_components: int = 9, offset_components: int = 3, iterations: int = 3,
                 variance_iteration: int | None = 1, latent_iterations: int = 3, bone_iterations: int = 2,
                 pose_iterations: int = 2, seed: int = 0):
        if not 0 <= offset_components <= n_components:
            raise ValueError("PPCA: offset_components must be within 0..n_components")
        self.n_components, self.offset_components = n_components, offset_components
        self.iterations, self.variance_iteration = iterations, variance_iteration
        self.latent_iterations, self.bone_iterations, self.pose_iterations = (latent_iterations, bone_iterations,
                                                                              pose_iterations)
        self.seed = seed

    def initial_state(self, model: fit.Model, subjects: list[Subject], weights: np.ndarray,
                      offsets: np.ndarray | None = None, var: fit.Variances = fit.Variances()) -> PpcaState:
        """x from PCA of the bones, b̄ and W_b by least squares on them, then the dress and offset
        rows from the data (:func:`solve_basis`); ``offsets`` (N, 3): a starting k̄ (e.g. the
        many-pose character's)."""
        bones = np.stack([s.bones for s in subjects])
        x = bone_latents(bones, self.n_components, self.seed)
        z = np.column_stack([np.ones(len(x)), x])
        reg = np.diag(np.r_[0.0, np.full(self.n_components, 1e-6)])
        bone_rows = np.linalg.solve(z.T @ z + reg, z.T @ bones)
        n_v, n_n = len(model.mirror), model.correctives.n_offsets
        k0 = np.zeros((self.offset_components + 1, n_n, 3))
        if offsets is not None:
            k0[0] = offsets
        basis = Basis(np.zeros((self.n_components + 1, n_v, 3)), bone_rows, k0)
        poses = np.concatenate([s.poses for s in subjects])
        state = PpcaState(0, 0, basis, x, poses, np.asarray(weights, dtype=np.float64), var)
        # The dress starts from nothing: the first solve is kept whatever the placeholder's energy.
        state.basis = solve_basis(model, subjects, state, only_if_lower=False)
        return state

    def step(self, model: fit.Model, subjects: list[Subject], state: PpcaState) -> PpcaState:
        """Run the next block of the EM and return the new state (the input is not changed)."""
        from .variances import estimate

        if self.done(state):
            return state
        name, var = STEPS[state.step], state.var
        if state.step == 0 and state.iteration == self.variance_iteration:
            var = estimate(pooled_residuals(model, subjects, state), model, var)
        state = replace(state, var=var, log=list(state.log))
        if name == "basis":
            state.basis = solve_basis(model, subjects, state)
        elif name == "bones":
            state.basis = solve_bones(model, subjects, state, self.bone_iterations)
        elif name == "latents":
            state.latents = np.stack([
                fit_latent(model, state.basis, s, x, state.poses[seg], state.weights, var, self.latent_iterations)
                for s, seg, x in zip(subjects, _segments(subjects), state.latents)])
        else:
            poses = state.poses.copy()
            for s, seg, x in zip(subjects, _segments(subjects), state.latents):
                char = subject_character(state.basis, x, poses[seg], state.weights)
                poses[seg] = fit.solve_poses(model, s.data, char, var, self.pose_iterations).poses
            state.poses = poses
        energy, rms = total_energy(model, subjects, state)
        state.log.append((state.iteration, state.step, energy, rms))
        state.step += 1
        if state.step == len(STEPS):
            state.iteration, state.step = state.iteration + 1, 0
        return state

    def done(self, state: PpcaState) -> bool:
        return state.iteration >= self.iterations

    def fit(self, model: fit.Model, subjects: list[Subject], weights: np.ndarray,
            offsets: np.ndarray | None = None, state: PpcaState | None = None,
            callback: Callable[[PpcaState], None] | None = None) -> "PPCA":
        """Learn [c̄ W] from ``subjects`` (from ``state`` if given, e.g. a checkpoint); ``callback``
        gets the state after every block."""
        state = state or self.initial_state(model, subjects, weights, offsets)
        while not self.done(state):
            state = self.step(model, subjects, state)
            if callback is not None:
                callback(state)
        self.state_ = state
        self.basis_, self.latents_, self.poses_ = state.basis, state.latents, state.poses
        self.variances_, self.log_ = state.var, state.log
        return self

    def transform(self, model: fit.Model, subjects: list[Subject], rounds: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """x (S', K) and poses (T', Q) of new subjects with the learned model fixed: x from 0,
        alternating :func:`fit_latent` and :func:`scanfit.fit.solve_poses`."""
        return fit_subjects(model, self.basis_, subjects, self.state_.weights, self.variances_, rounds,
                            self.latent_iterations, self.pose_iterations)


def fit_subjects(model: fit.Model, basis: Basis, subjects: list[Subject], weights: np.ndarray,
                 var: fit.Variances, rounds: int = 3, latent_iterations: int = 3, pose_iterations: int = 2
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Latents (S, K) from 0 and poses (T, Q) from the subjects' own of subjects not in training,
    the model fixed: ``rounds`` of poses then latent."""
    xs, poses = [], []
    for s in subjects:
        x, q = np.zeros(basis.n_latent), np.asarray(s.poses, dtype=np.float64)
        for _ in range(rounds):
            q = fit.solve_poses(model, s.data, subject_character(basis, x, q, weights), var, pose_iterations).poses
            x = fit_latent(model, basis, s, x, q, weights, var, latent_iterations)
        xs.append(x)
        poses.append(q)
    return np.stack(xs).reshape(len(subjects), basis.n_latent), np.concatenate(poses)


def pooled_residuals(model: fit.Model, subjects: list[Subject], state: PpcaState) -> fit.Residuals:
    """Every subject's :class:`fit.Residuals` at ``state`` stacked into one (for eq. 12 over the
    whole training set; the weight terms, shared, are taken once)."""
    parts = [fit.residuals(model, s.data, subject_character(state.basis, x, state.poses[seg], state.weights))
             for s, seg, x in zip(subjects, _segments(subjects), state.latents)]
    return fit.Residuals(np.concatenate([p.data for p in parts]), np.concatenate([p.data_weights for p in parts]),
                         np.concatenate([p.prior for p in parts]), parts[0].weights,
                         np.concatenate([p.offsets for p in parts]), parts[0].sums)
