"""The multi-identity model of Allen et al. 2006 (§4.2, eq. 13): c = W x + c̄ learned by a
winner-take-all EM through the corrective enveloping function.

Every subject beta (many-pose and two-pose alike) has a latent x_beta ~ N(0, I) (K dims); its
character vector is c_beta = W x_beta + c̄ = (v̄, b, k), the enveloping weights s are shared and
every scan a has its own pose q_a. The energy is eq. 8 with c replaced by W x + c̄, summed over
subjects, plus the latent prior::

    E = sum_beta [ data_beta / (2 sigma_v^2) + eq. 9_beta / (2 sigma_b^2) + |x_beta|^2 / 2 ]
        + sum_m eq. 11(k_m) / (2 sigma_k^2) + |W|^2 / (2 tau^2) + |k̄|^2 / (2 tau_k^2)
        + eq. 10(s) / (2 sigma_s^2) + row sums

Eq. 11 is a prior on the mean offsets and on each offset component k_m (a smooth basis gives
smooth offsets to everyone), not on each subject's k(x): on k(x) it would pull the latents
towards whatever x makes the components cancel the mean's roughness, against the data (eq. 12
gives it far more Gaussians than the data has). The last terms are Gaussian priors on the
components, one tau per part of c so that no unit dominates (with fewer subjects than
components the MAP W is otherwise not unique), and on the mean offsets k̄. The offset
components' is tight, TAU["offsets"] = 1 mm, the size of the truth's identity-dependent part of
the pose-dependent deformation (0.6 mm, 1.0 mm on the arms, bench ppca
``truth_pose_dependent_rms_mm.identity``): with two to six pose-dense subjects each column of
W_k otherwise fits their noise (5-14 mm RMS per subject at 1 cm on the medium world's true
correspondences). Measured against 1 cm (bench ppca novel poses, ours / single_person, mm):
small world 11.77 / 11.73 against 11.98 / 11.77, on its true correspondences 4.42 / 4.12
against 5.01 / 4.23; medium world 12.14 / 12.17 against 12.36 / 12.22, true correspondences
6.23 / 5.38 against 6.72 / 5.36; the training RMS rises 0.05-0.2 mm. k̄'s (TAU_MEAN_OFFSETS =
1 cm: correctives are a few cm) only bounds it: eq. 11 alone leaves a key's offsets free to
grow wherever only small or cancelling RBF weights (the interpolating RBF weights reach
-0.3..2.2) of a few scans see them; 10 cm instead changed the small world's novel poses by
under 0.05 mm.

The EM alternates blocks (§4.2.1), each kept only if it lowers E:

- ``basis``: the dress and offset rows of [c̄ W] given x, q, b and s. f is linear in them: each
  vertex's posed position is A_ai (v̄_i + sum_c omega_ac k_ci) + t_ai, so every vertex's mean
  and components are one small least-squares problem over all scans of all subjects; then the
  offset rows [k̄ W_k] minimise E exactly given the new dress (:func:`solve_offset_rows`: the
  exact 3x3 A^T A, eq. 11 coupling the neighbours, conjugate gradients);
- ``bones``: the bone rows of [c̄ W] by Levenberg-Marquardt (data and eq. 9, exact Jacobians);
- ``weights``: the shared enveloping weights s by L-BFGS-B over every subject's data
  (:func:`solve_weights`);
- ``latents``: each subject's x and its scans' poses q together by Levenberg-Marquardt
  (:func:`fit_latent`).

x is initialised by PCA of the subjects' (IK) bone DOFs, each DOF standardised (§4.2.2); only
the first ``offset_components`` columns of W carry offsets k (§4.2.3: 3 of 9, because the
paper's six pose-dense subjects over-fitted six; by default here half the pose-dense subjects,
at most 3: :func:`offset_components_for`). The variances
start as the many-pose character's eq. 12 estimates (§4.2.3: the rest of c̄ starts as the
single-person variables; without a character the paper's initial ones) and may be re-estimated in closed form (eq. 12) once, at the start of
a chosen sweep (:class:`PPCA`; by default not: pooled over k̄ and the offset components,
whose edge differences are tiny, sigma_k collapses to ~0.35 mm, 4.5x below the single fit's,
and stiffens the offsets: small world, bench ppca, train RMS 4.93 mm re-estimating at the last
sweep against 3.12 mm without; 6.19 mm after sweep 1 re-estimating at its start). s starts
from the many-pose character's weights (or the initial weights); the offsets start as the
character's k̄ (or zero) with W_k = 0 and are first solved in sweep 1, once every subject's
x and poses have been fitted: solved beside the IK poses and the bone-PCA latents they
absorbed the initial 11-32 mm misfit (k(x) of 100-400 mm on the small world).

Shapes: S subjects, T scans over all subjects, V vertices, B bone DOFs, Q pose DOFs, N offset
rows, K latent dims, Ko = offset components. Metres and radians.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
import scipy.sparse as sp

from scanfit.body import correctives as cv
from scanfit.body.model import BodyModel, Identity
from scanfit.body.skinning import kinematics
from scanfit.learning import fit

STEPS = ("basis", "bones", "weights", "latents")
# Prior standard deviations tau of the components' entries, by part (metres, metres / radians,
# metres): weak beside the data (a 1 mm noise weighs 1e6 per observation against 1e2 here).
TAU = {"dress": 0.1, "bones": 0.1, "offsets": 0.001}
TAU_MEAN_OFFSETS = 0.01  # k̄'s zero-mean Gaussian (metres)


def offset_ridge(n_rows: int) -> np.ndarray:
    """(Ko+1,) Gaussian-prior precisions of the offset rows [k̄ W_k] (1 / metres^2)."""
    return np.r_[1.0 / TAU_MEAN_OFFSETS ** 2, np.full(n_rows - 1, 1.0 / TAU["offsets"] ** 2)]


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
        """c̄ (L,) and W (L, K) in the layout of :class:`scanfit.body.model.BodyModel`."""
        k, ko = self.n_latent, self.offset_components
        offsets = np.zeros((k + 1,) + self.offsets.shape[1:])
        offsets[:ko + 1] = self.offsets
        stacked = np.concatenate([self.dress.reshape(k + 1, -1), self.bones, offsets.reshape(k + 1, -1)], axis=1)
        return stacked[0], stacked[1:].T.copy()

    @classmethod
    def from_vectors(cls, mean: np.ndarray, components: np.ndarray, n_vertices: int, n_bones: int,
                     offset_components: int) -> "Basis":
        """Inverse of :meth:`vectors`. The parts are C-contiguous copies: BLAS sums in another order
        over strided views, and a resumed EM must repeat the uninterrupted one to the last bit."""
        stacked = np.concatenate([mean[None], components.T])
        n_d = 3 * n_vertices
        return cls(np.ascontiguousarray(stacked[:, :n_d].reshape(len(stacked), n_vertices, 3)),
                   np.ascontiguousarray(stacked[:, n_d:n_d + n_bones]),
                   np.ascontiguousarray(stacked[:offset_components + 1, n_d + n_bones:].reshape(
                       offset_components + 1, -1, 3)))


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
    (:class:`scanfit.body.model.Identity`) poses any character far faster than :func:`fit.posed`."""
    n_v, skel = len(model.mirror), model.skeleton
    char = fit.Character(np.zeros((n_v, 3)), skel.rest_bones(), np.zeros((0, skel.n_pose_dofs)), weights,
                         np.zeros((model.correctives.n_offsets, 3)))
    return BodyModel.from_character(model, char, np.zeros((0, 3), np.int64), skel.joint_names, "")


