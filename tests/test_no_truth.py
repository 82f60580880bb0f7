"""No stage reads the sample world's truth: with its ``truth/`` folder deleted, the tiny world
goes through every stage (template, skin-init, IK, match, fit, ppca and report by the workflow;
then pose and fit-subject on the model it made)."""
from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest
from test_workflow import SNAKEMAKE, check_outputs, run_workflow

from scanfit.io.artifacts import read_artifact
from scanfit.io.inputs import read_project
from scanfit.world.build import build_world, get_preset

pytestmark = pytest.mark.skipif(not SNAKEMAKE.exists(), reason="snakemake is not installed")
SCANFIT = SNAKEMAKE.with_name("scanfit")


def _scanfit(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(SCANFIT), *args], capture_output=True, text=True, timeout=900, check=False)


def test_every_stage_runs_without_the_truth_folder(tmp_path):
    world = tmp_path / "tiny"
    build_world(world, get_preset("tiny"), seed=1, progress=False)
    shutil.rmtree(world / "truth")
    assert not (world / "truth").exists()
    checked = _scanfit("check", str(world / "project.yaml"))
    assert checked.returncode == 0, checked.stderr[-3000:]

    out = tmp_path / "work"
    out.mkdir()
    done = run_workflow(world, out, "local")
    assert done.returncode == 0, (done.stdout + done.stderr)[-4000:]
    check_outputs(world, out)

    project = read_project(world / "project.yaml")
    subject = read_artifact(out / "model.h5", "model").names("subjects/ids")[0]
    poses = read_artifact(out / "skeletons.h5", "skeletons")["scans/poses"][:2]
    np.save(tmp_path / "q.npy", poses)
    posed = _scanfit("pose", str(out / "model.h5"), "--subject", subject, "--q", str(tmp_path / "q.npy"),
                     "--out-dir", str(tmp_path / "posed"))
    assert posed.returncode == 0, posed.stderr[-3000:]
    assert len(list((tmp_path / "posed").glob("frame_*.obj"))) == len(poses)

    scans = project.subjects[-1].scans
    fitted = _scanfit("fit-subject", str(out / "model.h5"), *(str(e.mesh) for e in scans),
                      "--template", str(out / "template.h5"), "--out-dir", str(tmp_path / "subject"),
                      "--iterations", "2")
    assert fitted.returncode == 0, fitted.stderr[-3000:]
    assert (tmp_path / "subject" / "subject.h5").is_file()
    assert sorted(p.stem for p in (tmp_path / "subject").glob("*.ply")) == sorted(e.mesh.stem for e in scans)
