"""Single-character MAP fit of Allen et al. 2006 (§4.1, eq. 8) with analytic gradients.

Unknowns: dress shape v̄ (V, 3), bones b (B,), a pose q per scan (S, Q), enveloping weights s
(the non-zeros of the influence pattern) and corrective offsets k (N, 3). The energy is the
negative log-posterior of eq. 8 without its constants, a sum of squares::

    E =   sum_a sum_i c_ai |e_ai - f(c, s, q_a)_i|^2 / (2 sigma_v^2)        data, eqs. 3-5
        + sum_j |h_j - M_{q_std,b,j} [0 0 0 1]^T|^2 / (2 sigma_b^2)       eq. 9
        + sum_i |U^2(s_i)|^2 / (2 sigma_s^2)                               eq. 10
        + sum_j sum_edges |k_i1,j - k_i2,j|^2 / (2 sigma_k^2)              eq. 11
        + sum_i (sum_j s_ij - 1)^2 / (2 sigma_sum^2)                       rows of s sum to one

c_ai is the matching confidence (0 in holes); the standard scan is trusted everywhere (§4.1.4).
Symmetry (§4.1.5): v̄, s and k are parametrised by one side and mirrored (:class:`MirrorMap`);
the skeleton's bone DOFs are already shared left/right except the carrying angles.

Optimiser: L-BFGS-B (weights bounded to [0, 1]) run in segments of a fixed number of
iterations, each starting with a fresh memory, so that a run stopped between segments and
resumed gives the same iterates as an uninterrupted one (:class:`Fitter`). The schedule of
§4.2.3: q and v̄, then s and b too, then k too; then the variances are re-estimated in closed
form (eq. 12) and everything is optimised further. Where the caller gives the :class:`Fitter`
a way to rebuild the model, the corrective keys are re-chosen from the fitted poses as k enters
(:attr:`FitSettings.keys_from_fitted_poses`).

Shapes: S scans, V vertices, J skinning frames, Q pose DOFs, B bone DOFs, C prior joints,
N offset rows, Z weight non-zeros. Metres and radians.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
import scipy.optimize
import scipy.sparse as sp

from scanfit.body import correctives as cv
from scanfit.body.skeleton import Skeleton
from scanfit.body.skinning import Kinematics, kinematics, lbs, lbs_vjp

SUM_SIGMA = 1e-3       # weight-row sums held to one within about this
BLOCKS = ("poses", "dress", "bones", "weights", "offsets")
# The schedule of §4.2.3: blocks optimised in each stage; the last follows a variance update.
SCHEDULE = (("poses", "dress"), ("poses", "dress", "weights", "bones"), BLOCKS, BLOCKS)


class Interrupted(Exception):
    """Raised by :meth:`Fitter.step` when its interrupt callback fires mid-segment; the
    fitter is left at the state it had before the segment."""


@dataclass(frozen=True)
class MirrorMap:
    """Linear map from one side's parameters to a mirror-symmetric full vector.

    full[n] = sign[n] * params[source[n]] (sign 0: held at zero, e.g. the x of a vertex on the
    mid-plane). n_params: length of the parameter vector.
    """

    source: np.ndarray
    sign: np.ndarray
    n_params: int

    @classmethod
    def from_partners(cls, partner: np.ndarray, width: int, flip_x: bool) -> "MirrorMap":
        """Rows (R,) of ``width`` values each, row r mirrored by row partner[r].

        flip_x: rows are 3-vectors whose mirror image negates x; a row that is its own mirror
        then has x = 0. Otherwise mirrored values are equal.
        """
        partner = np.asarray(partner, dtype=np.int64)
        rows = np.arange(len(partner))
        canonical = np.minimum(rows, partner)
        order = np.unique(canonical, return_inverse=True)[1]
        source = (order[:, None] * width + np.arange(width)).ravel()
        sign = np.ones((len(rows), width))
        if flip_x:
            mirrored = rows != canonical
            sign[mirrored, 0] = -1.0
            sign[partner == rows, 0] = 0.0
        return cls(source, sign.ravel(), int(order.max() + 1) * width if len(rows) else 0)

    def expand(self, params: np.ndarray) -> np.ndarray:
        return self.sign * params[self.source]

    def reduce(self, grad_full: np.ndarray) -> np.ndarray:
        """Gradient wrt the parameters from the gradient wrt the full vector (the transpose)."""
        return np.bincount(self.source, self.sign * grad_full, minlength=self.n_params)

    def project(self, full: np.ndarray) -> np.ndarray:
        """Parameters of the symmetric vector nearest ``full`` (mirror pairs averaged)."""
        count = np.bincount(self.source, self.sign ** 2, minlength=self.n_params)
        return np.divide(self.reduce(full), count, out=np.zeros(self.n_params), where=count > 0)


@dataclass(frozen=True, eq=False)
class FitData:
    """The matched scans of one character and its joint-centre prior.

    targets (S, V, 3) e_ai; confidence (S, V) in [0, 1], 0 where unobserved (targets there
    are ignored and may be NaN); standard: index of the standard standing scan or None;
    prior_joints (C,) skeleton joint rows and prior_centres (C, 3) the heuristic centres h_j
    of eq. 9 in the standard scan (empty without a prior).
    """

    targets: np.ndarray
    confidence: np.ndarray
    standard: int | None = None
    prior_joints: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    prior_centres: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def data_weights(self, trust_standard: bool) -> np.ndarray:
        """(S, V) weights of the data term: the confidence, 1 on the standard scan if trusted."""
        w = np.where(np.isfinite(self.targets).all(axis=2), self.confidence, 0.0)
        if trust_standard and self.standard is not None:
            w[self.standard] = np.isfinite(self.targets[self.standard]).all(axis=1)
        return w


@dataclass(frozen=True, eq=False)
class Model:
    """The fixed structure of a fit: skeleton, mesh operators, correctives, symmetry maps.

    mirror (V,) mirror vertex of each vertex; pattern (V, J) CSR of the allowed weights (the
    influence regions), its data unused;
    umbrella2 (V, V) U^2; smoothness (E', N) eq. 11 differences; mirrors: block -> MirrorMap
    (absent for poses and bones, which are free).
    """

    skeleton: Skeleton
    mirror: np.ndarray
    pattern: sp.csr_matrix
    umbrella2: sp.csr_matrix
    correctives: cv.Correctives
    smoothness: sp.csr_matrix
    mirrors: dict[str, MirrorMap]

    @functools.cached_property
    def offset_gram(self) -> sp.csr_matrix:
        """(N, N) smoothness^T smoothness: eq. 11's quadratic form on the offsets."""
        return (self.smoothness.T @ self.smoothness).tocsr()


def build_model(skeleton: Skeleton, faces: np.ndarray, mirror: np.ndarray, influence: np.ndarray,
                umbrella: sp.csr_matrix, correctives: cv.Correctives) -> Model:
    """The fit structure for a template: faces (F, 3), mirror (V,), influence (V, J) bool."""
    n_v = len(mirror)
    pattern = sp.csr_matrix(np.asarray(influence, dtype=np.float64))
    pattern.sort_indices()
    position = np.full(influence.shape, -1, dtype=np.int64)
    rows = np.repeat(np.arange(n_v), np.diff(pattern.indptr))
    position[rows, pattern.indices] = np.arange(pattern.nnz)
    weight_partner = position[mirror[rows], np.asarray(skeleton.joint_mirror)[pattern.indices]]
    if np.any(weight_partner < 0):
        raise ValueError("build_model: influence regions are not mirror-symmetric")
    mirrors = {
        "dress": MirrorMap.from_partners(mirror, 3, flip_x=True),
        "weights": MirrorMap.from_partners(weight_partner, 1, flip_x=False),
        "offsets": MirrorMap.from_partners(correctives.offset_mirror, 3, flip_x=True),
    }
    umbrella = sp.csr_matrix(umbrella)
    return Model(skeleton, np.asarray(mirror, dtype=np.int64), pattern, (umbrella @ umbrella).tocsr(), correctives,
                 cv.smoothness_operator(correctives, faces, n_v), mirrors)


def template_model(bundle, correctives: cv.Correctives, skeleton: Skeleton | None = None) -> Model:
    """:func:`build_model` on a template bundle (:class:`scanfit.io.artifacts.TemplateBundle`) with
    ``correctives`` (``skeleton``: an artifact's own, default the template's)."""
    t = bundle.template
    return build_model(skeleton or bundle.skeleton, t.faces, t.mirror, bundle.influence, t.umbrella, correctives)


def keyed_model(bundle, poses: np.ndarray) -> Model:
    """:func:`template_model` whose corrective keys are chosen from poses (S, Q), radians, over
    the bundle's deformation regions."""
    return template_model(bundle, cv.build_correctives(bundle.skeleton, poses, bundle.deformation,
                                                       bundle.deformation_names, bundle.template.mirror))


@dataclass(frozen=True, eq=False)
class Character:
    """Parameter values: dress (V, 3), bones (B,), poses (S, Q), weights (Z,) on the model's
    pattern, offsets (N, 3)."""

    dress: np.ndarray
    bones: np.ndarray
    poses: np.ndarray
    weights: np.ndarray
    offsets: np.ndarray

    def block(self, name: str) -> np.ndarray:
        return getattr(self, name)


@dataclass(frozen=True)
class Variances:
    """sigma^2 of eqs. 5, 9, 10, 11: sigma_v^2 m^2, sigma_b^2 m^2, sigma_s^2, sigma_k^2 m^2.
    Defaults are the paper's initial estimates (1 mm)^2, (1 mm)^2, 0.01^2, (1 cm)^2 (§4.1.6)."""

    v: float = 1e-6
    b: float = 1e-6
    s: float = 1e-4
    k: float = 1e-4

    def as_array(self) -> np.ndarray:
        return np.array([self.v, self.b, self.s, self.k])


def weight_matrix(model: Model, weights: np.ndarray) -> sp.csr_matrix:
    """(V, J) CSR enveloping weights from the pattern's values (Z,)."""
    return sp.csr_matrix((weights, model.pattern.indices, model.pattern.indptr), shape=model.pattern.shape)


def symmetrised(model: Model, char: Character) -> Character:
    """The nearest mirror-symmetric character (mirror pairs averaged)."""
    out = {name: model.mirrors[name].expand(model.mirrors[name].project(char.block(name).ravel()))
           .reshape(char.block(name).shape) for name in model.mirrors}
    return replace(char, **out)


@dataclass
class Residuals:
    """Unscaled residuals of each term: data (S, V, 3) f - e (0 where unweighted) with its
    weights (S, V); prior (C, 3); weights (V, J) U^2 s; offsets (E', 3) edge differences;
    sums (V,) row sums minus one."""

    data: np.ndarray
    data_weights: np.ndarray
    prior: np.ndarray
    weights: np.ndarray
    offsets: np.ndarray
    sums: np.ndarray

    def rms_mm(self) -> float:
        """RMS distance (mm) over the observed vertices (weight > 0), unweighted."""
        seen = self.data_weights > 0
        return 1e3 * float(np.sqrt((self.data[seen] ** 2).sum(axis=-1).mean())) if seen.any() else float("nan")


def _kin_of(kin: Kinematics, p: int) -> Kinematics:
    return Kinematics(kin.frames[p:p + 1], kin.dframes_dq[p:p + 1], kin.dframes_db[p:p + 1],
                      kin.dress_frames, kin.ddress_db)


def posed(model: Model, char: Character, use_offsets: bool = True) -> np.ndarray:
    """f(c, s, q) for every pose of ``char``: (S, V, 3) metres (eq. 2 then eq. 1)."""
    kin = kinematics(model.skeleton, char.poses, char.bones)
    omega, _ = cv.rbf_weights(model.correctives, model.skeleton, char.poses, derivatives=False)
    offsets = char.offsets if use_offsets else np.zeros_like(char.offsets)
    dress = cv.corrected_dress(model.correctives, char.dress, offsets, omega)
    w = weight_matrix(model, char.weights)
    return np.stack([lbs(dress[p], w, kin.frames[p:p + 1], kin.dress_frames)[0] for p in range(len(dress))])


def residuals(model: Model, data: FitData, char: Character, trust_standard: bool = True) -> Residuals:
    """Every term's residuals at ``char`` (see :class:`Residuals`)."""
    weights = data.data_weights(trust_standard)
    diff = np.where(weights[..., None] > 0, posed(model, char) - np.nan_to_num(data.targets), 0.0)
    return Residuals(diff, weights, _prior_residual(model, data, char)[0],
                     model.umbrella2 @ weight_matrix(model, char.weights).toarray(),
                     model.smoothness @ char.offsets,
                     np.asarray(weight_matrix(model, char.weights).sum(axis=1)).ravel() - 1.0)


def _prior_residual(model: Model, data: FitData, char: Character, kin: Kinematics | None = None):
    if data.standard is None or not len(data.prior_joints):
        return np.zeros((0, 3)), None
    kin = kin or kinematics(model.skeleton, char.poses[data.standard:data.standard + 1], char.bones)
    p = 0 if kin.frames.shape[0] == 1 else data.standard
    return kin.frames[p, data.prior_joints, :3, 3] - data.prior_centres, p


def energy(model: Model, data: FitData, char: Character, var: Variances, trust_standard: bool = True
           ) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """Energy terms (dict name -> value, 'total' included) and the gradient wrt every block of
    ``char`` (dict block -> array of the block's shape), all analytic."""
    skel, corr = model.skeleton, model.correctives
    kin = kinematics(skel, char.poses, char.bones)
    omega, d_omega = cv.rbf_weights(corr, skel, char.poses)
    dress = cv.corrected_dress(corr, char.dress, char.offsets, omega)
    w = weight_matrix(model, char.weights)
    weights = data.data_weights(trust_standard) / var.v
    targets = np.nan_to_num(data.targets)
    g_poses = np.zeros_like(char.poses)
    g_bones = np.zeros_like(char.bones)
    g_weights = np.zeros_like(char.weights)
    g_dress = np.zeros_like(dress)
    e_data = 0.0
    for p in range(len(dress)):
        kin_p = _kin_of(kin, p)
        diff = lbs(dress[p], w, kin_p.frames, kin_p.dress_frames)[0] - targets[p]
        grad_out = weights[p, :, None] * diff
        e_data += 0.5 * float((grad_out * diff).sum())
        g_dress[p], g_w, g_q, g_b = lbs_vjp(dress[p], w, kin_p, grad_out[None])
        g_weights += g_w
        g_poses[p] += g_q[0]
        g_bones += g_b
    g_base, g_offsets, g_omega = cv.corrected_dress_vjp(corr, char.offsets, omega, g_dress)
    g_poses += np.einsum("pc,pcq->pq", g_omega, d_omega)

    prior, p_std = _prior_residual(model, data, char, kin)
    e_prior = 0.5 * float((prior ** 2).sum()) / var.b
    if p_std is not None:
        g_poses[p_std] += np.einsum("ca,cqa->q", prior, kin.dframes_dq[p_std, data.prior_joints, :, :3, 3]) / var.b
        g_bones += np.einsum("ca,cka->k", prior, kin.dframes_db[p_std, data.prior_joints, :, :3, 3]) / var.b

    rows = np.repeat(np.arange(w.shape[0]), np.diff(w.indptr))
    smooth = model.umbrella2 @ w.toarray()
    e_weights = 0.5 * float((smooth ** 2).sum()) / var.s
    g_weights += (model.umbrella2.T @ smooth)[rows, w.indices] / var.s
    sums = np.asarray(w.sum(axis=1)).ravel() - 1.0
    e_sums = 0.5 * float((sums ** 2).sum()) / SUM_SIGMA ** 2
    g_weights += sums[rows] / SUM_SIGMA ** 2

    edges = model.smoothness @ char.offsets
    e_offsets = 0.5 * float((edges ** 2).sum()) / var.k
    g_offsets = g_offsets + model.smoothness.T @ edges / var.k

    terms = {"data": e_data, "skeleton": e_prior, "weights": e_weights, "offsets": e_offsets, "sums": e_sums}
    terms["total"] = sum(terms.values())
    grads = {"poses": g_poses, "dress": g_base, "bones": g_bones, "weights": g_weights, "offsets": g_offsets}
    return terms, grads


# --- packing the active blocks into the optimiser's vector ----------------------------------

def _diagonal(model: Model, data: FitData, char: Character, var: Variances, name: str,
              trust_standard: bool) -> np.ndarray:
    """Approximate Gauss-Newton diagonal of a block, in the full layout (flattened): the
    optimiser's variables are scaled by its inverse square root (a Jacobi preconditioner),
    which matters most for offsets of rarely visited keys."""
    weights = data.data_weights(trust_standard) / var.v                           # (S, V)
    if name == "dress":
        return np.repeat(weights.sum(axis=0), 3)
    if name == "offsets":
        corr = model.correctives
        omega, _ = cv.rbf_weights(corr, model.skeleton, char.poses, derivatives=False)
        data_part = (weights[:, corr.offset_vertex] * omega[:, corr.offset_key] ** 2).sum(axis=0)
        prior_part = np.asarray(model.smoothness.multiply(model.smoothness).sum(axis=0)).ravel() / var.k
        return np.repeat(data_part + prior_part, 3)
    if name == "weights":
        rows = np.repeat(np.arange(len(char.dress)), np.diff(model.pattern.indptr))
        reach = 1.0 + (char.dress ** 2).sum(axis=1)
        return (weights.sum(axis=0) * reach)[rows] + 1.0 / SUM_SIGMA ** 2
    return np.full(char.block(name).size, {"poses": 1.0, "bones": 1e6}[name])


@dataclass(frozen=True, eq=False)
class _Packing:
    """How the active blocks map to the optimiser's vector: x = params / scale."""

    blocks: tuple[str, ...]
    scales: tuple[np.ndarray, ...]

    @classmethod
    def build(cls, model: Model, data: FitData, char: Character, var: Variances,
              blocks: tuple[str, ...], trust_standard: bool) -> "_Packing":
        scales = []
        for name in blocks:
            h = _diagonal(model, data, char, var, name, trust_standard)
            if name in model.mirrors:
                m = model.mirrors[name]
                h = np.bincount(m.source, m.sign ** 2 * h, minlength=m.n_params)
            scales.append(1.0 / np.sqrt(np.maximum(h, 1e-12 * max(h.max(), 1.0))))
        return cls(tuple(blocks), tuple(scales))

    def pack(self, model: Model, char: Character) -> np.ndarray:
        parts = []
        for name, scale in zip(self.blocks, self.scales):
            value = char.block(name).ravel()
            if name in model.mirrors:
                value = model.mirrors[name].project(value)
            parts.append(value / scale)
        return np.concatenate(parts)

    def unpack(self, model: Model, char: Character, x: np.ndarray) -> Character:
        out, start = {}, 0
        for name, scale in zip(self.blocks, self.scales):
            value = x[start:start + len(scale)] * scale
            if name in model.mirrors:
                value = model.mirrors[name].expand(value)
            out[name] = value.reshape(char.block(name).shape)
            start += len(scale)
        return replace(char, **out)

    def gradient(self, model: Model, grads: dict[str, np.ndarray]) -> np.ndarray:
        parts = []
        for name, scale in zip(self.blocks, self.scales):
            g = grads[name].ravel()
            if name in model.mirrors:
                g = model.mirrors[name].reduce(g)
            parts.append(g * scale)
        return np.concatenate(parts)

    def bounds(self) -> list[tuple[float | None, float | None]]:
        """Weights in [0, 1] (in scaled units), everything else free."""
        out: list[tuple[float | None, float | None]] = []
        for name, scale in zip(self.blocks, self.scales):
            out.extend([(0.0, 1.0 / sc) for sc in scale] if name == "weights" else [(None, None)] * len(scale))
        return out


def objective(model: Model, data: FitData, char: Character, var: Variances, blocks: tuple[str, ...],
              trust_standard: bool = True) -> tuple[_Packing, Callable[[np.ndarray], tuple[float, np.ndarray]]]:
    """The packing of the active ``blocks`` and f(x) -> (energy, gradient) over them, the
    other blocks held at ``char``."""
    packing = _Packing.build(model, data, char, var, blocks, trust_standard)

    def f(x: np.ndarray) -> tuple[float, np.ndarray]:
        terms, grads = energy(model, data, packing.unpack(model, char, x), var, trust_standard)
        return terms["total"], packing.gradient(model, grads)
    return packing, f


def minimise(model: Model, data: FitData, char: Character, var: Variances, blocks: tuple[str, ...],
             iterations: int, trust_standard: bool = True,
             interrupt: Callable[[], bool] | None = None) -> tuple[Character, int, bool]:
    """L-BFGS-B over ``blocks`` from ``char`` with a fresh memory, at most ``iterations``.

    Returns the new character, the iterations used and whether the optimiser converged.
    Raises :class:`Interrupted` if ``interrupt()`` becomes true during the run.
    """
    def callback(_x):
        if interrupt is not None and interrupt():
            raise Interrupted()
    packing, f = objective(model, data, char, var, blocks, trust_standard)
    res = scipy.optimize.minimize(f, packing.pack(model, char), jac=True, method="L-BFGS-B",
                                  bounds=packing.bounds(), callback=callback,
                                  options={"maxiter": iterations, "maxcor": 20, "ftol": 1e-12, "gtol": 1e-9})
    return packing.unpack(model, char, res.x), int(res.nit), bool(res.success and res.nit < iterations)


# --- block solvers: Gauss-Newton on each scan's pose, exact dress -----------------------------

def _blended(w: sp.csr_matrix, kin_p: Kinematics) -> np.ndarray:
    """(V, 3, 4) per-vertex blended transforms sum_j s_ij M_j M̄_j^-1 of one pose."""
    transforms = kin_p.frames[0] @ np.linalg.inv(kin_p.dress_frames)
    return np.asarray(w @ transforms[:, :3, :].reshape(len(transforms), 12)).reshape(-1, 3, 4)


def scan_system(model: Model, data: FitData, char: Character, var: Variances, p: int,
                weights: np.ndarray, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Scaled residual r and Jacobian dr/dq_p of scan p's data (and eq. 9 prior if standard):
    r (R,), J (R, Q) (None unless ``jacobian``), so that the scan's share of the energy is
    |r|^2 / 2."""
    skel, corr = model.skeleton, model.correctives
    kin = kinematics(skel, char.poses[p:p + 1], char.bones)
    omega, d_omega = cv.rbf_weights(corr, skel, char.poses[p:p + 1], derivatives=jacobian)
    dress = cv.corrected_dress(corr, char.dress, char.offsets, omega)[0]
    w = weight_matrix(model, char.weights)
    n_v, n_q = len(dress), skel.n_pose_dofs
    blend = _blended(w, kin)
    pos = np.einsum("vab,vb->va", blend[:, :, :3], dress) + blend[:, :, 3]
    scale = np.sqrt(weights[p] / var.v)[:, None]
    r = [(scale * (pos - np.nan_to_num(data.targets[p]))).ravel()]
    prior = data.standard is not None and p == data.standard and len(data.prior_joints)
    if prior:
        r.append(_prior_residual(model, data, char, kin)[0].ravel() / np.sqrt(var.b))
    if not jacobian:
        return np.concatenate(r), None
    # d f_i / dq = sum_j s_ij (dM_j/dq) y_ij with y_ij = M̄_j^-1 x_i: for each homogeneous
    # coordinate c, a sparse (V, J) product of the weights times y_ij,c with column c of dM/dq
    # (no (V, Q, 3, 4) blended derivative).
    rows = np.repeat(np.arange(n_v), np.diff(w.indptr))
    inv_dress = np.linalg.inv(kin.dress_frames)
    local = np.einsum("zab,zb->za", inv_dress[w.indices, :, :3], dress[rows]) + inv_dress[w.indices, :, 3]
    # (coordinate c, joint j) -> column c J + j of one (V, 4J) sparse matrix s_ij y_ij,c.
    n_j = len(inv_dress)
    scaled = sp.csr_matrix(((w.data[:, None] * local).ravel(),
                            (np.arange(4) * n_j + w.indices[:, None]).ravel(), 4 * w.indptr), shape=(n_v, 4 * n_j))
    d_frames = kin.dframes_dq[0, :, :, :3, :].transpose(3, 0, 2, 1)             # (4, J, 3, Q)
    d_q = np.asarray(scaled @ d_frames.reshape(4 * n_j, 3 * n_q)).reshape(n_v, 3, n_q)
    # Correctives move the dress point with the pose: A_i d(v̄_i + sum_c omega_c k_ci)/dq.
    for region, dofs, moved in cv.corrected_dress_jacobian(corr, char.offsets, d_omega[0]):
        d_q[region[:, None, None], np.arange(3)[:, None], dofs] += blend[region, :, :3] @ moved
    d_q *= scale[..., None]
    jac = [d_q.reshape(-1, n_q)]
    if prior:
        jac.append(kin.dframes_dq[0, data.prior_joints, :, :3, 3].transpose(0, 2, 1).reshape(-1, n_q)
                   / np.sqrt(var.b))
    return np.concatenate(r), np.concatenate(jac)


def solve_poses(model: Model, data: FitData, char: Character, var: Variances, iterations: int = 4,
                trust_standard: bool = True, tolerance: float = 0.0) -> Character:
    """Levenberg-Marquardt on each scan's pose alone (the data term and, for the standard scan,
    eq. 9 only involve that pose), the rest of ``char`` fixed. Exact Jacobians; a step is
    kept only if it lowers the scan's energy, so the total energy never rises. Trial steps
    evaluate the residual alone; the Jacobian is formed only where the next step needs it. A
    scan stops early once a step lowers its energy by less than ``tolerance`` (relative)."""
    weights = data.data_weights(trust_standard)
    poses = char.poses.copy()
    for p in range(len(poses)):
        lam = 1e-3
        r, jac = scan_system(model, data, replace(char, poses=poses), var, p, weights)
        for it in range(iterations):
            h, g = jac.T @ jac, jac.T @ r
            while lam < 1e8:
                trial = poses.copy()
                trial[p] -= np.linalg.solve(h + lam * (np.diag(np.diag(h)) + 1e-9 * np.eye(len(h))), g)
                r_new, _ = scan_system(model, data, replace(char, poses=trial), var, p, weights, jacobian=False)
                if r_new @ r_new < r @ r:
                    gain = 1.0 - (r_new @ r_new) / (r @ r)
                    poses, r, lam = trial, r_new, lam * 0.3
                    break
                lam *= 10.0
            else:
                break
            if gain < tolerance:
                break
            if it + 1 < iterations:
                jac = scan_system(model, data, replace(char, poses=poses), var, p, weights)[1]
    return replace(char, poses=normalised_quaternions(model.skeleton, poses))


def normalised_quaternions(skeleton: Skeleton, poses: np.ndarray) -> np.ndarray:
    """Poses (S, Q) with each quaternion joint's (1 + d0, d1, d2, d3) rescaled to unit length:
    the same rotations, with the scale direction (which the energy ignores) pinned."""
    out = poses.copy()
    for factors in skeleton.rotations:
        for f in factors:
            if f.axis is None:
                quat = out[:, list(f.dofs)] + np.array([1.0, 0.0, 0.0, 0.0])
                out[:, list(f.dofs)] = quat / np.linalg.norm(quat, axis=1, keepdims=True) - np.array([1.0, 0.0, 0.0, 0.0])
    return out


def solve_dress(model: Model, data: FitData, char: Character, trust_standard: bool = True) -> Character:
    """The dress shape minimising the data term exactly, mirror-symmetric, the rest fixed.

    Each vertex is linear: f_ai = A_ai (v̄_i + o_ai) + t_ai, o_ai its corrective offset, so
    mirror pair (i, m) with v̄_m = S v̄_i solves (H_i + S H_m S) v̄_i = g_i + S g_m, where
    H_i = sum_a c_ai A^T A and g_i = sum_a c_ai A^T (e - t - A o). Vertices without data keep
    their value (a tiny ridge towards it).
    """
    corr = model.correctives
    weights = data.data_weights(trust_standard)
    kin = kinematics(model.skeleton, char.poses, char.bones)
    omega, _ = cv.rbf_weights(corr, model.skeleton, char.poses, derivatives=False)
    offsets = cv.corrected_dress(corr, np.zeros_like(char.dress), char.offsets, omega)
    w = weight_matrix(model, char.weights)
    h = np.zeros((len(char.dress), 3, 3))
    g = np.zeros((len(char.dress), 3))
    for p in range(len(char.poses)):
        blend = _blended(w, _kin_of(kin, p))
        a, t = blend[:, :, :3], blend[:, :, 3]
        c = weights[p][:, None, None]
        h += c * np.einsum("vba,vbc->vac", a, a)
        rhs = np.nan_to_num(data.targets[p]) - t - np.einsum("vab,vb->va", a, offsets[p])
        g += c[:, :, 0] * np.einsum("vba,vb->va", a, rhs)
    flip = np.diag([-1.0, 1.0, 1.0])
    partner = model.mirror
    hs = h + flip @ h[partner] @ flip
    gs = g + g[partner] @ flip
    ridge = 1e-9 * np.maximum(np.trace(hs, axis1=1, axis2=2).max(), 1.0)
    hs += ridge * np.eye(3)
    gs += ridge * char.dress
    self_mirror = partner == np.arange(len(partner))
    sol = np.linalg.solve(hs, gs[..., None])[..., 0]
    # On the mid-plane x = 0: solve the y, z block alone.
    sol[self_mirror, 0] = 0.0
    sol[self_mirror, 1:] = np.linalg.solve(hs[self_mirror][:, 1:, 1:], gs[self_mirror][:, 1:, None])[..., 0]
    return replace(char, dress=sol)


def _offset_preconditioner(model: Model, omega: np.ndarray, weights: np.ndarray, a: np.ndarray, var: Variances,
                           chunk: int = 256) -> Callable[[np.ndarray], np.ndarray]:
    """Block-Jacobi preconditioner of the offsets' normal equations: each vertex's offsets (all
    its keys at once, coupled through the overlapping RBF weights) with A^T A taken as a
    multiple of I and the eq. 11 edges reduced to their diagonal. Returns y (N, 3) -> P^-1 y.

    omega (S, C); weights (S, V) c / sigma_v^2; a (S, V, 3, 3) blended linear parts."""
    corr = model.correctives
    n_v = a.shape[1]
    # Slots: each vertex's offset rows, padded to the largest count.
    order = np.argsort(corr.offset_vertex, kind="stable")
    counts = np.bincount(corr.offset_vertex, minlength=n_v)
    n_max = int(counts.max()) if len(counts) else 0
    rank = np.arange(len(order)) - np.repeat(np.cumsum(counts) - counts, counts)
    slots = np.full((n_v, n_max), -1)
    slots[corr.offset_vertex[order], rank] = order
    diag = model.offset_gram.diagonal()
    systems = []
    # Chunks of vertices with similar numbers of offset rows (1 to ~130): each chunk's systems
    # are padded to its own largest count, not the mesh's (the batched inverse is cubic in it).
    by_count = np.argsort(counts, kind="stable")
    by_count = by_count[counts[by_count] > 0]
    for start in range(0, len(by_count), chunk):
        vs = by_count[start:start + chunk]
        rows = slots[vs, :counts[vs].max()]
        present = rows >= 0
        safe = np.where(present, rows, 0)
        om = np.where(present[None], omega[:, corr.offset_key[safe]], 0.0)           # (S, v, n)
        ata = (a[:, vs] ** 2).sum(axis=(2, 3)) / 3.0                                 # (S, v)
        cw = (weights[:, vs, None] * om).transpose(1, 2, 0)                          # (v, n, S)
        h = (cw * ata.T[:, None, :]) @ om.transpose(1, 0, 2)                        # (v, n, n)
        h = h + np.eye(rows.shape[1])[None] * (np.where(present, diag[safe], 1.0) / var.k)[:, :, None]
        systems.append((rows[present], present, safe, np.linalg.inv(h)))

    def apply(y: np.ndarray) -> np.ndarray:
        out = np.zeros_like(y)
        for rows, present, safe, inverse in systems:
            out[rows] = (inverse @ np.where(present[..., None], y[safe], 0.0))[present]
        return out
    return apply


def solve_offsets(model: Model, data: FitData, char: Character, var: Variances, trust_standard: bool = True,
                  iterations: int = 300, tolerance: float = 1e-5, with_dress: bool = False) -> Character:
    """The corrective offsets (and, ``with_dress``, the dress shape with them) minimising
    eq. 8, the rest fixed, mirror-symmetric.

    The energy is exactly quadratic in the offsets and the dress (f_ai = A_ai (v̄_i + sum_c
    omega_ac k_ci) + t_ai, eq. 11 a sum of squared edge differences, a uniform prior on v̄),
    so this solves its normal equations H x = g over the symmetric parameters by
    preconditioned conjugate gradients: H applied matrix-free with the exact 3x3 A^T A of
    every vertex and pose and the edge prior coupling the neighbours; a block-Jacobi
    preconditioner per vertex (:func:`_offset_preconditioner`; the dress's own 3x3 blocks).
    The dress enters like one more key with omega = 1 in every pose: solving both at once
    avoids alternating between two strongly coupled blocks. Starts from ``char``; CG lowers
    the quadratic monotonically, so the energy never rises. Stops after ``iterations`` or
    when the residual falls below ``tolerance`` of |g|.
    """
    import scipy.sparse.linalg as spl

    corr = model.correctives
    weights = data.data_weights(trust_standard) / var.v
    kin = kinematics(model.skeleton, char.poses, char.bones)
    omega, _ = cv.rbf_weights(corr, model.skeleton, char.poses, derivatives=False)
    w = weight_matrix(model, char.weights)
    blends = np.stack([_blended(w, _kin_of(kin, p)) for p in range(len(char.poses))])   # (S, V, 3, 4)
    a = blends[..., :3]
    rhs = np.nan_to_num(data.targets) - blends[..., 3]
    if not with_dress:
        rhs = rhs - np.einsum("pvab,vb->pva", a, char.dress)
    ata = weights[..., None, None] * np.einsum("pvba,pvbc->pvac", a, a)           # (S, V, 3, 3)
    gram = model.offset_gram
    maps = {"offsets": model.mirrors["offsets"]} | ({"dress": model.mirrors["dress"]} if with_dress else {})
    sizes = [m.n_params for m in maps.values()]
    spread = {}
    for name, m in maps.items():
        count = np.bincount(m.source, m.sign ** 2, minlength=m.n_params)
        spread[name] = np.divide(1.0, count, out=np.zeros_like(count), where=count > 0)

    def full(x: np.ndarray) -> dict[str, np.ndarray]:
        parts = np.split(x, np.cumsum(sizes)[:-1])
        out = {name: m.expand(p).reshape(char.block(name).shape) for (name, m), p in zip(maps.items(), parts)}
        return {"dress": np.zeros_like(char.dress)} | out

    def reduced(grads: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([m.reduce(grads[name].ravel()) for name, m in maps.items()])

    def hessian(x: np.ndarray) -> np.ndarray:
        blocks = full(x)
        moved = np.einsum("pvab,pvb->pva", ata, cv.corrected_dress(corr, blocks["dress"], blocks["offsets"], omega))
        g_dress, g_offsets, _ = cv.corrected_dress_vjp(corr, blocks["offsets"], omega, moved)
        return reduced({"dress": g_dress, "offsets": g_offsets + gram @ blocks["offsets"] / var.k})

    g_dress, g_offsets, _ = cv.corrected_dress_vjp(corr, char.offsets, omega,
                                                   weights[..., None] * np.einsum("pvba,pvb->pva", a, rhs))
    g = reduced({"dress": g_dress, "offsets": g_offsets})
    jacobi = _offset_preconditioner(model, omega, weights, a, var)
    h_dress = ata.sum(axis=0)
    h_dress += 1e-9 * max(float(np.trace(h_dress, axis1=1, axis2=2).max()), 1.0) * np.eye(3)
    inv_dress = np.linalg.inv(h_dress)

    def precondition(r: np.ndarray) -> np.ndarray:
        # P^-1 in the parameters: B^T P^-1 B with B = expand . diag(1 / count), symmetric positive.
        parts = np.split(r, np.cumsum(sizes)[:-1])
        out = []
        for (name, m), p in zip(maps.items(), parts):
            y = m.expand(p * spread[name]).reshape(char.block(name).shape)
            y = jacobi(y) if name == "offsets" else np.einsum("vab,vb->va", inv_dress, y)
            out.append(m.project(y.ravel()))
        return np.concatenate(out)

    n = sum(sizes)
    x0 = np.concatenate([m.project(char.block(name).ravel()) for name, m in maps.items()])
    x, _ = spl.cg(spl.LinearOperator((n, n), matvec=hessian), g, x0=x0, rtol=tolerance, maxiter=iterations,
                  M=spl.LinearOperator((n, n), matvec=precondition))
    solved = full(x)
    return replace(char, **{name: solved[name] for name in maps})


# --- initialisation, the schedule, resumable state --------------------------------------------

def initial_dress(model: Model, data: FitData, bones: np.ndarray, poses: np.ndarray,
                  weights: np.ndarray) -> np.ndarray:
    """§4.1.3: the standard scan's matched vertices unposed by inverse LBS, (V, 3) metres.

    Each vertex's blended transform sum_j s_ij M_j M̄_j^-1 is inverted (the standard scan's
    matched surface is trusted everywhere, holes included)."""
    std = 0 if data.standard is None else data.standard
    kin = kinematics(model.skeleton, poses[std:std + 1], bones)
    w = weight_matrix(model, weights)
    # LBS is affine in each dress vertex: v_i = A_i x_i + t_i; read A_i and t_i off four calls.
    n_v = w.shape[0]
    t = lbs(np.zeros((n_v, 3)), w, kin.frames, kin.dress_frames)[0]
    a = np.stack([lbs(np.tile(e, (n_v, 1)), w, kin.frames, kin.dress_frames)[0] - t for e in np.eye(3)], axis=2)
    return np.linalg.solve(a, (np.nan_to_num(data.targets[std]) - t)[..., None])[..., 0]


@dataclass(frozen=True)
class FitSettings:
    """iterations: L-BFGS-B iterations per stage of :data:`SCHEDULE`; segment: iterations
    per round (a round is Gauss-Newton on the poses, the exact dress, with the offsets in the
    stages that fit them (:func:`solve_offsets`), then L-BFGS-B on the stage's blocks from a
    fresh memory; rounds are the granularity of checkpoints);
    pose_iterations: Levenberg-Marquardt steps per scan and round (fewer once a step gains less
    than the fraction pose_tolerance of the scan's energy); offset_iterations: conjugate-
    gradient iterations of the exact offset solve per round at most (:func:`solve_offsets`);
    tolerance: a round that lowers the energy by less than this fraction ends the stage;
    trust_standard: weight 1 on the standard scan; block_solvers False: L-BFGS-B alone on every block of the stage (the
    paper's optimiser, kept for comparison); correctives False: no stage fits the offsets, which
    stay at the start's (zero): the SSD-alone character of the same schedule, the baseline the
    correctives are measured against."""

    iterations: tuple[int, ...] = (40, 60, 100, 100)
    segment: int = 25
    pose_iterations: int = 4
    pose_tolerance: float = 1e-4
    # Measured on the small world's s00 (bench fit): 40, 100 and 300 iterations give the same
    # figures to 0.01 mm (each round starts from the last round's offsets).
    offset_iterations: int = 50
    tolerance: float = 1e-6
    trust_standard: bool = True
    block_solvers: bool = True
    correctives: bool = True
    # The fitted poses of the small world's s00 end up to 48 degrees from the keys chosen at its
    # IK poses (clavicles, shoulders), leaving keys with no scan near them. Chosen again from the
    # fitted poses, the bench's held-out arm RMS fell from 5.79 to 5.15 mm (SSD alone 6.35 mm);
    # train RMS 1.90 -> 2.00 mm.
    keys_from_fitted_poses: bool = True


@dataclass
class FitState:
    """Where a fit is: stage (index into SCHEDULE, len = done), iterations spent in the stage,
    the character, variances and a log (rows: stage, iterations, energy, RMS mm)."""

    stage: int
    spent: int
    char: Character
    var: Variances
    log: list[tuple[int, int, float, float]] = field(default_factory=list)

    @property
    def done(self) -> bool:
        return self.stage >= len(SCHEDULE)


class Fitter:
    """Runs the schedule one segment at a time (:meth:`step`), so that a caller can checkpoint
    the :class:`FitState` between segments and resume it identically.

    rekey: builds the model whose corrective keys come from poses (S, Q); with
    ``settings.keys_from_fitted_poses`` it is called with the fitted poses as a stage with
    offsets begins while the offsets are still all zero (the first such stage, in practice), and
    the offsets are laid out anew. A caller resuming a saved state passes the model of the
    correctives saved with it.
    """

    def __init__(self, model: Model, data: FitData, state: FitState, settings: FitSettings = FitSettings(),
                 rekey: Callable[[np.ndarray], Model] | None = None):
        self.model, self.data, self.state, self.settings = model, data, state, settings
        self.rekey = rekey
        self.terms: dict[str, float] = {}  # energy terms after the last round

    def _rekeyed(self, s: FitState) -> FitState:
        """``s`` on a model keyed at its poses if it is where the keys are chosen again, else ``s``."""
        cfg = self.settings
        if (self.rekey is None or not (cfg.keys_from_fitted_poses and cfg.correctives) or s.spent
                or "offsets" not in SCHEDULE[s.stage] or np.any(s.char.offsets)):
            return s
        self.model = self.rekey(s.char.poses)
        return replace(s, char=replace(s.char, offsets=np.zeros((self.model.correctives.n_offsets, 3))))

    def step(self, interrupt: Callable[[], bool] | None = None) -> FitState:
        """One segment of the current stage; moves to the next stage when the budget is spent
        or the optimiser converged. Entering the last stage re-estimates the variances."""
        from scanfit.learning.variances import estimate

        s, cfg = self.state, self.settings
        if s.done:
            return s
        s = self.state = self._rekeyed(s)
        budget = min(cfg.segment, cfg.iterations[s.stage] - s.spent)
        if budget <= 0:
            self.state = replace(s, stage=s.stage + 1, spent=0)
            return self.state
        var = s.var
        if s.stage == len(SCHEDULE) - 1 and s.spent == 0:
            var = estimate(residuals(self.model, self.data, s.char, cfg.trust_standard), self.model)
        blocks, char = tuple(b for b in SCHEDULE[s.stage] if cfg.correctives or b != "offsets"), s.char
        before = energy(self.model, self.data, char, var, cfg.trust_standard)[0]["total"]
        rest = blocks
        if cfg.block_solvers:
            if "poses" in blocks:
                char = solve_poses(self.model, self.data, char, var, cfg.pose_iterations, cfg.trust_standard,
                                   cfg.pose_tolerance)
            if "offsets" in blocks:
                char = solve_offsets(self.model, self.data, char, var, cfg.trust_standard,
                                     iterations=cfg.offset_iterations, with_dress="dress" in blocks)
            elif "dress" in blocks:
                char = solve_dress(self.model, self.data, char, cfg.trust_standard)
            rest = tuple(b for b in blocks if b not in ("poses", "dress")) or blocks
        char, used, converged = minimise(self.model, self.data, char, var, rest, budget,
                                         cfg.trust_standard, interrupt)
        terms, _ = energy(self.model, self.data, char, var, cfg.trust_standard)
        self.terms = terms
        rms = residuals(self.model, self.data, char, cfg.trust_standard).rms_mm()
        spent = s.spent + max(used, 1)
        converged = converged or before - terms["total"] < cfg.tolerance * abs(before)
        log = s.log + [(s.stage, spent, terms["total"], rms)]
        if converged or spent >= cfg.iterations[s.stage]:
            self.state = FitState(s.stage + 1, 0, char, var, log)
        else:
            self.state = FitState(s.stage, spent, char, var, log)
        return self.state