def subject_energy(model: fit.Model, shell: BodyModel, subject: Subject, char: fit.Character,
                   var: fit.Variances, x: np.ndarray) -> tuple[float, np.ndarray]:
    """The subject's share of E (data, eq. 9 and the latent prior) and its posed scans
    (T_beta, V, 3); shell: :func:`poser` of the weights."""
    ident = Identity.build(shell, char.dress, char.bones, char.offsets)
    posed = ident.pose(char.poses).reshape(len(char.poses), -1, 3)
    conf = subject.data.data_weights(True)
    diff = np.where(conf[..., None] > 0, posed - np.nan_to_num(subject.data.targets), 0.0)
    e = 0.5 * float((conf[..., None] * diff ** 2).sum()) / var.v
    data = subject.data
    if data.standard is not None and len(data.prior_joints):
        frames = ident.frames(char.poses[data.standard:data.standard + 1])[0][0]
        e += 0.5 * float(((frames[data.prior_joints, :3, 3] - data.prior_centres) ** 2).sum()) / var.b
    e += 0.5 * float(x @ x)
    return e, posed


def _basis_prior(model: fit.Model, basis: Basis, var: fit.Variances) -> float:
    """Eq. 11 on k̄ and every offset component, the components' Gaussian prior and k̄'s."""
    smooth = sum(float(((model.smoothness @ o) ** 2).sum()) for o in basis.offsets)
    return (0.5 * smooth / var.k + 0.5 * sum(float((getattr(basis, part)[1:] ** 2).sum()) / tau ** 2
                                             for part, tau in TAU.items())
            + 0.5 * float((basis.offsets[0] ** 2).sum()) / TAU_MEAN_OFFSETS ** 2)


def weight_prior(model: fit.Model, weights: np.ndarray, var: fit.Variances) -> float:
    """Eq. 10 and the row-sum term of the shared weights s (Z,), counted once for all subjects:
    :func:`scanfit.learning.fit.energy` of a character without data (one dress pose, no prior, no
    offsets), so that the two terms have one definition."""
    skel, n_v = model.skeleton, len(model.mirror)
    char = fit.Character(np.zeros((n_v, 3)), skel.rest_bones(), skel.zero_pose()[None], np.asarray(weights),
                         np.zeros((model.correctives.n_offsets, 3)))
    terms, _ = fit.energy(model, fit.FitData(np.zeros((1, n_v, 3)), np.zeros((1, n_v))), char, var)
    return terms["weights"] + terms["sums"]


