"""The multi-identity model of Allen et al. 2006 (§4.2, eq. 13): c = W x + c̄ learned by a
winner-take-all EM through the corrective enveloping function.

Every subject beta (many-pose and two-pose alike) has a latent x_beta ~ N(0, I) (K dims); its
character vector is c_beta = W x_beta + c̄ = (v̄, b, k), the enveloping weights s are shared and
every scan a has its own pose q_a. The energy (:mod:`scanfit.learning.ppca_energy`) is eq. 8
with c replaced by W x + c̄, summed over subjects, plus the latent prior::

    E = sum_beta [ data_beta / (2 sigma_v^2) + eq. 9_beta / (2 sigma_b^2) + |x_beta|^2 / 2 ]
        + sum_m eq. 11(k_m) / (2 sigma_k^2) + |W|^2 / (2 tau^2) + |k̄|^2 / (2 tau_k^2)
        + eq. 10(s) / (2 sigma_s^2)        (rows of s sum to one by construction)

Eq. 11 is a prior on the mean offsets and on each offset component k_m (a smooth basis gives
smooth offsets to everyone), not on each subject's k(x): on k(x) it would pull the latents
towards whatever x makes the components cancel the mean's roughness, against the data (eq. 12
gives it far more Gaussians than the data has). The last terms are Gaussian priors on the
components, one tau per part of c so that no unit dominates (with fewer subjects than
components the MAP W is otherwise not unique), and on the mean offsets k̄. The offset
components' is tight, TAU["offsets"] = 1 mm, the size of the truth's identity-dependent part of
the pose-dependent deformation (bench ppca ``truth_pose_dependent_rms_mm.identity``): with two
to six pose-dense subjects each column of W_k otherwise fits their noise (5-14 mm RMS per
subject at 1 cm, docs/benchmarks.md). k̄'s (TAU_MEAN_OFFSETS = 1 cm: correctives are a few cm)
only bounds it: eq. 11 alone leaves a key's offsets free to grow wherever only small or
cancelling RBF weights of a few scans see them.

The EM alternates blocks (§4.2.1), each kept only if it lowers E
(:mod:`scanfit.learning.ppca_steps`, :mod:`scanfit.learning.latent_fit`):

- ``basis``: the dress and offset rows of [c̄ W] given x, q, b and s. f is linear in them: each
  vertex's posed position is A_ai (v̄_i + sum_c omega_ac k_ci) + t_ai, so every vertex's mean
  and components are one small least-squares problem over all scans of all subjects; then the
  offset rows [k̄ W_k] minimise E exactly given the new dress
  (:func:`scanfit.learning.offsets.solve_offset_rows`);
- ``bones``: the bone rows of [c̄ W] by Levenberg-Marquardt (data and eq. 9, exact Jacobians);
- ``weights``: the shared enveloping weights s by L-BFGS-B over every subject's data
  (:func:`scanfit.learning.ppca_steps.solve_weights`);
- ``latents``: each subject's x and its scans' poses q together by Levenberg-Marquardt
  (:func:`scanfit.learning.latent_fit.fit_latent`).

x is initialised by PCA of the subjects' (IK) bone DOFs, each DOF standardised (§4.2.2); only
the first ``offset_components`` columns of W carry offsets k (§4.2.3: 3 of 9, because the
paper's six pose-dense subjects over-fitted six; by default here half the pose-dense subjects,
at most 3: :func:`offset_components_for`). The variances start as the many-pose character's
eq. 12 estimates (§4.2.3: the rest of c̄ starts as the single-person variables; without a
character the paper's initial ones) and may be re-estimated in closed form (eq. 12) once, at
the start of a chosen sweep (:class:`PPCA`; by default not: pooled over k̄ and the offset
components, whose edge differences are tiny, sigma_k collapses to 4.5x below the single fit's
and stiffens the offsets, docs/benchmarks.md). s starts from the many-pose character's weights
(or the initial weights); the offsets start as the character's k̄ (or zero) with W_k = 0 and
are first solved in sweep 1, once every subject's x and poses have been fitted: solved beside
the IK poses and the bone-PCA latents they absorb the initial misfit (k(x) of 100-400 mm).

Each subject has its own dress pose, its standard scan's pose wherever the EM moves it: its
RBFs are recentred there (:func:`scanfit.learning.ppca_energy.own_recentring`), so its
correctives vanish in its standard scan exactly and its offsets describe only what other poses
add; the ``latents`` block differentiates every scan through the recentring too
(:func:`scanfit.learning.latent_fit.fit_latent`).

Shapes: S subjects, T scans over all subjects, V vertices, B bone DOFs, Q pose DOFs, N offset
rows, K latent dims, Ko = offset components. Metres and radians.
"""
from __future__ import annotations

