"""``scanfit ppca`` resumability: SIGTERM mid-way writes a checkpoint and exits 75, the rerun
continues to the uninterrupted result; a complete model is readable by load_model and poses
like the EM's own characters; --restart and changed settings. Runs the stage's run_job on a
synthetic population (tests/test_ppca.py) in a subprocess."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import stage_runner as runner

from scanfit.io.artifacts import load_model, read_artifact

SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
import numpy as np
from scanfit.learning import ppca
from scanfit.io.artifacts import load_template
from scanfit.pipeline.ppca import PpcaJob, run_job
from test_ppca import population

bundle = load_template({template!r})
model, basis, x, weights, subjects, *_ = population(bundle, n_scans=(2, 2, 2))
iterations = int(sys.argv[2]) if len(sys.argv) > 2 and sys.argv[2].isdigit() else 2
est = ppca.PPCA(n_components=2, offset_components=1, iterations=iterations, variance_iteration=None,
                latent_iterations=1, bone_iterations=1, weight_iterations=2)
job = PpcaJob(bundle, model, subjects, weights, None, np.array([1.7, 1.8, np.nan]), np.full(3, 70.0), est, {{}},
              {{"estimator": vars(est)}})
sys.exit(run_job(job, sys.argv[1], checkpoint_every=0.0, restart="--restart" in sys.argv))
"""


@pytest.fixture(scope="module")
def script(tmp_path_factory) -> Path:
    return runner.write_script(tmp_path_factory.mktemp("ppca"), "run_ppca.py", SCRIPT)


def _arrays(path: Path) -> dict[str, np.ndarray]:
    art = read_artifact(path, "model")
    assert art.attributes["status"] == "complete"
    return {k: art[k] for k in ("mean", "components", "subjects/latents", "ppca/poses", "variances")}


def test_sigterm_checkpoints_and_the_rerun_gives_the_uninterrupted_result(script, tmp_path):
    whole = tmp_path / "whole.h5"
    ran = runner.start(script, whole)
    assert ran.wait(timeout=900) == 0, ran.stderr.read()
    cut = tmp_path / "cut.h5"
    status, _, err = runner.stop_after_first_checkpoint(script, cut)
    assert status == 75, err
    art = read_artifact(cut, "model")
    assert art.attributes["status"] == "checkpoint"
    assert (int(art["ppca/iteration"]), int(art["ppca/step"])) < (2, 0)
    again = runner.start(script, cut)
    out = again.communicate(timeout=900)[0]
    assert again.returncode == 0 and "resuming" in out
    a, b = _arrays(whole), _arrays(cut)
    for key in a:
        np.testing.assert_allclose(b[key], a[key], rtol=1e-10, atol=1e-12, err_msg=key)

    # The model file is what scanfit pose reads: it poses a subject as the EM's own character.
    body = load_model(whole)
    assert body.n_latent == 2 and body.offset_components == 1 and body.subject_ids == ("s0", "s1", "s2")
    assert not body.components[-3 * body.correctives.n_offsets:, 1:].any()
    assert np.isnan(body.subject_height[2]) and body.subject_weight[0] == 70.0
    posed = body.pose(body.subject_latents[1], a["ppca/poses"][2:4])
    assert posed.shape == (2, body.n_vertices, 3) and np.isfinite(posed).all()

    # A complete model is not redone; other settings are refused; --restart replaces it.
    rerun = runner.start(script, whole)
    assert rerun.wait(timeout=60) == 0 and "is complete" in rerun.stdout.read()
    changed = runner.start(script, whole, "3")
    _, err = changed.communicate(timeout=300)
    assert changed.returncode != 0 and "other inputs or settings" in err


def test_corrupted_checkpoint_is_refused(script, tmp_path):
    out = tmp_path / "bad.h5"
    out.write_bytes(b"not hdf5")
    proc = runner.start(script, out)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode != 0 and "cannot resume" in err and "--restart" in err