def _segments(subjects: list[Subject]) -> list[slice]:
    ends = np.cumsum([len(s.poses) for s in subjects])
    return [slice(int(e - len(s.poses)), int(e)) for s, e in zip(subjects, ends)]


def total_energy(model: fit.Model, subjects: list[Subject], state: PpcaState) -> tuple[float, float]:
    """E at ``state`` and the RMS (mm) of the model against the matched scans over the
    observed vertices (confidence > 0)."""
    e, sq, n = _basis_prior(model, state.basis, state.var) + weight_prior(model, state.weights, state.var), 0.0, 0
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
                    weights: np.ndarray, var: fit.Variances, wrt: str) -> tuple[list, list]:
    """Per scan, the scaled residual r_p and Jacobian of the subject's data term (and of eq. 9
    on the standard scan, its rows last, as :func:`scanfit.learning.fit.solve_poses` lays them out):
    |r|^2 / 2 is their share of E. Jacobians wrt x (``wrt='latents'``: (R_p, K)) or wrt the
    bone DOFs b (``'bones'``: (R_p, B)). Returns the lists (r_p), (J_p)."""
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
    if len(r_prior):
        std = subject.data.standard
        rs[std] = np.concatenate([rs[std], r_prior / np.sqrt(var.b)])
        jacs[std] = np.concatenate([jacs[std], (j_prior if wrt == "bones" else j_prior @ basis.bones[1:].T)
                                    / np.sqrt(var.b)])
    return rs, jacs


# --- the blocks -----------------------------------------------------------------------------

