"""The perf section's job runner: each job alone in a fresh child, its own peak memory."""
from __future__ import annotations

import os
import resource

import numpy as np

from scanfit.bench.perf import in_child


def _job(megabytes: int) -> dict:
    block = np.ones(megabytes * 2 ** 20 // 8)          # touched, so resident
    return {"sum": float(block.sum()), "threads": os.environ.get("OPENBLAS_NUM_THREADS"),
            "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20}


def test_a_child_job_reports_its_own_peak_memory_with_one_blas_thread():
    """Two jobs, one holding 300 MiB: each reports its own process's peak."""
    small, large = in_child(_job, 1), in_child(_job, 300)
    assert large["sum"] == 300 * 2 ** 20 / 8 and small["threads"] == "1"
    # Each child's own peak: the large one holds its 300 MiB block, the small one does not.
    assert large["peak_rss_gb"] > 300 / 1024 and small["peak_rss_gb"] < large["peak_rss_gb"]
