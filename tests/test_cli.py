"""The installed ``scanfit`` console script: help, version, one-line errors."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from scanfit import __version__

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
