"""``scanfit fit`` resumability: kill mid-way with SIGTERM, rerun, same result; corrupted
checkpoints; --restart. Runs the stage's run_job on a synthetic character in a subprocess."""
from __future__ import annotations

import signal
from pathlib import Path

import fit_synthetic as fs
import numpy as np
import pytest
import stage_runner as runner

from scanfit.errors import ScanfitError
from scanfit.io.artifacts import read_artifact
from scanfit.learning import fit
from scanfit.pipeline.fit import make_job, rekeyed_model, run_job, write_character

SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
import fit_synthetic as fs
from scanfit.learning import fit
from scanfit.io.artifacts import load_template
from scanfit.pipeline.fit import make_job, run_job

bundle = load_template({template!r})
syn = fs.make(bundle, n_scans=2)
settings = fit.FitSettings(iterations=(1, 2, 4, 2), segment=1, pose_iterations=1)
job = make_job(bundle, syn.data.targets, syn.data.confidence, ("a", "b"), 0, syn.start.poses,
               syn.start.bones, fit.weight_matrix(syn.model, syn.start.weights), settings)
sys.exit(run_job(job, sys.argv[1], checkpoint_every=0.0, restart="--restart" in sys.argv))
"""


@pytest.fixture(scope="module")
def script(tmp_path_factory) -> Path:
    return runner.write_script(tmp_path_factory.mktemp("fit"), "run_fit.py", SCRIPT)


def _arrays(path: Path) -> dict[str, np.ndarray]:
    art = read_artifact(path, "character")
    assert art.attributes["status"] == "complete"
    return {k: art[k] for k in ("dress", "bones", "scans/poses", "weights/data", "correctives/offsets", "variances")}


def test_sigterm_checkpoints_and_the_rerun_gives_the_uninterrupted_result(script, tmp_path):
    whole = tmp_path / "whole.h5"
    done = runner.start(script, whole)
    assert done.wait(timeout=300) == 0, done.stderr.read()
    cut = tmp_path / "cut.h5"
    status, out, err = runner.stop_after_first_checkpoint(script, cut)
    assert status == 75, (out, err)
    assert "checkpoint" in out
    assert read_artifact(cut, "character").attributes["status"] == "checkpoint"
    again = runner.start(script, cut)
    out, err = again.communicate(timeout=300)
    assert again.returncode == 0, err
    assert "resuming" in out
    a, b = _arrays(whole), _arrays(cut)
    for key in a:
        np.testing.assert_allclose(b[key], a[key], rtol=0, atol=1e-10, err_msg=key)
    # A complete fit is not redone.
    rerun = runner.start(script, cut)
    out, _ = rerun.communicate(timeout=120)
    assert rerun.returncode == 0 and "complete" in out


def test_sigint_checkpoints_too(script, tmp_path):
    cut = tmp_path / "cut.h5"
    status, out, err = runner.stop_after_first_checkpoint(script, cut, signal.SIGINT)
    assert status == 75, (out, err)
    assert "stopped by signal 2" in out
    assert read_artifact(cut, "character").attributes["status"] == "checkpoint"


def test_corrupted_checkpoint_is_refused_and_restart_recovers(tmp_path):
    syn = fs.make(fs.template_bundle(), n_scans=2)
    settings = fit.FitSettings(iterations=(1, 1, 1, 1), segment=1, pose_iterations=1)
    job = make_job(syn.bundle, syn.data.targets, syn.data.confidence, ("a", "b"), 0, syn.start.poses,
                   syn.start.bones, fit.weight_matrix(syn.model, syn.start.weights), settings)
    out = tmp_path / "bad.h5"
    out.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
    with pytest.raises(ScanfitError, match=r"bad\.h5.*--restart"):
        run_job(job, out, echo=lambda _m: None)
    assert run_job(job, out, restart=True, echo=lambda _m: None) == 0
    assert read_artifact(out, "character").attributes["status"] == "complete"
    # A real artifact cut short (a disk filled up, a copy interrupted): the same error, and
    # --restart writes a whole one again.
    whole = out.read_bytes()
    out.write_bytes(whole[:len(whole) // 2])
    with pytest.raises(ScanfitError, match=r"bad\.h5: cannot resume.*--restart"):
        run_job(job, out, echo=lambda _m: None)
    assert run_job(job, out, restart=True, echo=lambda _m: None) == 0
    assert read_artifact(out, "character").attributes["status"] == "complete"
    # A finished fit made from other settings is not silently reused.
    other = make_job(syn.bundle, syn.data.targets, syn.data.confidence, ("a", "b"), 0, syn.start.poses,
                     syn.start.bones, fit.weight_matrix(syn.model, syn.start.weights), fit.FitSettings())
    with pytest.raises(ScanfitError, match="other inputs or settings"):
        run_job(other, out, echo=lambda _m: None)


def test_a_checkpoint_after_the_keys_were_chosen_again_resumes_on_its_own_keys(tmp_path):
    """The keys move from the IK poses to the fitted ones as the offsets enter: a checkpoint
    written after that stores the new keys, and resuming from it gives the uninterrupted fit."""
    syn = fs.make(fs.template_bundle(), n_scans=2, pose_error=0.15)
    settings = fit.FitSettings(iterations=(1, 1, 3, 1), segment=1, pose_iterations=1)
    job = make_job(syn.bundle, syn.data.targets, syn.data.confidence, ("a", "b"), 0, syn.start.poses,
                   syn.start.bones, fit.weight_matrix(syn.model, syn.start.weights), settings)
    whole, cut = tmp_path / "whole.h5", tmp_path / "cut.h5"
    said = []
    assert run_job(job, whole, echo=said.append) == 0
    assert any("keys chosen again" in m for m in said)
    fitter = fit.Fitter(job.model, job.data, fit.FitState(0, 0, job.start, fit.Variances()), settings,
                        rekey=lambda poses: rekeyed_model(job, poses))
    while (fitter.state.stage, fitter.state.spent) < (2, 1):  # one segment into stage 2, the first with k
        fitter.step()
    assert fitter.model is not job.model
    write_character(job, cut, fitter.state, "checkpoint", fitter.model.correctives)
    said.clear()
    assert run_job(job, cut, echo=said.append) == 0
    assert any("resuming at stage 2" in m for m in said) and not any("keys chosen again" in m for m in said)
    a, b = read_artifact(whole, "character"), read_artifact(cut, "character")
    assert not np.array_equal(a["correctives/key_rotations"], job.model.correctives.key_rotations)
    for key in ("dress", "bones", "scans/poses", "weights/data", "correctives/offsets", "correctives/key_rotations",
                "correctives/linear", "variances"):
        np.testing.assert_allclose(b[key], a[key], rtol=0, atol=1e-10, err_msg=key)
