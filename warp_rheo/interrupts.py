"""SIGINT and SIGTERM during a run: finish the chunk of steps in flight, write what was computed, then stop.

:class:`Interrupts` installs handlers for both signals (main thread only; elsewhere it does nothing). Before
:meth:`Interrupts.defer` a signal raises :class:`RunInterrupted` at once (nothing has been computed yet: a
compile is not worth waiting for); after it, the first signal only records itself, the run loop sees
:attr:`Interrupts.signum` at its next chunk boundary, writes its results and raises ``RunInterrupted``; a second
signal raises at once. ``RunInterrupted`` is a ``KeyboardInterrupt``: code that catches that keeps working;
its :attr:`~RunInterrupted.exit_code` is ``128 + signal`` (130 for SIGINT, 143 for SIGTERM).
"""

from __future__ import annotations

import signal
import threading

__all__ = ["RunInterrupted", "Interrupts"]


class RunInterrupted(KeyboardInterrupt):
    """A run stopped by SIGINT or SIGTERM; ``str()`` is the one line to print, ``exit_code`` 128 + signal."""

    def __init__(self, signum: int, message: str = "", summary: dict | None = None):
        super().__init__(message or f"interrupted by {signal.Signals(signum).name}")
        self.signum = int(signum)
        self.summary = summary

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else self.signal_name


class Interrupts:
    """A context manager that turns SIGINT and SIGTERM into :class:`RunInterrupted`, deferred once asked."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None
        self.deferred = False
        self._old: dict = {}

    def _handler(self, signum, frame):
        if self.deferred and self.signum is None:
            self.signum = signum
            return
        self.signum = self.signum or signum
        raise RunInterrupted(signum)

    def defer(self, on: bool = True) -> None:
        """From now on the first signal waits for :meth:`pending` to be looked at."""
        self.deferred = on

    @property
    def pending(self) -> bool:
        return self.signum is not None

    def __enter__(self) -> Interrupts:
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                try:
                    self._old[s] = signal.signal(s, self._handler)
                except (ValueError, OSError):  # pragma: no cover - not allowed here
                    pass
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        restored = dict(self._old)
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old.clear()
        if (isinstance(exc, RunInterrupted) and exc.signum == signal.SIGTERM
                and restored.get(signal.SIGTERM) == signal.SIG_DFL):
            # SIGTERM's own disposition here was to end the process: now that the results are written, end it
            # the same way, so the parent sees "terminated by SIGTERM" (exit status 143) as it would have
            import os
            import sys

            for stream in (sys.stdout, sys.stderr):
                try:
                    stream.flush()
                except Exception:  # pragma: no cover
                    pass
            os.kill(os.getpid(), signal.SIGTERM)
