"""Fitting the model to a new subject (§5): x and q recovered for a subject drawn from a known
model (synthetic, tests/test_ppca.py), and the structure refuses another template."""
from __future__ import annotations

from dataclasses import replace

import fit_synthetic as fs
import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from test_ppca import population

from scanfit.body.model import BodyModel
from scanfit.io.artifacts import read_artifact, template_datasets, write_artifact
from scanfit.learning import fit
from scanfit.learning.subject_fit import fit_identity, fit_structure, pattern_weights
from scanfit.pipeline.fit_subject import write_outputs
from scanfit.stages.cli import main


@pytest.fixture(scope="module")
def setup():
    bundle = fs.template_bundle()
    model, basis, x, weights, subjects, truth, _ = population(bundle, n_scans=(2, 2))
    mean, comps = basis.vectors()
    body = BodyModel(model.skeleton, bundle.template.faces, fit.weight_matrix(model, weights),
                     model.skeleton.joint_names, model.correctives, mean, comps, basis.offset_components,
                     fit.Variances(v=(5e-4) ** 2).as_array(), ("a",), np.zeros((1, basis.n_latent)),
                     np.array([np.nan]), np.array([np.nan]), bundle.hash)
    return bundle, model, body, x, weights, subjects, truth


def test_pattern_weights_round_trip(setup):
    bundle, model, body, x, weights, *_ = setup
    np.testing.assert_array_equal(pattern_weights(fit_structure(body, bundle), body.weights), weights)


def test_new_subject_x_and_poses_are_recovered(setup):
    bundle, model, body, x, weights, subjects, truth = setup
    s = subjects[1]
    start = 1e3 * np.sqrt(((body.pose(np.zeros(2), s.poses) - truth[1]) ** 2).sum(axis=-1).mean())
    result = fit_identity(body, fit_structure(body, bundle), s.data, s.poses, iterations=8)
    np.testing.assert_allclose(result.x, x[1], atol=0.05)
    err = 1e3 * np.sqrt(((result.posed - truth[1]) ** 2).sum(axis=-1).mean())
    assert err < 1.0 < start
    assert result.rms_mm.shape == (2,) and (result.rms_mm < 1.5).all()


def test_structure_refuses_another_template(setup):
    bundle, model, body, *_ = setup
    other = replace(body, template_hash="0" * 64)
    with pytest.raises(ValueError, match="another template"):
        fit_structure(other, bundle)


def test_cli_refuses_a_file_that_is_not_a_model(setup, tmp_path):
    bundle = setup[0]
    template = tmp_path / "template.h5"
    write_artifact(template, "template", template_datasets(bundle), template_hash=bundle.hash)
    scan = tmp_path / "a.ply"
    scan.write_text("ply\n")
    result = CliRunner().invoke(main, ["fit-subject", str(template), str(scan), "--template", str(template),
                                       "--out-dir", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert str(template) in result.output and "expected 'model'" in result.output
    assert not (tmp_path / "out").exists()


def test_outputs_are_a_subject_fit_artifact_and_meshes(setup, tmp_path):
    bundle, model, body, x, weights, subjects, truth = setup
    s = subjects[1]
    result = fit_identity(body, fit_structure(body, bundle), s.data, s.poses, iterations=1)
    model_file = tmp_path / "model.h5"
    model_file.write_bytes(b"stand-in model")
    write_outputs(tmp_path / "out", result, ["a_standing", "a_seated"], 0, bundle.template.faces, bundle.hash,
                  model_file)
    art = read_artifact(tmp_path / "out" / "subject.h5", "subject_fit", template_hash=bundle.hash)
    np.testing.assert_array_equal(art["x"], result.x)
    np.testing.assert_array_equal(art["scans/vertices"], result.posed)
    np.testing.assert_allclose(1e3 * art["scans/rms"], result.rms_mm)
    assert list(art["scans/ids"]) == ["a_standing", "a_seated"] and int(art["scans/standard"]) == 0
    mesh = trimesh.load(tmp_path / "out" / "a_seated.ply", process=False)
    np.testing.assert_allclose(mesh.vertices, result.posed[1], atol=1e-6)
