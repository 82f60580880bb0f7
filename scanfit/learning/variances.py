"""Closed-form variance estimates of Allen et al. 2006 (§4.1.6, eq. 12).

For a term made of n Gaussians of dimension d with residuals e_i, the sigma^2 that minimises
eq. 8 is sum_i |e_i|^2 / (n d). Each term's n, checked against eqs. 5 and 9-11:

- data (eq. 5): the confidence weights each observation's log-likelihood (§4.1.4), so a
  weight-c observation counts c times: n = sum of the weights, d = 3. sigma_v is re-estimated
  as well: the paper re-estimates "each of the aforementioned sigma values", sigma_v included;
- skeleton prior (eq. 9): one Gaussian per prior joint, d = 3;
- weight prior (eq. 10): one Gaussian per vertex of dimension J, as the paper counts it,
  although only about a tenth of the V x J entries of U^2 s can be non-zero. Counting only
  those (the structural non-zeros of U^2 times the influence pattern) triples sigma_s and leaves
  the bench fit's figures unchanged to 0.01 mm (docs/benchmarks.md), so the paper's count is kept;
- offset prior (eq. 11): one Gaussian per (key, mesh edge with an end in the key's region),
  d = 3; edges with both ends outside are identically zero and not counted.
"""
from __future__ import annotations

import numpy as np

from scanfit.learning.character import Model, Residuals, Variances


def _sigma2(residual: np.ndarray, count: float, dimension: int, fallback: float) -> float:
    """sum |e|^2 / (n d); ``fallback`` when a term has no Gaussians or an all-zero residual
    (a zero variance would make its term infinitely stiff)."""
    total = float((residual ** 2).sum())
    return total / (count * dimension) if count > 0 and total > 0 else fallback


def estimate(res: Residuals, model: Model, previous: Variances = Variances()) -> Variances:
    """sigma_v^2, sigma_b^2, sigma_s^2, sigma_k^2 from the residuals of a fit (eq. 12).

    res: :func:`scanfit.learning.character.residuals` of the character; model: its structure (for the number
    of weight rows and joints); previous: kept for a term without data.
    """
    weighted = np.sqrt(res.data_weights)[..., None] * res.data
    n_v, n_j = model.pattern.shape
    return Variances(
        v=_sigma2(weighted, float(res.data_weights.sum()), 3, previous.v),
        b=_sigma2(res.prior, len(res.prior), 3, previous.b),
        s=_sigma2(res.weights, n_v, n_j, previous.s),
        k=_sigma2(res.offsets, len(res.offsets), 3, previous.k),
    )
