"""Closed-form variance estimates of Allen et al. 2006 (§4.1.6, eq. 12).

For a term made of n Gaussians of dimension d with residuals e_i, the sigma^2 that minimises
eq. 8 is sum_i |e_i|^2 / (n d). The data term's Gaussians are weighted by the matching
confidence, so its n is the sum of the weights (a weight-c observation counts c times). The
weight prior (eq. 10) has one Gaussian per vertex of dimension J, as the paper counts it,
although only about a tenth of the V x J entries of U^2 s can be non-zero (counting only
those was measured: held-out arm RMS 9.9 mm instead of 9.6 on the small world's s01, train
RMS unchanged, so the paper's count is kept).
"""
from __future__ import annotations

import numpy as np

from .fit import Model, Residuals, Variances


def _sigma2(residual: np.ndarray, count: float, dimension: int, fallback: float) -> float:
    """sum |e|^2 / (n d); ``fallback`` when a term has no Gaussians or an all-zero residual
    (a zero variance would make its term infinitely stiff)."""
    total = float((residual ** 2).sum())
    return total / (count * dimension) if count > 0 and total > 0 else fallback


def estimate(res: Residuals, model: Model, previous: Variances = Variances()) -> Variances:
    """sigma_v^2, sigma_b^2, sigma_s^2, sigma_k^2 from the residuals of a fit (eq. 12).

    res: :func:`scanfit.fit.residuals` of the character; model: its structure (for the number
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
