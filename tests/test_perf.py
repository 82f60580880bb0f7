"""The perf section's job runner: each job alone in a fresh child, its own peak memory."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from scanfit.bench import perf
from scanfit.bench.perf import in_child, perf_section, world_build_figures
from scanfit.bench.pose import pose_section
from scanfit.bench.processes import own_peak_rss_gb
from scanfit.bench.suite import World


def _job(megabytes: int) -> dict:
    block = np.ones(megabytes * 2 ** 20 // 8)          # touched, so resident
    return {"sum": float(block.sum()), "threads": os.environ.get("OPENBLAS_NUM_THREADS"),
            "peak_rss_gb": own_peak_rss_gb()}


def test_a_child_job_reports_its_own_peak_memory_with_one_blas_thread():
    """Two jobs, one holding 300 MiB: each reports its own process's peak, not the parent's
    size at the fork (which ru_maxrss would carry: a 600 MiB block held here while they run)."""
    held = np.ones(600 * 2 ** 20 // 8)
    small, large = in_child(_job, 1), in_child(_job, 300)
    assert large["sum"] == 300 * 2 ** 20 / 8 and small["threads"] == "1"
    # Each child's own peak: the large one holds its 300 MiB block, the small one does not.
    assert large["peak_rss_gb"] > 300 / 1024 and small["peak_rss_gb"] < large["peak_rss_gb"]
    assert small["peak_rss_gb"] < held.nbytes / 2 ** 30 and float(held[-1]) == 1.0


def test_the_paper_worlds_build_figures_come_from_its_summary(monkeypatch):
    summary = {"preset": "paper", "n_scans": 237, "build_seconds": 480.0, "build_cpu_seconds": 900.0,
               "build_jobs": 2, "build_load_average": [2.0, 2.1, 1.9], "reused": False}
    # perf.paper runs the whole workflow on the world: stood in for here.
    monkeypatch.setattr(perf, "paper_run_figures", lambda world: {"run_minutes": 30.0, "world": str(world.folder)})
    figures = perf_section(World(Path("unused"), summary))
    assert figures.pop("paper") == {"run_minutes": 30.0, "world": "unused"}
    assert figures == {"world_build_paper_minutes": 8.0, "world_build_paper_seconds_per_scan": 480.0 / 237,
                       "world_build_paper_reused": False, "world_build_paper_cpu_minutes": 15.0,
                       "world_build_paper_jobs": 2, "world_build_paper_load_average": [2.0, 2.1, 1.9]}
    # A world built before the build recorded its processor time and load: the wall figures only.
    older = {k: v for k, v in summary.items() if k in ("preset", "n_scans", "build_seconds", "reused")}
    assert set(world_build_figures(older)) == {"world_build_paper_minutes", "world_build_paper_seconds_per_scan",
                                               "world_build_paper_reused"}


def test_the_pose_section_measured_in_its_child_skips_without_inputs(tmp_path):
    report = pose_section(World(tmp_path, {}))
    assert report["skipped"].startswith("missing inputs: ") and str(tmp_path / "work" / "bench" / "template.h5") in report["skipped"]
