"""What the resumable stages (fit, ppca) share while they run: signals, log, checkpoint timing.

A batch scheduler sends SIGTERM before it kills a job, and a user presses Ctrl-C; either is
noted (not raised) so that the stage can finish its current step, write a checkpoint and exit
with :data:`INTERRUPTED`. Messages go to the terminal and are appended to ``<out>.log``.
"""
from __future__ import annotations

import signal
import time
from pathlib import Path
from typing import Callable

INTERRUPTED = 75  # exit status after a signal: checkpoint written, rerun to continue (EX_TEMPFAIL)


class LongRun:
    """Context manager: SIGTERM/SIGINT noted in :attr:`stopped_by`, :meth:`say` to terminal and
    log, :meth:`checkpoint_due` every ``checkpoint_every`` seconds (0: always)."""

    def __init__(self, out: str | Path, echo: Callable[[str], None] = print, checkpoint_every: float = 60.0):
        self.log_path = Path(out).with_name(Path(out).name + ".log")
        self.echo = echo
        self.checkpoint_every = checkpoint_every
        self.stopped_by: int | None = None
        self._last_checkpoint = time.monotonic()

    def __enter__(self) -> "LongRun":
        self._previous = {s: signal.signal(s, self._note) for s in (signal.SIGTERM, signal.SIGINT)}
        self._log = open(self.log_path, "a")
        return self

    def __exit__(self, *exc) -> None:
        self._log.close()
        for s, handler in self._previous.items():
            signal.signal(s, handler)

    def _note(self, signum, _frame) -> None:
        self.stopped_by = signum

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
