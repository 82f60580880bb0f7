"""Attribute trends (§5, Fig. 6): the regression, the measurements, weight edits at constant
height on a synthetic model whose latents stretch and widen the body, and ``scanfit trend``."""
from __future__ import annotations

import re
from dataclasses import replace

import fit_synthetic as fs
import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from scanfit.body.model import BodyModel
from scanfit.errors import ScanfitError
from scanfit.io.artifacts import model_datasets, write_artifact
from scanfit.learning import trends
from scanfit.learning.character import body_model_of
from scanfit.stages.cli import main
from scanfit.world.build import DENSITY_KG_M3


@pytest.fixture(scope="module")
def model() -> BodyModel:
    """K = 3: x0 stretches the dress vertically (5 % per unit, feet fixed), x1 widens it
    horizontally (8 % per unit), x2 a smooth bump; 12 subjects with measured metadata."""
    syn = fs.make(fs.template_bundle(), n_scans=2)
    t = syn.bundle.template
    base = body_model_of(syn.model, syn.truth, t.faces, syn.bundle.influence_names, t.hash)
    v = t.vertices
    n_v = len(v)
    stretch = np.zeros_like(v)
    stretch[:, 1] = 0.05 * (v[:, 1] - v[:, 1].min())
    widen = np.zeros_like(v)
    widen[:, [0, 2]] = 0.08 * (v[:, [0, 2]] - v[:, [0, 2]].mean(axis=0))
    bump = np.zeros_like(v)
    bump[:, 2] = 0.004 * np.sin(5.0 * v[:, 1])
    w = np.zeros((len(base.mean), 3))
    for k, d in enumerate((stretch, widen, bump)):
        w[:3 * n_v, k] = d.ravel()
    rng = np.random.default_rng(3)
    x = rng.normal(size=(12, 3))
    shell = replace(base, components=w, subject_latents=np.zeros((1, 3)))
    measured = np.array([trends.measure(shell, xi) for xi in x])
    return replace(shell, subject_ids=tuple(f"s{i:02d}" for i in range(12)), subject_latents=x,
                   subject_height=measured[:, 0] + rng.normal(scale=0.002, size=12),
                   subject_weight=measured[:, 1] + rng.normal(scale=0.2, size=12))


def test_density_is_the_sample_worlds():
    assert trends.DENSITY_KG_M3 == DENSITY_KG_M3


def test_measure_is_extent_and_volume(model):
    height, weight = trends.measure(model, np.zeros(3))
    dress = model.character(np.zeros(3))[0]
    assert height == pytest.approx(np.ptp(dress[:, 1]))
    assert weight == pytest.approx(trimesh.Trimesh(dress, model.faces).volume * 1010.0)
    # Stretching by 5 % scales height and volume by 1.05 exactly (the feet are at the bottom).
    h1, w1 = trends.measure(model, np.array([1.0, 0.0, 0.0]))
    assert h1 == pytest.approx(1.05 * height) and w1 == pytest.approx(1.05 * weight)


def test_trend_recovers_an_exact_linear_relation(model):
    true = np.array([[2.0, -1.0, 0.5], [0.05, 0.1, 0.0], [-4.0, -5.0, 1.0]])
    design = np.column_stack([model.subject_height, model.subject_weight, np.ones(12)])
    exact = replace(model, subject_latents=design @ true)
    trend = trends.fit_trend(exact)
    np.testing.assert_allclose(trend.coefficients, true, atol=1e-9)
    assert trend.rms.max() < 1e-9 and len(trend.subjects) == 12


def test_weight_edit_keeps_height(model):
    trend = trends.fit_trend(model)
    x = model.subject("s04")
    h0, w0 = trends.measure(model, x)
    h1, w1 = trends.measure(model, trends.edit_weight(model, trend, x, 10.0))
    assert abs(h1 - h0) < 5e-3 and abs(w1 - w0 - 10.0) < 2.0, (h1 - h0, w1 - w0)
    h2, w2 = trends.measure(model, trends.edit_weight(model, trend, x, 10.0, hold_height=True))
    assert abs(h2 - h0) < trends.HEIGHT_TOLERANCE_M and abs(w2 - w0 - 10.0) < 2.0, (h2 - h0, w2 - w0)
    # Exact weight: the measured change is the asked one, alone or with the height held.
    h3, w3 = trends.measure(model, trends.edit_weight(model, trend, x, 10.0, exact_weight=True))
    assert abs(w3 - w0 - 10.0) < trends.WEIGHT_TOLERANCE_KG and abs(h3 - h0) < 5e-3, (h3 - h0, w3 - w0)
    h4, w4 = trends.measure(model, trends.edit_weight(model, trend, x, -7.0, hold_height=True, exact_weight=True))
    assert abs(w4 - w0 + 7.0) < trends.WEIGHT_TOLERANCE_KG and abs(h4 - h0) < trends.HEIGHT_TOLERANCE_M


def test_an_edit_the_directions_cannot_reach_is_refused(model):
    # A trend with no weight direction cannot reach 10 kg.
    trend = trends.fit_trend(model)
    flat = replace(trend, coefficients=np.array([trend.per_metre, np.zeros(3), trend.coefficients[2]]))
    with pytest.raises(ScanfitError, match="the edit missed its targets"):
        trends.edit_weight(model, flat, model.subject("s04"), 10.0, exact_weight=True)


def test_no_latents_or_metadata_is_refused(model):
    with pytest.raises(ScanfitError, match="no latent dimensions"):
        trends.fit_trend(replace(model, components=np.zeros((len(model.mean), 0)), offset_components=0,
                                 subject_latents=np.zeros((12, 0))))
    with pytest.raises(ScanfitError, match="only 3 subjects have height and weight"):
        trends.fit_trend(replace(model, subject_weight=np.where(np.arange(12) < 3, 70.0, np.nan)))


def test_trend_stage_writes_the_edited_identity(model, tmp_path):
    path = write_artifact(tmp_path / "model.h5", "model", model_datasets(model), template_hash=model.template_hash,
                          attributes={"status": "complete"})
    result = CliRunner().invoke(main, ["trend", str(path), "--subject", "s02", "--weight-change", "10",
                                       "--hold-height", "--out", str(tmp_path / "x.txt")])
    assert result.exit_code == 0, result.output
    x = np.loadtxt(tmp_path / "x.txt")
    expected = trends.edit_weight(model, trends.fit_trend(model), model.subject("s02"), 10.0, hold_height=True)
    np.testing.assert_allclose(x, expected, rtol=1e-15)
    assert "s02 height" in result.output and "kg of +10)" in result.output
    exact = CliRunner().invoke(main, ["trend", str(path), "--subject", "s02", "--weight-change", "10",
                                      "--hold-height", "--exact-weight", "--out", str(tmp_path / "x.npy")])
    assert exact.exit_code == 0, exact.output
    assert "(+10.00 kg of +10)" in exact.output and re.search(r"\([+-]0\.00 mm\)", exact.output), exact.output
    bad = CliRunner().invoke(main, ["trend", str(path), "--subject", "s02", "--weight-change", "10",
                                    "--out", str(tmp_path / "x.h5")])
    assert bad.exit_code == 2 and "must be .npy, .txt or .csv" in bad.output and not (tmp_path / "x.h5").exists()
