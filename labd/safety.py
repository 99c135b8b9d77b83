"""In-loop safety (docs/loop.md): checks that latch a fault and put 0 V on the amplifier in the same tick.

The loop calls, every tick: :meth:`SafetyMonitor.check_sample` on the raw sample (stale, out of
sequence, backend fault flags), :meth:`SafetyMonitor.check_state` on the measured/estimated state
(soft travel limit including the braking distance v²/2a, pendulum angle limit in balancing runs,
non-finite values), then :meth:`SafetyMonitor.limit` on the command (non-finite, clamp to ±max_volts,
slew limit). The first fault latches; from then on the command is 0 V until a reset. Fault codes are
the ``fault`` field of the tick record.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from hw.base import StatusFlags
from labd.config.run import SafetyConfig


class FaultCode(enum.IntEnum):
    """The ``fault`` field of a tick record; 0 = none. Values are stable: they are in logs."""

    NONE = 0
    ESTOP = 1  # e-stop requested
    TRAVEL_LIMIT = 2  # cart (plus braking distance) beyond the soft travel limit
    PENDULUM_LIMIT = 3  # pendulum beyond its angle limit in a balancing run
    NON_FINITE = 4  # a non-finite measurement, estimate or command
    CONTROLLER = 5  # the control law raised ControllerFault (singularity, runaway)
    STALE_SAMPLE = 6  # the sample repeats an old one
    SEQUENCE = 7  # sample sequence number went back or skipped
    OVERRUN = 8  # too many consecutive late ticks (overrun_policy = "fault")
    BACKEND_STATUS = 9  # the backend / DAQ reported a fault or its watchdog fired
    HARDWARE = 10  # the backend raised while reading or writing
    LOG = 11  # the log hand-off or the writer failed (full disk, writer died)
    INTERNAL = 12  # an unexpected exception inside the loop
    LOOP_DIED = 13  # the loop process died (set by its owner)
    OWNER_DIED = 14  # the process that owns the loop process died mid-run

    @property
    def label(self) -> str:
        return self.name.lower()


@dataclass(frozen=True)
class Fault:
    """One latched fault: its code, when (s since the run started) and why."""

    code: FaultCode
    t_s: float
    message: str

    def as_dict(self) -> dict[str, object]:
        return {"code": int(self.code), "name": self.code.label, "t_s": self.t_s, "message": self.message}


_BAD_STATUS = int(StatusFlags.FAULT | StatusFlags.WATCHDOG)
_STALE = int(StatusFlags.STALE)


class SafetyMonitor:
    """Per-run safety state. Cheap per tick: plain float arithmetic, no allocation unless a fault latches."""

    def __init__(
        self,
        cfg: SafetyConfig,
        *,
        period_s: float,
        balancing: bool,
        travel_checked: bool = True,
    ) -> None:
        self.max_volts = cfg.max_volts
        self.max_step_volts = cfg.slew_v_per_s * period_s
        self.travel_limit_m = cfg.travel_limit_m
        self.two_decel = 2.0 * cfg.braking_decel_mps2
        self.pendulum_limit_rad = cfg.pendulum_limit_rad if balancing else math.inf
        self.travel_checked = travel_checked
        self.stale_allowed = cfg.stale_samples_allowed
        self.max_gap = cfg.max_sample_gap
        self.fault: Fault | None = None
        self.code = 0  # int copy of fault.code for the hot path
        self.prev_volts = 0.0
        self.saturated = 0
        self._last_seq: int | None = None
        self._last_t_ns: int | None = None
        self._stale_run = 0

    # --- latching --------------------------------------------------------------------------------
    def latch(self, code: FaultCode, t_s: float, message: str) -> int:
        """Latch ``code`` unless a fault is already latched; returns the latched code."""
        if self.fault is None:
            self.fault = Fault(code, t_s, message)
            self.code = int(code)
        return self.code

    # --- the checks ------------------------------------------------------------------------------
    def check_sample(self, seq: int, t_ns: int, status: int, t_s: float) -> int:
        """Stale or out-of-sequence samples and backend fault flags."""
        last_seq = self._last_seq
        stale = bool(status & _STALE) or (last_seq is not None and seq == last_seq)
        if stale:
            self._stale_run += 1
            if self._stale_run > self.stale_allowed:
                return self.latch(
                    FaultCode.STALE_SAMPLE,
                    t_s,
                    f"stale sample: seq {seq} repeats old data ({self._stale_run} in a row, "
                    f"{self.stale_allowed} allowed)",
                )
        else:
            self._stale_run = 0
            if last_seq is not None and (seq < last_seq or seq > last_seq + 1 + self.max_gap):
                return self.latch(
                    FaultCode.SEQUENCE,
                    t_s,
                    f"out-of-sequence sample: seq {seq} after {last_seq} (max gap {self.max_gap})",
                )
            if self._last_t_ns is not None and t_ns <= self._last_t_ns:
                return self.latch(
                    FaultCode.STALE_SAMPLE, t_s, f"sample time {t_ns} ns does not advance ({self._last_t_ns})"
                )
        self._last_seq = seq
        self._last_t_ns = t_ns
        if status & _BAD_STATUS:
            flags = StatusFlags(status & _BAD_STATUS)
            return self.latch(FaultCode.BACKEND_STATUS, t_s, f"backend reported {flags!r}")
        return self.code

    def check_state(self, x_m: float, dx_mps: float, theta_rad: float, t_s: float) -> int:
        """Soft travel limit with braking distance, pendulum angle limit, non-finite state."""
        if not (math.isfinite(x_m) and math.isfinite(dx_mps) and math.isfinite(theta_rad)):
            return self.latch(
                FaultCode.NON_FINITE,
                t_s,
                f"non-finite state x={x_m!r} m, ẋ={dx_mps!r} m/s, θ={theta_rad!r} rad",
            )
        if self.travel_checked:
            # where the cart stops if it brakes now at braking_decel: x + v|v| / 2a
            stop_m = x_m + dx_mps * abs(dx_mps) / self.two_decel
            if abs(stop_m) > self.travel_limit_m:
                return self.latch(
                    FaultCode.TRAVEL_LIMIT,
                    t_s,
                    f"travel limit: cart at {x_m:+.4f} m moving {dx_mps:+.3f} m/s would stop at "
                    f"{stop_m:+.4f} m, beyond ±{self.travel_limit_m:g} m",
                )
        if abs(theta_rad) > self.pendulum_limit_rad:
            hint = " at the start of the run: raise the pendulum upright before starting" if t_s == 0 else ""
            return self.latch(
                FaultCode.PENDULUM_LIMIT,
                t_s,
                f"pendulum limit: θ = {theta_rad:+.4f} rad beyond ±{self.pendulum_limit_rad:g} rad{hint}",
            )
        return self.code

    def zero(self) -> float:
        """0 V at once (an abort, the end of a stop ramp): no slew limit on the way to 0 V."""
        self.saturated = 0
        self.prev_volts = 0.0
        return 0.0

    def limit(self, volts_cmd: float, t_s: float) -> float:
        """The command to write: 0 V when faulted, else clamped to ±max_volts and slew-limited.

        Sets :attr:`saturated` to 1 when the clamp or the slew limit changed the command.
        """
        if self.code:
            self.saturated = 0
            self.prev_volts = 0.0
            return 0.0
        if not math.isfinite(volts_cmd):
            self.latch(FaultCode.NON_FINITE, t_s, f"non-finite command {volts_cmd!r} V")
            self.saturated = 0
            self.prev_volts = 0.0
            return 0.0
        v = volts_cmd
        if v > self.max_volts:
            v = self.max_volts
        elif v < -self.max_volts:
            v = -self.max_volts
        prev = self.prev_volts
        step = self.max_step_volts
        if v > prev + step:
            v = prev + step
        elif v < prev - step:
            v = prev - step
        self.saturated = 1 if v != volts_cmd else 0
        self.prev_volts = v
        return v
