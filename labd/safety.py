"""In-loop safety (docs/loop.md): checks that latch a fault and put 0 on every input in the same tick.

The loop calls, every tick: :meth:`SafetyMonitor.check_sample` on the raw sample (stale, out of
sequence, backend fault flags), :meth:`SafetyMonitor.check_state` on the measured/estimated state
(one :class:`AxisGuard` per limited axis — for the cart the soft travel limit including the braking
distance v²/2a and the pendulum angle limit in balancing runs — and non-finite values), then
:meth:`SafetyMonitor.limit` on the commands (non-finite, clamp to ±max, slew limit, per input). The
first fault latches; from then on every command is 0 until a reset. Fault codes are the ``fault`` field
of the tick record.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from hw.base import StatusFlags
from labd.config.run import SafetyConfig
from rigs.base import RigModel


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
    AXIS_LIMIT = 15  # an axis beyond its configured limit (rigs other than the carts)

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


@dataclass(frozen=True)
class AxisGuard:
    """A limit on one axis: |q| (plus the braking distance v|v|/2a when ``braking_decel`` is set)."""

    index: int  # the axis's position in q
    limit: float  # axis units
    code: FaultCode
    describe: Callable[[float, float, float, float, float], str]  # (q, q̇, stop, limit, t_s) → message
    braking_decel: float | None = None


def travel_message(x_m: float, dx_mps: float, stop_m: float, limit_m: float, t_s: float) -> str:
    return (
        f"travel limit: cart at {x_m:+.4f} m moving {dx_mps:+.3f} m/s would stop at "
        f"{stop_m:+.4f} m, beyond ±{limit_m:g} m"
    )


def pendulum_message(theta: float, dtheta: float, stop: float, limit: float, t_s: float) -> str:
    hint = " at the start of the run: raise the pendulum upright before starting" if t_s == 0 else ""
    return f"pendulum limit: θ = {theta:+.4f} rad beyond ±{limit:g} rad{hint}"


def axis_message(name: str, unit: str) -> Callable[[float, float, float, float, float], str]:
    def describe(q: float, dq: float, stop: float, limit: float, t_s: float) -> str:
        return f"{name} limit: {name} = {q:+.4f} {unit} beyond ±{limit:g} {unit}"

    return describe


_BAD_STATUS = int(StatusFlags.FAULT | StatusFlags.WATCHDOG)
_STALE = int(StatusFlags.STALE)


class SafetyMonitor:
    """Per-run safety state. Cheap per tick: plain float arithmetic, no allocation unless a fault latches."""

    def __init__(
        self,
        cfg: SafetyConfig,
        *,
        period_s: float,
        guards: Sequence[AxisGuard],
        n_axes: int,
        n_inputs: int = 1,
    ) -> None:
        self.max_volts = cfg.max_volts
        self.max_step_volts = cfg.slew_v_per_s * period_s
        self.guards = tuple(guards)
        self.n_axes = n_axes
        self.n_inputs = n_inputs
        self.prev = [0.0] * n_inputs
        self.stale_allowed = cfg.stale_samples_allowed
        self.max_gap = cfg.max_sample_gap
        self.fault: Fault | None = None
        self.code = 0  # int copy of fault.code for the hot path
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

    def check_state(self, q: Sequence[float], dq: Sequence[float], t_s: float) -> int:
        """Each axis guard, and non-finite positions or rates."""
        for i in range(self.n_axes):
            if not (math.isfinite(q[i]) and math.isfinite(dq[i])):
                return self.latch(
                    FaultCode.NON_FINITE, t_s, f"non-finite state q = {list(q)!r}, q̇ = {list(dq)!r}"
                )
        for g in self.guards:
            pos = q[g.index]
            stop = pos
            if g.braking_decel is not None:
                # where the axis stops if it brakes now at braking_decel: q + v|v| / 2a
                v = dq[g.index]
                stop = pos + v * abs(v) / (2.0 * g.braking_decel)
            if abs(stop) > g.limit:
                return self.latch(g.code, t_s, g.describe(pos, dq[g.index], stop, g.limit, t_s))
        return self.code

    def zero(self) -> list[float]:
        """0 on every input at once (an abort, the end of a stop ramp): no slew limit on the way to 0."""
        self.saturated = 0
        prev = self.prev
        for j in range(self.n_inputs):
            prev[j] = 0.0
        return [0.0] * self.n_inputs

    def limit(self, commands: Sequence[float], t_s: float) -> list[float]:
        """The commands to write: 0 when faulted, else each clamped to ±max and slew-limited.

        Sets :attr:`saturated` to 1 when the clamp or the slew limit changed a command.
        """
        if self.code:
            return self.zero()
        out = [0.0] * self.n_inputs
        saturated = 0
        prev = self.prev
        vmax, step = self.max_volts, self.max_step_volts
        for j in range(self.n_inputs):
            cmd = commands[j]
            if not math.isfinite(cmd):
                self.latch(FaultCode.NON_FINITE, t_s, f"non-finite command {cmd!r} on input {j + 1}")
                return self.zero()
            v = cmd
            if v > vmax:
                v = vmax
            elif v < -vmax:
                v = -vmax
            p = prev[j]
            if v > p + step:
                v = p + step
            elif v < p - step:
                v = p - step
            if v != cmd:
                saturated = 1
            prev[j] = v
            out[j] = v
        self.saturated = saturated
        return out


def guards_for(
    rig: RigModel, cfg: SafetyConfig, *, balancing: bool, travel_checked: bool = True
) -> list[AxisGuard]:
    """The rig's axis limits as guards (``travel_checked`` False drops travel limits: on-blocks runs)."""
    out: list[AxisGuard] = []
    for lim in rig.safety_limits(cfg, balancing):
        i = rig.axis_index(lim.axis)
        if lim.kind == "travel":
            if travel_checked:
                out.append(AxisGuard(i, lim.limit, FaultCode.TRAVEL_LIMIT, travel_message, lim.braking_decel))
        elif lim.kind == "pendulum":
            out.append(AxisGuard(i, lim.limit, FaultCode.PENDULUM_LIMIT, pendulum_message))
        else:
            ax = rig.axes[i]
            out.append(AxisGuard(i, lim.limit, FaultCode.AXIS_LIMIT, axis_message(ax.name, ax.unit)))
    return out
