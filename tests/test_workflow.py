"""The Snakemake workflow on a tiny sample world: locally, and through a real one-node Slurm."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from scanfit.artifacts import load_template, read_artifact
from scanfit.inputs import read_project
from scanfit.world.build import build_world, get_preset

REPO = Path(__file__).resolve().parents[1]
SNAKEFILE = REPO / "workflows" / "Snakefile"
CLUSTER = REPO / "workflows" / "slurm" / "local-cluster.sh"
SNAKEMAKE = Path(sys.executable).with_name("snakemake")

pytestmark = pytest.mark.skipif(not SNAKEMAKE.exists(), reason="snakemake is not installed")


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("wf") / "tiny"
    build_world(folder, get_preset("tiny"), seed=1, progress=False)
    return folder


def run_workflow(world: Path, out: Path, profile: str, env: dict | None = None) -> subprocess.CompletedProcess:
    cmd = [str(SNAKEMAKE), "-s", str(SNAKEFILE), "--profile", str(REPO / "workflows" / "profiles" / profile),
           "--config", f"project={world / 'project.yaml'}", f"out={out}"]
    return subprocess.run(cmd, cwd=out.parent, capture_output=True, text=True, env=env, timeout=900)


def check_outputs(world: Path, out: Path) -> None:
    """Every artifact of the workflow is there, readable, and made for the same template."""
    bundle = load_template(out / "template.h5")
    read_artifact(out / "weights.h5", "weights", bundle.hash)
    read_artifact(out / "skeletons.h5", "skeletons", bundle.hash)
    project = read_project(world / "project.yaml")
    for _, scan in project.scans:
        read_artifact(out / "matched" / f"{scan.id}.h5", "matched", bundle.hash)


def test_local_profile_runs_and_resumes(tiny_world: Path, tmp_path: Path):
    out = tmp_path / "work"
    out.mkdir()
    first = run_workflow(tiny_world, out, "local")
    assert first.returncode == 0, first.stderr[-3000:]
    check_outputs(tiny_world, out)
    stamp = (out / "skeletons.h5").stat().st_mtime_ns
    again = run_workflow(tiny_world, out, "local")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "Nothing to be done" in again.stdout + again.stderr
    assert (out / "skeletons.h5").stat().st_mtime_ns == stamp


@pytest.fixture
def slurm_cluster(tmp_path: Path):
    if not (shutil.which("slurmctld") and shutil.which("slurmd") and shutil.which("munged")):
        pytest.skip("Slurm and munge are not installed (scripts/install-slurm.sh)")
    if os.geteuid() != 0:
        pytest.skip("the local Slurm cluster needs root")
    state = tmp_path / "slurm"
    started = subprocess.run(["bash", str(CLUSTER), "start", str(state)], capture_output=True, text=True)
    try:
        assert started.returncode == 0, started.stdout + started.stderr
        yield {**os.environ, "SLURM_CONF": str(state / "slurm.conf")}
    finally:
        subprocess.run(["bash", str(CLUSTER), "stop", str(state)], capture_output=True, text=True)


def test_slurm_profile_runs_through_the_batch_system(tiny_world: Path, tmp_path: Path, slurm_cluster: dict):
    out = tmp_path / "work"
    out.mkdir()
    result = run_workflow(tiny_world, out, "slurm", env=slurm_cluster)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "has been submitted with SLURM jobid" in result.stdout + result.stderr
    check_outputs(tiny_world, out)
