"""The installed ``scanfit`` console script: help, version, one-line errors."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from scanfit import __version__
from scanfit.stages.cli import main

SCRIPT = Path(sys.executable).with_name("scanfit")


@pytest.mark.skipif(not SCRIPT.exists(), reason="scanfit is not installed in this interpreter's environment")
def test_console_script_help_and_version():
    help_text = subprocess.run([SCRIPT, "--help"], capture_output=True, text=True, check=True).stdout
    for command in ("assets", "check", "schemas", "template"):
        assert f"  {command} " in help_text
    version = subprocess.run([SCRIPT, "--version"], capture_output=True, text=True, check=True).stdout
    assert __version__ in version


@pytest.mark.skipif(not SCRIPT.exists(), reason="scanfit is not installed in this interpreter's environment")
def test_error_is_one_line_with_exit_code(tmp_path: Path):
    result = subprocess.run([SCRIPT, "template", "info", str(tmp_path / "nothing.h5")],
                            capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.strip() == f"scanfit: error: {tmp_path / 'nothing.h5'}: no such template artifact"


@pytest.mark.parametrize("stage, extra, message", [
    ("fit", ["--subject", "nobody", "--out", "c.h5"], "no subject 'nobody'"),
    ("ppca", ["--holdout-subject", "s00", "--out", "m.h5"], "no subject left to train on"),
])
def test_learning_stages_take_the_project_folder_or_its_config(tiny_project: Path, stage: str,
                                                               extra: list[str], message: str):
    inputs = ["--template", "t.h5", "--weights", "w.h5", "--skeletons", "s.h5", "--matched", "matched"]
    for project in (tiny_project.parent, tiny_project):
        result = CliRunner().invoke(main, [stage, str(project), *inputs, *extra])
        assert result.exit_code == 2, result.output
        assert f"scanfit: error: {project}: {message}" in result.output
