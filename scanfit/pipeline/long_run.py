"""What the resumable stages (match, fit, ppca) share while they run: signals, log, checkpoint timing.

A batch scheduler sends SIGTERM before it kills a job, and a user presses Ctrl-C; either is
noted (not raised) so that the stage can finish its current step, write a checkpoint and exit
with :data:`INTERRUPTED`. Messages go to the terminal and are appended to ``<out>.log``.
"""
from __future__ import annotations

import signal
import threading
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Callable, Iterator

INTERRUPTED = 75  # exit status after a signal: checkpoint written, rerun to continue (EX_TEMPFAIL)


@contextmanager
def stop_on_signals() -> Iterator[dict]:
    """Within the block, SIGTERM and SIGINT only record their number in the yielded dict
    (``{"signal": None}`` until one arrives), so work can stop at a clean point. Outside the
    main thread (where handlers cannot be installed) signals keep their usual effect."""
    stop: dict = {"signal": None}
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, _frame):
        stop["signal"] = signum

    previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


class LongRun:
    """Context manager: SIGTERM/SIGINT noted in :attr:`stopped_by`, :meth:`say` to terminal and
    log, :meth:`checkpoint_due` every ``checkpoint_every`` seconds (0: always)."""

    def __init__(self, out: str | Path, echo: Callable[[str], None] = print, checkpoint_every: float = 60.0):
        self.log_path = Path(out).with_name(Path(out).name + ".log")
        self.echo = echo
        self.checkpoint_every = checkpoint_every
        self._stop: dict = {"signal": None}
        self._last_checkpoint = time.monotonic()

    @property
    def stopped_by(self) -> int | None:
        """The number of the signal that arrived within the block, None until one does."""
        return self._stop["signal"]

    def __enter__(self) -> "LongRun":
        self._context = ExitStack()
        self._stop = self._context.enter_context(stop_on_signals())
        self._log = self._context.enter_context(open(self.log_path, "a"))
        return self

    def __exit__(self, *exc) -> None:
        self._context.close()

    def say(self, message: str) -> None:
        self.echo(message)
        self._log.write(message + "\n")
        self._log.flush()

    def checkpoint_due(self) -> bool:
        """True when ``checkpoint_every`` seconds have passed since the last True (or the start)."""
        if time.monotonic() - self._last_checkpoint < self.checkpoint_every:
            return False
        self._last_checkpoint = time.monotonic()
        return True
