"""Levenberg-Marquardt on the marker IK energy (:mod:`scanfit.learning.ik_energy`): iteratively
reweighted normal equations for the robust marker loss, solved scan block by scan block.

Shapes: S scans, Q pose DOFs per scan; x is the energy's state [b, q, l].
"""
from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from scanfit.learning.ik_energy import Problem, robust_energy, terms


def pose_blocks(p: Problem, free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How the normal equations over the columns ``free`` (bool) split: the positions among
    the free columns (S', Q) of the pose DOFs of each scan whose pose only its own terms touch
    (every free scan's but the standard one's, which the clavicle term of
    :func:`scanfit.learning.ik_energy.terms` ties to every other scan's), and the positions
    (G,) of the rest (bones, offsets, the standard pose), shared by all scans."""
    n_b, n_s, _ = p.sizes
    n_q = p.skeleton.n_pose_dofs
    tied = p.standard if p.standard is not None and n_s > 1 else None
    cols = n_b + np.arange(n_s)[:, None] * n_q + np.arange(n_q)               # (S, Q)
    own = free[cols].all(axis=1) & (np.arange(n_s) != tied)
    blocks = (np.cumsum(free) - 1)[cols[own]]
    shared = np.ones(int(free.sum()), dtype=bool)
    shared[blocks.ravel()] = False
    return blocks, np.flatnonzero(shared)


def damped_step(h: sp.csr_matrix, g: np.ndarray, lam: float, blocks: np.ndarray, shared: np.ndarray
                ) -> np.ndarray:
    """The step solving (H + lam diag(diag H + 1e-9)) step = -g, H (n, n) symmetric and
    block-diagonal on ``blocks`` (S', K) apart from the ``shared`` columns (:func:`pose_blocks`).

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


def levenberg_marquardt(p: Problem, x: np.ndarray, active: np.ndarray, free: np.ndarray,
                        kappa: float) -> tuple[np.ndarray, float, int, bool]:
    """Minimise the energy with Cauchy scale ``kappa`` over the columns ``free`` (bool) from x.

    Each iteration reweights (IRLS), solves the damped normal equations (by scan blocks,
    :func:`damped_step`) and keeps the step only if the robust energy drops.
    Returns x, energy, iterations and whether the relative decrease fell below tolerance.
    """
    st = p.settings
    blocks, shared = pose_blocks(p, free)
    current = terms(p, x, active)
    cost, w = robust_energy(current, kappa)
    lam = 1e-3
    for it in range(1, st.max_iterations + 1):
        jw = sp.diags(np.sqrt(w)) @ current.jac[:, free]
        h = (jw.T @ jw).tocsr()
        g = jw.T @ (np.sqrt(w) * current.r)
        while True:
            try:
                step = damped_step(h, g, lam, blocks, shared)
            except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
                step = None
            if step is not None:
                trial = x.copy()
                trial[free] += step
                t_new = terms(p, trial, active)
                c_new, w_new = robust_energy(t_new, kappa)
                if c_new < cost:
                    break
            lam *= 4.0
            if lam > 1e12:
                return x, cost, it, True  # no step lowers the energy: a minimum to precision
        decrease = cost - c_new
        x, current, cost, w = trial, t_new, c_new, w_new
        lam = max(lam / 3.0, 1e-9)
        if decrease <= st.tolerance * max(cost, 1.0):
            return x, cost, it, True
    return x, cost, st.max_iterations, False
