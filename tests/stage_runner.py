"""The resumability tests' harness: a stage's ``run_job`` in a subprocess on the synthetic
template, stopped by a signal once it has written its first checkpoint."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import fit_synthetic as fs

from scanfit.io.artifacts import template_datasets, write_artifact


def write_script(folder: Path, name: str, text: str) -> Path:
    """Write the synthetic template and ``text`` (formatted with ``tests`` and ``template``,
    the paths the script imports from and loads) as ``folder/name``; returns the script."""
    bundle = fs.template_bundle()
    template = folder / "template.h5"
    write_artifact(template, "template", template_datasets(bundle), template_hash=bundle.hash)
    path = folder / name
    path.write_text(text.format(tests=str(Path(__file__).parent), template=str(template)))
    return path


def start(script: Path, out: Path, *args: str) -> subprocess.Popen:
    """Run ``script out args...`` single-threaded, so reruns repeat the same floating-point sums."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, str(script), str(out), *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop_after_first_checkpoint(script: Path, out: Path, signum: int = signal.SIGTERM,
                                timeout: float = 900.0) -> tuple[int, str, str]:
    """Start the script, send ``signum`` once ``out`` exists (its first checkpoint, written
    atomically), and return its exit status, stdout and stderr."""
    proc = start(script, out)
    deadline = time.monotonic() + timeout
    while not out.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signum)
    stdout, stderr = proc.communicate(timeout=timeout)
    return proc.returncode, stdout, stderr
