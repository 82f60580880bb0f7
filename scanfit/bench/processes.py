"""Worker processes for bench sections: spawned, with one BLAS thread each.

Spawned children read the BLAS thread count when they start, so it is set in this process's
environment for the pool's lifetime and restored after: independent jobs (cross-validation
folds, a match measured alone) then share the machine's cores without oversubscribing them.
"""
from __future__ import annotations

import contextlib
import multiprocessing
import os
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def own_peak_rss_gb() -> float:
    """This process's peak resident memory (GiB) since it started its program: VmHWM, the high
    water mark of its own address space. getrusage's ru_maxrss is not it in a spawned child:
    Linux keeps the maximum across exec, so it starts at the parent's size at the fork."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 2 ** 20
    raise OSError("/proc/self/status has no VmHWM line")


@contextlib.contextmanager
def single_thread_pool(workers: int) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``workers`` spawned processes, each with one BLAS thread."""
    saved = {v: os.environ.get(v) for v in BLAS_THREADS}
    os.environ.update({v: "1" for v in BLAS_THREADS})
    try:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            yield pool
    finally:
        for v, value in saved.items():
            if value is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = value