import signal
from dataclasses import replace
from typing import Callable

import numpy as np

from scanfit.learning.character import Model, Residuals, Variances, residuals
from scanfit.learning.latent_fit import fit_latent, rbf_omega, scan_linearisation, subject_system
from scanfit.learning.offsets import OffsetSystem, solve_offset_rows
from scanfit.learning.ppca_energy import (
    TAU,
    TAU_MEAN_OFFSETS,
    Basis,
    PpcaState,
    Subject,
    offset_ridge,
    own_recentring,
    poser,
    segments,
    standard_poses,
    state_characters,
    subject_character,
    subject_energy,
    total_energy,
    weight_prior,
)
from scanfit.learning.ppca_steps import solve_basis, solve_bones, solve_weights, weight_objective
from scanfit.learning.variances import estimate
from scanfit.workers import run_jobs

__all__ = ["MAX_OFFSET_COMPONENTS", "PPCA", "STEPS", "TAU", "TAU_MEAN_OFFSETS", "Basis", "OffsetSystem",
           "PpcaState", "Subject", "bone_latents", "fit_latent", "fit_subjects", "offset_components_for",
           "offset_ridge", "pooled_residuals", "pose_dense", "poser", "rbf_omega", "own_recentring",
           "scan_linearisation",
           "segments", "solve_basis", "solve_bones", "solve_offset_rows", "solve_weights", "standard_poses",
           "state_characters", "subject_character",
           "subject_energy", "subject_system", "total_energy", "weight_objective", "weight_prior"]

STEPS = ("basis", "bones", "weights", "latents")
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


