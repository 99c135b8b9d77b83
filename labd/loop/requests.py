"""The owner's requests (e-stop, abort, a failed log writer, stop), served when it sets the attention
word, and the verdict they leave: how the run ended and why."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from labd.loop.control import Ctl
from labd.loop.signals import LoopSignals
from labd.loop.stopramp import StopRamp
from labd.runs import RunState
from labd.safety import FaultCode, SafetyMonitor


@dataclass
class Verdict:
    """How the ticks ended: the run's state and the reason given for it."""

    state: RunState = RunState.DONE
    reason: str = "completed"

    def fault(self, code: int) -> None:
        self.state = RunState.ABORTED if code == FaultCode.ESTOP else RunState.FAILED
        self.reason = FaultCode(code).label


class OwnerRequests:
    """The request words of :class:`~labd.loop.control.LoopControl`; the loop reads them only on a tick
    whose attention word is set (one load when there are none)."""

    def __init__(
        self, words: Any, safety: SafetyMonitor, signals: LoopSignals, ramp: StopRamp, verdict: Verdict
    ) -> None:
        self.words = words
        self.safety = safety
        self.signals = signals
        self.ramp = ramp
        self.verdict = verdict

    def serve(self, t_s: float, code: int, applied: Sequence[float]) -> int:
        """Act on the requests set; returns the tick's fault code (an e-stop latches first)."""
        words, safety, verdict = self.words, self.safety, self.verdict
        if words[Ctl.ESTOP]:
            code = safety.latch(FaultCode.ESTOP, t_s, "e-stop")
        if words[Ctl.ABORT] and not code:
            name = self.signals.signal_name
            verdict.reason = f"signal {name}" if name else "abort"
            verdict.state = RunState.ABORTED
            self.ramp.abort()
        if words[Ctl.LOG_FAULT] and not code:
            code = safety.latch(FaultCode.LOG, t_s, "the log writer failed")
        if words[Ctl.STOP] and not self.ramp.active:
            self.ramp.start(applied)
            verdict.reason = "stop requested"
            verdict.state = RunState.ABORTED
        return code

    def estop_done(self) -> None:
        """The tick that latched a fault wrote 0 V: an e-stop's is stamped (``ESTOP_DONE_NS``), once."""
        words = self.words
        if words[Ctl.ESTOP] and not words[Ctl.ESTOP_DONE_NS]:
            words[Ctl.ESTOP_DONE_NS] = float(time.monotonic_ns())