def fit_latent(model: fit.Model, basis: Basis, subject: Subject, x: np.ndarray, poses: np.ndarray,
               weights: np.ndarray, var: fit.Variances, iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on one subject's latent x (K,) and its poses (T_beta, Q) together,
    W, c̄ and s fixed: data and eq. 9 through c = W x + c̄, and the prior |x|^2 / 2. x and q
    are strongly coupled (a shape change is partly a pose change), so they are solved jointly
    rather than in turn. Exact Jacobians (q's from :func:`scanfit.learning.fit.solve_poses`'s system);
    a step is kept only if it lowers the subject's energy. Returns x and the poses."""
    x = np.asarray(x, dtype=np.float64).copy()
    poses = np.asarray(poses, dtype=np.float64).copy()
    n_k, n_q = basis.n_latent, poses.shape[1]
    shell = poser(model, weights)
    conf = subject.data.data_weights(True)

    def energy(x_, q_):
        return subject_energy(model, shell, subject, subject_character(basis, x_, q_, weights), var, x_)[0]

    current, lam = energy(x, poses), 1e-3
    n = n_k + len(poses) * n_q
    for _ in range(iterations):
        rs, jxs = _subject_system(model, basis, subject, x, poses, weights, var, "latents")
        char = subject_character(basis, x, poses, weights)
        h, g = np.zeros((n, n)), np.zeros(n)
        h[:n_k, :n_k] = np.eye(n_k)
        g[:n_k] = x
        for p, (r, jx) in enumerate(zip(rs, jxs)):
            jq = fit.scan_system(model, subject.data, char, var, p, conf)[1]
            qs = slice(n_k + p * n_q, n_k + (p + 1) * n_q)
            h[:n_k, :n_k] += jx.T @ jx
            h[:n_k, qs] = jx.T @ jq
            h[qs, :n_k] = h[:n_k, qs].T
            h[qs, qs] = jq.T @ jq
            g[:n_k] += jx.T @ r
            g[qs] = jq.T @ r
        while lam < 1e8:
            step = np.linalg.solve(h + lam * np.diag(np.diag(h)) + 1e-9 * np.eye(n), g)
            trial_x = x - step[:n_k]
            trial_q = fit.normalised_quaternions(model.skeleton, poses - step[n_k:].reshape(poses.shape))
            e = energy(trial_x, trial_q)
            if e < current:
                x, poses, current, lam = trial_x, trial_q, e, lam * 0.3
                break
            lam *= 10.0
        else:
            break
    return x, poses


def weight_objective(model: fit.Model, subjects: list[Subject], state: PpcaState
                     ) -> tuple[Callable[[np.ndarray], tuple[float, np.ndarray]], np.ndarray]:
    """E as a function of the shared weights s, c = W x + c̄ and q held at ``state``: f(p) ->
    (energy, gradient) over the mirror-reduced weights p (P,) (s = mirror expand of p), and the
    Jacobi scale (P,) from the summed Gauss-Newton diagonals. Each subject's data term and its
    gradient come from :func:`scanfit.learning.fit.objective`; every one of those carries eq. 10 and
    the row sums, which E counts once, so a data-free objective takes them out S - 1 times.
    f differs from E by terms constant in s."""
    n_v = len(model.mirror)
    terms = []
    for s, seg, x in zip(subjects, _segments(subjects), state.latents):
        char = subject_character(state.basis, x, state.poses[seg], state.weights)
        packing, f = fit.objective(model, s.data, char, state.var, ("weights",))
        terms.append((packing.scales[0], f, 1.0))
    scale = 1.0 / np.sqrt(sum(1.0 / sc ** 2 for sc, _, _ in terms))
    empty = fit.FitData(np.zeros((1, n_v, 3)), np.zeros((1, n_v)))
    packing, f = fit.objective(model, empty, subject_character(state.basis, state.latents[0], state.poses[:1],
                                                              state.weights), state.var, ("weights",))
    terms.append((packing.scales[0], f, 1.0 - len(subjects)))

    def objective(p: np.ndarray) -> tuple[float, np.ndarray]:
        e, g = 0.0, np.zeros_like(p)
        for sc, f_b, times in terms:
            e_b, g_b = f_b(p / sc)
            e, g = e + times * e_b, g + times * g_b / sc
        return e, g
    return objective, scale


def solve_weights(model: fit.Model, subjects: list[Subject], state: PpcaState, iterations: int = 10
                  ) -> np.ndarray:
    """The shared enveloping weights s (Z,) lowering E given c = W x + c̄ and q (the M-step's s,
    §4.1 over every subject's data; :func:`weight_objective`): L-BFGS-B, preconditioned,
    mirror-symmetric, in [0, 1]. Kept only if E drops."""
    import scipy.optimize

    mirror = model.mirrors["weights"]
    f, scale = weight_objective(model, subjects, state)

    def scaled(y: np.ndarray) -> tuple[float, np.ndarray]:
        e, g = f(y * scale)
        return e, g * scale

    start = mirror.project(np.asarray(state.weights, dtype=np.float64))
    res = scipy.optimize.minimize(scaled, start / scale, jac=True, method="L-BFGS-B",
                                  bounds=[(0.0, 1.0 / sc) for sc in scale],
                                  options={"maxiter": iterations, "maxcor": 20, "ftol": 1e-12, "gtol": 1e-9})
    trial = mirror.expand(res.x * scale)
    before = total_energy(model, subjects, state)[0]
    return trial if total_energy(model, subjects, replace(state, weights=trial))[0] < before else state.weights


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
            rs, jacs = _subject_system(model, basis, s, x, state.poses[seg], state.weights, state.var, "bones")
            r, jac = np.concatenate(rs), np.concatenate(jacs)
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


def solve_basis(model: fit.Model, subjects: list[Subject], state: PpcaState, chunk: int = 512,
                only_if_lower: bool = True, offsets: bool = True, offset_iterations: int = 30,
                offset_tolerance: float = 1e-4) -> Basis:
    """The dress and offset rows of [c̄ W] lowering E given x, q, b and s, mirror-symmetric and
    kept only if E drops (``only_if_lower``); ``offsets=False`` solves the dress rows alone.

    The dress rows first, exactly: each vertex's mean and components (3 (K+1) unknowns) from
    every scan of every subject, then mirror-averaged. Then the offset rows [k̄ W_k] given the
    new dress, by :func:`solve_offset_rows` (the exact minimiser of E in them, up to the
    conjugate-gradient tolerance).
    """
    corr, basis = model.correctives, state.basis
    n_v, n_d = len(basis.dress[0]), basis.n_latent + 1
    shell = poser(model, state.weights)
    a_all, rhs, conf, omega, zs, offs = [], [], [], [], [], []
    for s, seg, x in zip(subjects, _segments(subjects), state.latents):
        char = subject_character(basis, x, state.poses[seg], state.weights)
        ident = Identity.build(shell, char.dress, char.bones, char.offsets)
        frames, rbf_rot = ident.frames(char.poses)
        transforms = (frames @ ident.inverse_dress)[:, :, :3, :]                   # (T_beta, J, 3, 4)
        om = ident.rbf_weights(rbf_rot)
        c = s.data.data_weights(True) / state.var.v
        moved = cv.corrected_dress(corr, np.zeros((n_v, 3)), char.offsets, om)   # (T_beta, V, 3)
        for p in range(len(char.poses)):
            blend = np.asarray(shell.weights @ transforms[p].reshape(len(transforms[p]), 12)).reshape(-1, 3, 4)
            a_all.append(blend[..., :3])
            rhs.append(np.nan_to_num(s.data.targets[p]) - blend[..., 3])           # e - t
            conf.append(c[p])
            zs.append(_z(x))
            offs.append(moved[p])
        omega.append(om)
    a_all, rhs, conf, offs = np.stack(a_all), np.stack(rhs), np.stack(conf), np.stack(offs)
    omega, zs = np.concatenate(omega), np.stack(zs)                               # (T, C), (T, K+1)

    # Dress rows, exact: sum_a c (z z^T kron A^T A) theta = sum_a c z kron A^T (e - t - A o).
    ata = np.einsum("tvba,tvbc->tvac", a_all, a_all)                             # (T, V, 3, 3)
    resid = np.einsum("tvba,tvb->tva", a_all, rhs - np.einsum("tvab,tvb->tva", a_all, offs))
    prior = np.repeat(np.r_[0.0, np.full(n_d - 1, 1.0 / TAU["dress"] ** 2)], 3)
    zz = zs[:, :, None] * zs[:, None, :]                                          # (T, K+1, K+1)
    new_dress = np.zeros_like(basis.dress)
    for start in range(0, n_v, chunk):
        vs = slice(start, min(start + chunk, n_v))
        h = np.einsum("tv,tmn,tvab->vmanb", conf[:, vs], zz, ata[:, vs]).reshape(-1, 3 * n_d, 3 * n_d)
        g = np.einsum("tv,tm,tva->vma", conf[:, vs], zs, resid[:, vs]).reshape(-1, 3 * n_d)
        h[:, np.arange(3 * n_d), np.arange(3 * n_d)] += prior + 1e-12
        new_dress[:, vs] = np.linalg.solve(h, g[..., None])[..., 0].reshape(-1, n_d, 3).transpose(1, 0, 2)
    md = model.mirrors["dress"]
    new_dress = np.stack([md.expand(md.project(d.ravel())).reshape(d.shape) for d in new_dress])
    if not offsets:
        return _kept(model, subjects, state, replace(basis, dress=new_dress), only_if_lower)

    # The data left for the offsets in posed space: e - t - A v̄(x) with the new dress.
    target = rhs - np.einsum("tvab,tvb->tva", a_all, np.einsum("tm,mva->tva", zs, new_dress))
    system = OffsetSystem(conf[..., None, None] * ata, conf[..., None] * np.einsum("tvba,tvb->tva", a_all, target),
                          omega, zs[:, :basis.offset_components + 1])
    new_offsets = solve_offset_rows(model, system, basis.offsets, state.var, offset_iterations, offset_tolerance,
                                    chunk)
    return _kept(model, subjects, state, Basis(new_dress, basis.bones, new_offsets), only_if_lower)


@dataclass(frozen=True, eq=False)
class OffsetSystem:
    """Every scan's data term as a quadratic in the offset rows theta = [k̄ W_k] (Ko+1, N, 3).

    Scan a of subject beta poses vertex i at A_ai (v̄_i(x) + sum_c omega_ac k_ci(x)) + t_ai with
    k(x) = sum_m z_m theta_m, z = [1, x_1..x_Ko]: its data term is
    |A_ai o_ai - r_ai|^2 c_ai / (2 sigma_v^2), o_ai = sum_c omega_ac k_ci(x). The gradient
    wrt o_ai is mass_ai o_ai - rhs_ai.

    mass (T, V, 3, 3) c A^T A / sigma_v^2; rhs (T, V, 3) c A^T r / sigma_v^2 (r the data left
    by the rest of the model, e - t - A v̄(x)); omega (T, C); zo (T, Ko+1) each scan's z.
    """

    mass: np.ndarray
    rhs: np.ndarray
    omega: np.ndarray
    zo: np.ndarray

    def moves(self, corr: cv.Correctives, theta: np.ndarray) -> np.ndarray:
        """o_a = sum_c omega_ac k_c(x_a) (T, V, 3) of the rows theta (Ko+1, N, 3): eq. 2 of every
        component at once, each scan's RBF weights scaled by its z."""
        n_t = len(self.omega)
        out = np.zeros((n_t,) + self.mass.shape[1:3])
        for b in corr.blocks:
            w = (self.zo[:, :, None] * self.omega[:, None, b.keys]).reshape(n_t, -1)          # (T, (Ko+1) n)
            out[:, b.region] += (w @ theta[:, b.rows].reshape(len(w.T), -1)).reshape(n_t, -1, 3)
        return out

    def adjoint(self, corr: cv.Correctives, y: np.ndarray) -> np.ndarray:
        """The transpose of :meth:`moves`: (Ko+1, N, 3) from y (T, V, 3)."""
        n_t, n_e = len(self.omega), self.zo.shape[1]
        out = np.zeros((n_e, corr.n_offsets, 3))
        for b in corr.blocks:
            w = (self.zo[:, :, None] * self.omega[:, None, b.keys]).reshape(n_t, -1)
            out[:, b.rows] = (w.T @ y[:, b.region].reshape(n_t, -1)).reshape(n_e, -1, 3)
        return out

    def data_product(self, corr: cv.Correctives, theta: np.ndarray) -> np.ndarray:
        """The data term's part of H theta (Ko+1, N, 3)."""
        return self.adjoint(corr, (self.mass @ self.moves(corr, theta)[..., None])[..., 0])


def _offset_preconditioner(model: fit.Model, system: OffsetSystem, var: fit.Variances, chunk: int = 512
                           ) -> Callable[[np.ndarray], np.ndarray]:
    """Block-Jacobi preconditioner of the offset rows' normal equations: per corrective joint
    and vertex of its region, all its keys' mean and components together (coupled through the
    overlapping RBF weights and the subjects' z), with A^T A taken as a multiple of I, eq. 11
    reduced to its diagonal and the Gaussian prior. Returns y (Ko+1, N, 3) -> P^-1 y."""
    corr = model.correctives
    diag = model.offset_gram.diagonal()
    alpha = np.trace(system.mass, axis1=2, axis2=3) / 3.0                         # (T, V)
    zo, n_e = system.zo, system.zo.shape[1]
    ridge = offset_ridge(n_e)
    blocks = []
    for b in corr.blocks:
        n, n_r = len(b.keys), len(b.region)
        phi = (system.omega[:, b.keys, None] * zo[:, None, :]).reshape(len(zo), n * n_e)   # (T, n e)
        prior = np.repeat(diag[b.rows].reshape(n, n_r).T / var.k, n_e, axis=1) + np.tile(ridge, n)  # (R, n e)
        inverses = []
        for start in range(0, n_r, chunk):
            vs = b.region[start:start + chunk]
            h = (alpha[:, vs].T[:, None, :] * phi.T[None]) @ phi                     # (v, n e, n e)
            h[:, np.arange(n * n_e), np.arange(n * n_e)] += prior[start:start + chunk]
            inverses.append(np.linalg.inv(h))
        blocks.append((b, np.concatenate(inverses)))

    def apply(y: np.ndarray) -> np.ndarray:
        out = np.zeros_like(y)
        for b, inverse in blocks:
            n, n_r = len(b.keys), len(b.region)
            yb = y[:, b.rows].reshape(n_e, n, n_r, 3).transpose(2, 1, 0, 3).reshape(n_r, n * n_e, 3)
            out[:, b.rows] = (inverse @ yb).reshape(n_r, n, n_e, 3).transpose(2, 1, 0, 3).reshape(n_e, -1, 3)
        return out
    return apply


def solve_offset_rows(model: fit.Model, system: OffsetSystem, start: np.ndarray, var: fit.Variances,
                      iterations: int = 30, tolerance: float = 1e-4, chunk: int = 512) -> np.ndarray:
    """The offset rows theta = [k̄ W_k] (Ko+1, N, 3) minimising E, the rest of the model fixed,
    mirror-symmetric (each theta_m mirrored as the character's offsets are).

    E is exactly quadratic in theta: the data term (:class:`OffsetSystem`, the exact 3x3
    A^T A of every vertex and scan), eq. 11 on k̄ and on every k_m (theta_m^T G theta_m /
    (2 sigma_k^2), G the edge Gram matrix coupling each row to its neighbours) and the Gaussian
    prior |theta|^2 / (2 tau_k^2). Its normal equations over the symmetric parameters are
    solved by preconditioned conjugate gradients (H applied matrix-free, the block-Jacobi
    :func:`_offset_preconditioner`) from ``start``: CG lowers the quadratic at every
    iteration, so E never rises. Stops after ``iterations`` or at ``tolerance`` of |g|."""
    import scipy.sparse.linalg as spl

    corr, m = model.correctives, model.mirrors["offsets"]
    gram, n_e, shape = model.offset_gram, len(start), start.shape
    ridge = offset_ridge(n_e)[:, None, None]
    # The mirror map as a sparse (3N, P) matrix B: theta_m = B p_m for every part at once.
    mirror = sp.csr_matrix((m.sign, (np.arange(len(m.source)), m.source)), shape=(len(m.source), m.n_params))
    count = np.asarray(mirror.multiply(mirror).sum(axis=0)).ravel()
    spread = np.divide(1.0, count, out=np.zeros_like(count), where=count > 0)[:, None]
    pinned = (count == 0)[:, None]             # parameters no row uses (kept at zero)

    def expand(p: np.ndarray) -> np.ndarray:
        return (mirror @ p.reshape(-1, n_e)).T.reshape(shape)

    def reduce(theta: np.ndarray) -> np.ndarray:
        return mirror.T @ theta.reshape(n_e, -1).T                                # (P, Ko+1)

    def hessian(p: np.ndarray) -> np.ndarray:
        theta = expand(p)
        smooth = (gram @ theta.transpose(1, 0, 2).reshape(shape[1], -1)).reshape(shape[1], n_e, 3)
        full = system.data_product(corr, theta) + smooth.transpose(1, 0, 2) / var.k + ridge * theta
        return (reduce(full) + pinned * p.reshape(-1, n_e)).ravel()

    jacobi = _offset_preconditioner(model, system, var, chunk)
    n = n_e * m.n_params
    # P^-1 in the parameters: D^-1 B^T P^-1 B D^-1 with D = B^T B (diagonal), symmetric positive.
    precondition = spl.LinearOperator(
        (n, n), matvec=lambda r: (spread * reduce(jacobi(expand(spread * r.reshape(-1, n_e))))).ravel())
    g = reduce(system.adjoint(corr, system.rhs)).ravel()
    x0 = (spread * reduce(start)).ravel()
    p, _ = spl.cg(spl.LinearOperator((n, n), matvec=hessian), g, x0=x0, rtol=tolerance, maxiter=iterations,
                  M=precondition)
    return expand(p)


def _kept(model: fit.Model, subjects: list[Subject], state: PpcaState, trial: Basis, only_if_lower: bool) -> Basis:
    """``trial`` if it lowers E (or unconditionally), else the state's basis."""
    if not only_if_lower:
        return trial
    before = total_energy(model, subjects, state)[0]
    return trial if total_energy(model, subjects, replace(state, basis=trial))[0] < before else state.basis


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


# At most this many components carry offsets (§4.2.3), and only one per two pose-dense subjects:
# the paper found six over-fitted with its six and kept 3. On the small world (two pose-dense
# subjects, bench ppca on one set of matched scans) 3 components put the two-pose subjects'
# novel poses 0.8 % above SSD alone (12.67 against 12.57 mm), 1 component 4.7 % below (11.98),
# 0 components (every subject the mean offsets) 6.2 % below (11.76); train RMS 1.85, 2.19, 2.57 mm.
MAX_OFFSET_COMPONENTS = 3


def pose_dense(subjects: list[Subject]) -> int:
    """How many subjects were scanned in more poses than a standing and a seated one."""
    return sum(len(s.poses) > 2 for s in subjects)


def offset_components_for(subjects: list[Subject], n_components: int) -> int:
    """The default number of offset components: half the pose-dense subjects, at most
    :data:`MAX_OFFSET_COMPONENTS` and ``n_components``."""
    return min(MAX_OFFSET_COMPONENTS, pose_dense(subjects) // 2, n_components)


class PPCA:
    """Winner-take-all EM for c = W x + c̄ (module docstring), scikit-learn style.

    n_components: K (the paper's 9); offset_components: leading components carrying k (None:
    :func:`offset_components_for` the training subjects, see :meth:`offset_components_of`);
    iterations: EM sweeps over :data:`STEPS`; variance_iteration: the sweep at whose start
    eq. 12 re-estimates the variances (negative: counted from the end, -1 the last sweep;
    None: never, the default: starting from the many-pose character's variances, re-estimating
    stiffens the offsets, module docstring). From the paper's initial variances (no character)
    re-estimating at the start of sweep 1 gave 7.6 mm train RMS after sweep 2 on a 6-subject
    subset of the small world against 9.5 mm without (with the earlier approximate offset step);
    latent_iterations, bone_iterations: Levenberg-Marquardt steps per subject / bone block and sweep;
    weight_iterations: L-BFGS-B iterations on the shared weights s per sweep (0: s kept);
    offset_iterations, offset_tolerance: conjugate-gradient iterations at most and relative
    residual of the offset rows' solve per basis block (:func:`solve_offset_rows`; on the small
    world 25 iterations came within 0.02 % of 100's energy drop, 10 s against 21 s CPU, and
    bench ppca gave train RMS 3.112 mm with 30 against 3.115 with 100);
    seed: for the components beyond the bones' rank.
    Fitted attributes: ``basis_``, ``latents_`` (S, K), ``poses_`` (T, Q), ``variances_``, ``log_``.
    """

    def __init__(self, n_components: int = 9, offset_components: int | None = None, iterations: int = 3,
                 variance_iteration: int | None = None, latent_iterations: int = 4, bone_iterations: int = 2,
                 weight_iterations: int = 10, offset_iterations: int = 30, offset_tolerance: float = 1e-4,
                 seed: int = 0):
        if offset_components is not None and not 0 <= offset_components <= n_components:
            raise ValueError("PPCA: offset_components must be within 0..n_components")
        self.n_components, self.offset_components = n_components, offset_components
        self.iterations, self.variance_iteration = iterations, variance_iteration
        self.latent_iterations, self.bone_iterations = latent_iterations, bone_iterations
        self.weight_iterations = weight_iterations
        self.offset_iterations, self.offset_tolerance = offset_iterations, offset_tolerance
        self.seed = seed

    def offset_components_of(self, subjects: list[Subject]) -> int:
        """The number of components carrying offsets when learning from ``subjects``."""
        if self.offset_components is not None:
            return self.offset_components
        return offset_components_for(subjects, self.n_components)

    def initial_state(self, model: fit.Model, subjects: list[Subject], weights: np.ndarray,
                      offsets: np.ndarray | None = None, var: fit.Variances = fit.Variances()) -> PpcaState:
        """x from PCA of the bones, b̄ and W_b by least squares on them, then the dress and offset
        rows from the data (:func:`solve_basis`, the offsets kept: module docstring);
        ``offsets`` (N, 3): the starting k̄ (e.g. the many-pose character's)."""
        bones = np.stack([s.bones for s in subjects])
        x = bone_latents(bones, self.n_components, self.seed)
        z = np.column_stack([np.ones(len(x)), x])
        reg = np.diag(np.r_[0.0, np.full(self.n_components, 1e-6)])
        bone_rows = np.linalg.solve(z.T @ z + reg, z.T @ bones)
        n_v, n_n = len(model.mirror), model.correctives.n_offsets
        k0 = np.zeros((self.offset_components_of(subjects) + 1, n_n, 3))
        if offsets is not None:
            k0[0] = offsets
        basis = Basis(np.zeros((self.n_components + 1, n_v, 3)), bone_rows, k0)
        poses = np.concatenate([s.poses for s in subjects])
        state = PpcaState(0, 0, basis, x, poses, np.asarray(weights, dtype=np.float64), var)
        # The dress starts from nothing: the first solve is kept whatever the placeholder's
        # energy, and it is the first sweep's basis block (the offsets wait for fitted x, q).
        state.basis = solve_basis(model, subjects, state, only_if_lower=False, offsets=False)
        state.step = 1
        return state

    def step(self, model: fit.Model, subjects: list[Subject], state: PpcaState) -> PpcaState:
        """Run the next block of the EM and return the new state (the input is not changed)."""
        from scanfit.learning.variances import estimate

        if self.done(state):
            return state
        name, var = STEPS[state.step], state.var
        if state.step == 0 and state.iteration == self.variance_sweep:
            var = estimate(pooled_residuals(model, subjects, state), model, var)
        state = replace(state, var=var, log=list(state.log))
        if name == "basis":
            state.basis = solve_basis(model, subjects, state, offset_iterations=self.offset_iterations,
                                      offset_tolerance=self.offset_tolerance)
        elif name == "bones":
            state.basis = solve_bones(model, subjects, state, self.bone_iterations)
        elif name == "weights":
            if self.weight_iterations:
                state.weights = solve_weights(model, subjects, state, self.weight_iterations)
        else:
            latents, poses = state.latents.copy(), state.poses.copy()
            for k, (s, seg) in enumerate(zip(subjects, _segments(subjects))):
                latents[k], poses[seg] = fit_latent(model, state.basis, s, latents[k], poses[seg], state.weights,
                                                    var, self.latent_iterations)
            state.latents, state.poses = latents, poses
        energy, rms = total_energy(model, subjects, state)
        state.log.append((state.iteration, state.step, energy, rms))
        state.step += 1
        if state.step == len(STEPS):
            state.iteration, state.step = state.iteration + 1, 0
        return state

    @property
    def variance_sweep(self) -> int | None:
        """The sweep at whose start eq. 12 runs (None: never)."""
        v = self.variance_iteration
        return None if v is None else (v if v >= 0 else self.iterations + v)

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

    def transform(self, model: fit.Model, subjects: list[Subject], iterations: int = 10
                  ) -> tuple[np.ndarray, np.ndarray]:
        """x (S', K) and poses (T', Q) of new subjects with the learned model fixed
        (:func:`fit_subjects`)."""
        return fit_subjects(model, self.basis_, subjects, self.state_.weights, self.variances_, iterations)


def fit_subjects(model: fit.Model, basis: Basis, subjects: list[Subject], weights: np.ndarray,
                 var: fit.Variances, iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Latents (S, K) and poses (T, Q) of subjects not in training, the model fixed: x from 0
    (the mean person) and q from the subjects' own, by :func:`fit_latent`."""
    xs, poses = [], []
    for s in subjects:
        x, q = fit_latent(model, basis, s, np.zeros(basis.n_latent), s.poses, weights, var, iterations)
        xs.append(x)
        poses.append(q)
    return np.stack(xs).reshape(len(subjects), basis.n_latent), np.concatenate(poses)


def pooled_residuals(model: fit.Model, subjects: list[Subject], state: PpcaState) -> fit.Residuals:
    """Every subject's :class:`fit.Residuals` at ``state`` stacked into one, for eq. 12 over the
    whole training set: the weight terms (shared) once, eq. 11 that of k̄ and the components."""
    parts = [fit.residuals(model, s.data, subject_character(state.basis, x, state.poses[seg], state.weights))
             for s, seg, x in zip(subjects, _segments(subjects), state.latents)]
    return fit.Residuals(np.concatenate([p.data for p in parts]), np.concatenate([p.data_weights for p in parts]),
                         np.concatenate([p.prior for p in parts]), parts[0].weights,
                         np.concatenate([model.smoothness @ o for o in state.basis.offsets]), parts[0].sums)
