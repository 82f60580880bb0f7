"""The perf section's job runner: each job alone in a fresh child, its own peak memory."""
from __future__ import annotations

import os

import numpy as np

from scanfit.bench.perf import in_child
from scanfit.bench.processes import own_peak_rss_gb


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
