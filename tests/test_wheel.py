"""scanfit as a user installs it: a wheel in a fresh venv, run from a folder outside the checkout."""
from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from scanfit.world.build import build_world, get_preset

REPO = Path(__file__).resolve().parents[1]
# The tiny world's chain at a few minutes on one core (as in test_workflow.py).
SMALL_RUN = ["template_vertices=1500", "fit_iterations=5,5,20,10", "ppca_components=1", "ppca_offset_components=1",
             "ppca_iterations=2"]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--wheel-dir", str(out), str(REPO)],
                   check=True, capture_output=True, text=True)
    (path,) = out.glob("scanfit-*.whl")
    return path


def test_the_wheel_holds_only_the_scanfit_package(wheel: Path):
    names = zipfile.ZipFile(wheel).namelist()
    top = {name.split("/")[0] for name in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"scanfit"}
    for data in ("scanfit/workflows/Snakefile", "scanfit/workflows/profiles/local/config.yaml",
                 "scanfit/workflows/profiles/slurm/config.yaml", "scanfit/workflows/slurm/local-cluster.sh",
                 "scanfit/stages/cli.py"):
        assert data in names


def test_scanfit_run_from_a_wheel_in_a_fresh_venv_outside_the_checkout(wheel: Path, tmp_path: Path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    install = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", str(wheel)],
                             capture_output=True, text=True)
    assert install.returncode == 0, install.stderr[-3000:]
    world = tmp_path / "data" / "tiny"
    build_world(world, get_preset("tiny"), seed=1, progress=False)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    # Only the venv's own bin on PATH and no PYTHONPATH: nothing of the checkout can leak in.
    env = {key: value for key, value in os.environ.items() if key not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}/usr/bin:/bin"
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import scanfit; print(scanfit.__file__)"],
                           cwd=elsewhere, env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert Path(where).is_relative_to(venv)
    out = tmp_path / "work"
    config = [arg for item in SMALL_RUN for arg in ("--config", item)]
    run = subprocess.run(["scanfit", "run", str(world / "project.yaml"), "--out", str(out), *config], cwd=elsewhere, env=env, capture_output=True, text=True,
                         timeout=1800)
    assert run.returncode == 0, (run.stdout[-3000:], run.stderr[-3000:])
    assert str(venv) in run.stdout.splitlines()[0]  # the Snakefile is the installed package's
    assert (out / "model.h5").is_file() and (out / "report.html").is_file()
    assert "headline figures:" in run.stdout
