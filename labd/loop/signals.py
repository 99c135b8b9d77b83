"""Signals in the loop's process: SIGTERM/SIGINT abort the run, SIGUSR1 wakes a sleeping loop (e-stop)."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

from labd.loop.control import Ctl, LoopControl


class _Wake(BaseException):
    """Raised by the signal handler only inside the loop's sleep, to start the next tick at once."""


class LoopSignals:
    """SIGTERM/SIGINT abort the run (0 V on the next tick); SIGUSR1 wakes a sleeping loop (e-stop).

    Handlers only set flags — and raise :class:`_Wake` when the loop is inside its sleep, so an
    e-stop does not wait for the rest of the period.
    """

    def __init__(self, control: LoopControl) -> None:
        self.control = control
        self.sleeping = False
        self.signal_name: str | None = None
        self.terminate = False  # SIGTERM: the process is asked to exit once the run has stopped
        self.on_idle_estop: Callable[[], None] | None = None
        self._saved: dict[int, Any] = {}

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if signum != signal.SIGUSR1:
            self.signal_name = signal.Signals(signum).name
            self.terminate = self.terminate or signum == signal.SIGTERM
            self.control.request(Ctl.ABORT)
        elif self.on_idle_estop is not None:
            self.on_idle_estop()
        if self.sleeping:
            self.sleeping = False
            raise _Wake

    @contextmanager
    def installed(self) -> Iterator[LoopSignals]:
        import threading

        if threading.current_thread() is not threading.main_thread():
            yield self  # signals can only be handled on the main thread; flags still work
            return
        for signum in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1):
            self._saved[signum] = signal.signal(signum, self._handler)
        try:
            yield self
        finally:
            for saved, handler in self._saved.items():
                signal.signal(saved, handler)
            self._saved.clear()
