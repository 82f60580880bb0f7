"""Independent jobs of a world build in spawned worker processes, with progress ticks.

Each job is a function of its own arguments only (a subject draws from its own child of the
seed), so which worker runs it, and in which order, changes nothing it writes. A worker
reports every finished unit of work (a scan) on a queue, so the parent's progress bar moves
per scan rather than per job.
"""
from __future__ import annotations

import multiprocessing
import os
import queue
import resource
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor

_TICKS: multiprocessing.Queue | None = None


def available_cores() -> int:
    """The processors this process may run on (its affinity mask, e.g. a Slurm allocation's)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def cpu_seconds() -> float:
    """Processor seconds (user and system) of this process and of its finished worker processes."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def tick() -> None:
    """In a worker: report one finished unit of work to the parent (no-op outside a pool)."""
    if _TICKS is not None:
        _TICKS.put(1)


def _start(ticks: multiprocessing.Queue, setup: Callable[..., None], setup_args: tuple) -> None:
    global _TICKS
    _TICKS = ticks
    setup(*setup_args)


def run_jobs(function: Callable, jobs: Sequence[tuple], workers: int, setup: Callable[..., None],
             setup_args: tuple, on_tick: Callable[[], None]) -> list:
    """``[function(*job) for job in jobs]``, computed by ``workers`` spawned processes that
    each ran ``setup(*setup_args)`` first; ``on_tick()`` in this process for every
    :func:`tick` a job makes. Jobs start in the order given (put the longest first); the first
    job to fail raises here once the pool has stopped."""
    context = multiprocessing.get_context("spawn")
    ticks = context.Queue()
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_start,
                             initargs=(ticks, setup, setup_args)) as pool:
        futures = [pool.submit(function, *job) for job in jobs]
        while not all(f.done() for f in futures):
            _drain(ticks, on_tick, timeout=0.2)
            _raise_first_failure(futures)
        _drain(ticks, on_tick, timeout=0.0)
    return [f.result() for f in futures]


def _drain(ticks: multiprocessing.Queue, on_tick: Callable[[], None], timeout: float) -> None:
    try:
        ticks.get(timeout=timeout) if timeout else ticks.get_nowait()
        on_tick()
        while True:
            ticks.get_nowait()
            on_tick()
    except queue.Empty:
        pass


def _raise_first_failure(futures: list[Future]) -> None:
    for future in futures:
        if future.done() and future.exception() is not None:
            for other in futures:
                other.cancel()
            raise future.exception()
