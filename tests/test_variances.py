"""Closed-form variances (eq. 12)."""
from __future__ import annotations

from dataclasses import replace

import fit_synthetic as fs
import numpy as np
import pytest

from scanfit.errors import ScanfitError
from scanfit.geometry import mesh
from scanfit.io.artifacts import load_character
from scanfit.learning import fit, variances
from scanfit.pipeline.fit import make_job, write_character
from scanfit.pipeline.variances import run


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
    # Eq. 10 as the paper counts it: V Gaussians of dimension J.
    np.testing.assert_allclose(var.s, (res.weights ** 2).sum() / res.weights.size)
    assert var.b == fit.Variances().b  # no prior joints: the previous value is kept


def test_variances_stage_rewrites_the_character(tmp_path):
    syn = fs.make(fs.template_bundle(), n_scans=2, noise_m=2e-3, hole_fraction=0.0)
    job = make_job(syn.bundle, syn.data.targets, syn.data.confidence, ("a", "b"), 0, syn.truth.poses,
                   syn.truth.bones, fit.weight_matrix(syn.model, syn.truth.weights), fit.FitSettings())
    path = tmp_path / "character.h5"
    truth = replace(syn.truth, offsets=np.zeros((job.model.correctives.n_offsets, 3)))
    write_character(job, path, fit.FitState(len(fit.SCHEDULE), 0, truth, fit.Variances()), "complete")
    var = run(job, path)
    _, state, _, status = load_character(path, syn.bundle)
    assert status == "complete" and state.var == var
    expected = variances.estimate(fit.residuals(job.model, job.data, truth), job.model)
    np.testing.assert_allclose(state.var.as_array(), expected.as_array())
    # A character fitted to other scans is refused with a one-line error naming the file.
    other = make_job(syn.bundle, syn.data.targets[:1], syn.data.confidence[:1], ("a",), 0, syn.truth.poses[:1],
                     syn.truth.bones, fit.weight_matrix(syn.model, syn.truth.weights), fit.FitSettings())
    with pytest.raises(ScanfitError, match=r"character\.h5: was fitted to other scans"):
        run(other, path)


def test_eq_12_counts_the_offset_edges_inside_the_regions():
    # Eq. 11 has one 3-D Gaussian per (key, mesh edge with an end in the key's region): an edge
    # outside every region is identically zero and is not counted, an edge crossing the border
    # (k_i - 0) is. Counted here from the mesh, independently of smoothness_operator.
    syn = fs.make(fs.template_bundle(), n_scans=2, noise_m=2e-3, hole_fraction=0.0)
    corr, t = syn.model.correctives, syn.bundle.template
    e = mesh.edges(t.faces)
    count = 0
    for key in np.unique(corr.offset_key):
        inside = np.zeros(t.n_vertices, bool)
        inside[corr.offset_vertex[corr.offset_key == key]] = True
        count += int(inside[e].any(axis=1).sum())
    assert count < len(np.unique(corr.offset_key)) * len(e)
    res = fit.residuals(syn.model, syn.data, syn.truth, trust_standard=False)
    var = variances.estimate(res, syn.model)
    np.testing.assert_allclose(var.k, float((res.offsets ** 2).sum()) / (3 * count), rtol=1e-12)
