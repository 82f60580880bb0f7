"""Closed-form variances (eq. 12)."""
from __future__ import annotations

import numpy as np

from scanfit import fit, variances

import fit_synthetic as fs


def test_eq_12_recovers_the_noise_and_minimises_eq_8():
    syn = fs.make(fs.template_bundle(), n_scans=2, noise_m=2e-3, hole_fraction=0.0)
    res = fit.residuals(syn.model, syn.data, syn.truth, trust_standard=False)
    var = variances.estimate(res, syn.model)
    # Noise of 2 mm per axis: sigma_v^2 close to (2 mm)^2 (confidence-weighted).
    assert abs(np.sqrt(var.v) - 2e-3) < 1e-4
    # sigma^2 = sum |e|^2 / (n d) is where n d / 2 log sigma^2 + sum |e|^2 / (2 sigma^2) is least.
    total, count = float((res.offsets ** 2).sum()), res.offsets.size
    nll = lambda s2: 0.5 * count * np.log(s2) + total / (2 * s2)
    assert nll(var.k) < min(nll(var.k * 1.01), nll(var.k / 1.01))
    np.testing.assert_allclose(var.s, (res.weights ** 2).sum() / res.weights.size)
    assert var.b == fit.Variances().b  # no prior joints: the previous value is kept