# At most this many components carry offsets (§4.2.3: the paper found six over-fitted with its
# six pose-dense subjects and kept 3), and only one per two pose-dense subjects: with two, 3
# components put the two-pose subjects' novel poses above SSD alone, 1 below (docs/benchmarks.md).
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
    stiffens the offsets, module docstring);
    latent_iterations, bone_iterations: Levenberg-Marquardt steps per subject / bone block and sweep;
    weight_iterations: L-BFGS-B iterations on the shared weights s per sweep (0: s kept);
    offset_iterations, offset_tolerance: conjugate-gradient iterations at most and relative
    residual of the offset rows' solve per basis block (:func:`solve_offset_rows`; 30 iterations
    come within 0.003 mm train RMS of 100's, docs/benchmarks.md);
    seed: for the components beyond the bones' rank;
    jobs: subjects whose latents block is fitted at once, in spawned processes (each subject's
    x and poses depend on its own scans only, so the result does not depend on it).
    Fitted attributes: ``basis_``, ``latents_`` (S, K), ``poses_`` (T, Q), ``variances_``, ``log_``.
    """

    def __init__(self, n_components: int = 9, offset_components: int | None = None, iterations: int = 3,
                 variance_iteration: int | None = None, latent_iterations: int = 4, bone_iterations: int = 2,
                 weight_iterations: int = 10, offset_iterations: int = 30, offset_tolerance: float = 1e-4,
                 seed: int = 0, jobs: int = 1):
        if offset_components is not None and not 0 <= offset_components <= n_components:
            raise ValueError("PPCA: offset_components must be within 0..n_components")
        self.n_components, self.offset_components = n_components, offset_components
        self.iterations, self.variance_iteration = iterations, variance_iteration
        self.latent_iterations, self.bone_iterations = latent_iterations, bone_iterations
        self.weight_iterations = weight_iterations
        self.offset_iterations, self.offset_tolerance = offset_iterations, offset_tolerance
        self.seed, self.jobs = seed, jobs

    def offset_components_of(self, subjects: list[Subject]) -> int:
        """The number of components carrying offsets when learning from ``subjects``."""
        if self.offset_components is not None:
            return self.offset_components
        return offset_components_for(subjects, self.n_components)

    def initial_state(self, model: Model, subjects: list[Subject], weights: np.ndarray,
                      offsets: np.ndarray | None = None, var: Variances = Variances()) -> PpcaState:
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

    def step(self, model: Model, subjects: list[Subject], state: PpcaState) -> PpcaState:
        """Run the next block of the EM and return the new state (the input is not changed)."""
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
            state.latents, state.poses = self._fit_latents(model, subjects, state, var)
        energy, rms = total_energy(model, subjects, state)
        state.log.append((state.iteration, state.step, energy, rms))
        state.step += 1
        if state.step == len(STEPS):
            state.iteration, state.step = state.iteration + 1, 0
        return state

    def _fit_latents(self, model: Model, subjects: list[Subject], state: PpcaState, var: Variances
                     ) -> tuple[np.ndarray, np.ndarray]:
        """The latents block: every subject's x (S, K) and poses (T, Q) by :func:`fit_latent`,
        :attr:`jobs` subjects at once, the subjects with the most scans first."""
        segs = segments(subjects)
        starts = [(k, state.latents[k], state.poses[seg]) for k, seg in enumerate(segs)]
        context = (model, subjects, state.basis, state.weights, var, self.latent_iterations)
        if self.jobs > 1 and len(subjects) > 1:
            order = sorted(range(len(subjects)), key=lambda k: -len(subjects[k].poses))
            by_subject = dict(zip(order, run_jobs(_latent_job, [starts[k] for k in order],
                                                  min(self.jobs, len(subjects)), _start_latent_worker, context,
                                                  on_tick=lambda: None)))
            fitted = [by_subject[k] for k in range(len(subjects))]
        else:
            fitted = [_fit_latent_of(context, *start) for start in starts]
        latents, poses = state.latents.copy(), state.poses.copy()
        for k, (seg, (x, q)) in enumerate(zip(segs, fitted)):
            latents[k], poses[seg] = x, q
        return latents, poses

    @property
    def variance_sweep(self) -> int | None:
        """The sweep at whose start eq. 12 runs (None: never)."""
        v = self.variance_iteration
        return None if v is None else (v if v >= 0 else self.iterations + v)

    def done(self, state: PpcaState) -> bool:
        return state.iteration >= self.iterations

    def fit(self, model: Model, subjects: list[Subject], weights: np.ndarray,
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

    def transform(self, model: Model, subjects: list[Subject], iterations: int = 10
                  ) -> tuple[np.ndarray, np.ndarray]:
        """x (S', K) and poses (T', Q) of new subjects with the learned model fixed
        (:func:`fit_subjects`)."""
        return fit_subjects(model, self.basis_, subjects, self.state_.weights, self.variances_, iterations)


# What every subject's latent fit shares, in a worker process (:func:`_start_latent_worker`).
_LATENT_CONTEXT: tuple | None = None


def _start_latent_worker(model: Model, subjects: list[Subject], basis: Basis, weights: np.ndarray,
                         var: Variances, iterations: int) -> None:
    """A latents worker's setup: the shared context kept, and SIGTERM and SIGINT left to the
    parent (a batch scheduler's SIGTERM and a Ctrl-C reach the whole process group), which
    lets the block finish, checkpoints and exits (:mod:`scanfit.pipeline.long_run`)."""
    global _LATENT_CONTEXT
    _LATENT_CONTEXT = (model, subjects, basis, weights, var, iterations)
    for number in (signal.SIGTERM, signal.SIGINT):
        signal.signal(number, signal.SIG_IGN)


def _fit_latent_of(context: tuple, k: int, x: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Subject k's x (K,) and poses (n_k, Q) from the given start; ``context`` the arguments
    of :func:`_start_latent_worker`."""
    model, subjects, basis, weights, var, iterations = context
    return fit_latent(model, basis, subjects[k], x, poses, weights, var, iterations)


def _latent_job(k: int, x: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In a worker: :func:`_fit_latent_of` in the context its pool set up."""
    return _fit_latent_of(_LATENT_CONTEXT, k, x, poses)


def fit_subjects(model: Model, basis: Basis, subjects: list[Subject], weights: np.ndarray,
                 var: Variances, iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Latents (S, K) and poses (T, Q) of subjects not in training, the model fixed: x from 0
    (the mean person) and q from the subjects' own, by :func:`fit_latent` (each subject's dress
    pose is its standard scan's, ``poses[standard]`` of the result)."""
    xs, poses = [], []
    for s in subjects:
        x, q = fit_latent(model, basis, s, np.zeros(basis.n_latent), s.poses, weights, var, iterations)
        xs.append(x)
        poses.append(q)
    return np.stack(xs).reshape(len(subjects), basis.n_latent), np.concatenate(poses)


def pooled_residuals(model: Model, subjects: list[Subject], state: PpcaState) -> Residuals:
    """Every subject's :class:`Residuals` at ``state`` stacked into one, for eq. 12 over the
    whole training set: the weight terms (shared) once, eq. 11 that of k̄ and the components."""
    parts = [residuals(model, s.data, char) for s, char in zip(subjects, state_characters(model, subjects, state))]
    return Residuals(np.concatenate([p.data for p in parts]), np.concatenate([p.data_weights for p in parts]),
                         np.concatenate([p.prior for p in parts]), parts[0].weights,
                         np.concatenate([model.smoothness @ o for o in state.basis.offsets]))
