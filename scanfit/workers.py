"""Independent jobs in spawned worker processes, with progress ticks.

Used where the work splits into jobs that depend on their own arguments and on a context every
worker receives once (:func:`run_jobs`'s ``setup``): a world build's subjects (each draws from
its own child of the seed) and the PPCA's per-subject latent fits. Which worker runs a job, and
in which order, changes nothing it returns. A worker reports every finished unit of work (a
scan) on a queue, so the parent's progress bar moves per unit rather than per job.
"""
from __future__ import annotations

import contextlib
import multiprocessing
import os
import resource
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait

_TICKS: multiprocessing.SimpleQueue | None = None
BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def single_thread_pool(workers: int, initializer: Callable[..., None] | None = None,
                       initargs: tuple = ()) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``workers`` spawned processes, each with one BLAS thread.

    Spawned children read the BLAS thread count when they start, so it is set in this process's
    environment for the pool's lifetime and restored after. Why: the workers are the
    parallelism; a BLAS thread pool in each would oversubscribe the cores. Snakemake sets
    ``OPENBLAS_NUM_THREADS`` to a rule's threads, so a two-thread rule's two workers otherwise run
    two BLAS threads each on two cores (the ppca stage on the paper corpus: 46 CPU minutes
    instead of 8)."""
    saved = {v: os.environ.get(v) for v in BLAS_THREADS}
    os.environ.update({v: "1" for v in BLAS_THREADS})
    try:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=initializer,
                                 initargs=initargs) as pool:
            yield pool
    finally:
        for v, value in saved.items():
            if value is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = value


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


def _start(ticks: multiprocessing.SimpleQueue, setup: Callable[..., None], setup_args: tuple) -> None:
    global _TICKS
    _TICKS = ticks
    setup(*setup_args)


def run_jobs(function: Callable, jobs: Sequence[tuple], workers: int, setup: Callable[..., None],
             setup_args: tuple, on_tick: Callable[[], None]) -> list:
    """``[function(*job) for job in jobs]``, computed by ``workers`` spawned processes (one
    BLAS thread each, :func:`single_thread_pool`) that each ran ``setup(*setup_args)`` first;
    ``on_tick()`` in this process for every :func:`tick` a job makes. Jobs start in the order
    given (put the longest first); the first job to fail raises here once the pool has stopped.

    The ticks travel on a :class:`multiprocessing.SimpleQueue`, whose ``put`` writes to the pipe
    at once: a job's ticks are there before its result, so none is missed at the end (a
    ``Queue`` writes from a feeder thread, and its last ticks could arrive after the result)."""
    ticks = multiprocessing.get_context("spawn").SimpleQueue()
    with single_thread_pool(workers, _start, (ticks, setup, setup_args)) as pool:
        futures = [pool.submit(function, *job) for job in jobs]
        pending = set(futures)
        while pending:
            pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED).not_done
            _drain(ticks, on_tick)
            _raise_first_failure(futures)
    return [f.result() for f in futures]


def _drain(ticks: multiprocessing.SimpleQueue, on_tick: Callable[[], None]) -> None:
    while not ticks.empty():
        ticks.get()
        on_tick()


def _raise_first_failure(futures: list[Future]) -> None:
    for future in futures:
        if future.done() and future.exception() is not None:
            for other in futures:
                other.cancel()
            raise future.exception()
