"""The peak memory of a bench section's worker process (the workers themselves are
:func:`scanfit.workers.single_thread_pool`'s: spawned, one BLAS thread each)."""
from __future__ import annotations

from pathlib import Path


def own_peak_rss_gb() -> float:
    """This process's peak resident memory (GiB) since it started its program: VmHWM, the high
    water mark of its own address space. getrusage's ru_maxrss is not it in a spawned child:
    Linux keeps the maximum across exec, so it starts at the parent's size at the fork."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 2 ** 20
    raise OSError("/proc/self/status has no VmHWM line")
