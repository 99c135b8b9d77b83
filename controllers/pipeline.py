"""ControlPipeline: sensors → observer → trajectory → law → anti-stiction, one tick at a time, any rig.

The loop (``labd.loop``), replay and the studies all drive the control chain through this one class.
It is pure and deterministic: no clocks, no I/O, no globals; ``record`` is a preallocated list in the
rig's control-block order (:class:`controllers.base.ControlLayout`), overwritten each tick, so the same
inputs give bit-identical records (``labd replay --rerun`` relies on it).

Per tick the loop calls ``observe(counts, prev_applied)`` and then ``control(t_s) -> commands``. The
observer is driven by the previous tick's applied commands minus the previous tick's feed-forward (the
frictionless model must not see the friction compensation: docs/thesis.md); the commands are the
law plus the feed-forward, unclamped (the loop clamps). An observer that estimates a lumped input
disturbance d̂ (controllers.disturbance_observer) has it logged in the record's extra fields and, with
``compensate_disturbance``, subtracted from the command clamped to ± ``disturbance_limit``
(docs/observers.md). Any singularity, non-finite value or runaway raises ControllerFault. Parts are
built by the application from the config (``labd.assembly``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from controllers.antistiction import FrictionFeedForward
from controllers.base import ControlLayout, Controller, Desired
from controllers.design import Design, design_of, use_design
from labd.core.errors import ControllerFault


class Observer(Protocol):
    """A state estimator: measured positions and the model's inputs in, (q̂, q̂̇) out (2n entries)."""

    def reset(self) -> None: ...

    def initialize(self, state: Sequence[float]) -> None: ...

    def step(self, measured: Sequence[float], model_input: Sequence[float]) -> list[float]: ...


class AxesTrajectory(Protocol):
    """The specified axes' desired history: (positions, velocities, accelerations) at time t."""

    description: str

    def sample(self, t_s: float) -> Desired: ...


class ControlPipeline:
    """Observer + trajectory + control law + anti-stiction for one run of one rig."""

    def __init__(
        self,
        *,
        layout: ControlLayout,
        law: Controller,
        observer: Observer,
        trajectory: AxesTrajectory,
        specified: Sequence[int],
        positions: Callable[[Sequence[int]], list[float]],
        n_sensors: int,
        period_s: float,
        feedforward: FrictionFeedForward | None = None,
        use_estimated_positions: bool = False,
        runaway_limit: float = math.inf,
        runaway_ticks: int = 0,
        compensate_disturbance: bool = False,
        disturbance_limit: float = math.inf,
        disturbance_slots: Sequence[int] | None = None,
        start_rates: Sequence[float] | None = None,
    ) -> None:
        self.layout = layout
        self.n, self.m = layout.n, layout.m
        self.law = law
        self.observer = observer
        self.trajectory = trajectory
        self.specified = tuple(specified)
        self.positions = positions
        self.n_sensors = n_sensors
        self.period_s = period_s
        self.feedforward = feedforward
        self.use_estimated_positions = use_estimated_positions
        self.runaway_limit = runaway_limit
        # a command beyond the limit for more than this many consecutive ticks is a runaway
        self.runaway_ticks = runaway_ticks
        self.record: list[float] = [0.0] * layout.size
        # per-tick slices and indices, resolved once (the record's layout is fixed: controllers.base)
        n = layout.n
        self._pos = layout.position
        self._est = layout.estimate
        self._rate = layout.rate_estimate
        self._pos_slice = slice(0, n)
        self._est_slice = slice(n, 3 * n, 2)
        self._rate_slice = slice(n + 1, 3 * n, 2)
        self._q_slice = self._est_slice if use_estimated_positions else self._pos_slice
        lay = layout
        self._spec_slots = tuple(
            (j, lay.desired[i], lay.desired_rate[i], lay.desired_acceleration[i])
            for j, i in enumerate(self.specified)
        )
        self._law_i, self._ff_i, self._cmd_i = lay.law, lay.feedforward, lay.command
        self._sample = trajectory.sample
        self._update = law.update
        # a law that is told the time (a plugin, the supervisor); None for the built-ins' fast path
        self._set_time = getattr(law, "set_time", None)
        self._step = observer.step
        # a disturbance observer's d̂ (one per input): logged in ``disturbance_slots`` (by default the
        # first m extra fields; after a rig's own extra fields when it has some)
        self._n_dist = int(getattr(observer, "n_disturbances", 0))
        slots = tuple(lay.extra[: self._n_dist] if disturbance_slots is None else disturbance_slots)
        if self._n_dist and (self._n_dist != self.m or len(slots) != self.m):
            raise ValueError(
                f"a disturbance observer needs one estimate per input ({self.m}) and as many extra fields"
            )
        self._dist_i = slots[: self._n_dist]
        self._compensate = bool(compensate_disturbance) and self._n_dist > 0
        self.disturbance_limit = disturbance_limit
        self._subtracted = [0.0] * self.m  # this tick's d̂, clamped: what the command subtracts
        # q̇ the observer starts from: a run that starts moving (the rolling wheel rolls at ψ̇ = v/R) must
        # not be estimated at rest on its first ticks; None keeps the observers' own start (at rest)
        rates = [float(v) for v in start_rates] if start_rates is not None else [0.0] * self.n
        if len(rates) != self.n:
            raise ValueError(f"start_rates needs {self.n} values, one per axis, not {len(rates)}")
        self.start_rates = rates
        self._moving_start = any(rates)
        self.reset()

    def design(self) -> Design:
        """The observer's and the law's design products (controllers.design), exact."""
        return design_of(self._designed())

    def use_design(self, design: Design) -> None:
        """Run on a recorded design instead of this machine's; ValueError (one line) when it does not fit."""
        use_design(self._designed(), design)

    def _designed(self) -> dict[str, object]:
        return {"observer": self.observer, "law": self.law}

    @property
    def controller_name(self) -> str:
        return self.law.name

    @property
    def supervisor(self) -> Any:
        """The runtime-assurance supervisor over the law (controllers.simplex), or None."""
        return self.law if hasattr(self.law, "pop_events") else None

    def start(self) -> None:
        """Start what the law runs beside the loop (an isolated plugin's process) before the rig is armed."""
        start = getattr(self.law, "start", None)
        if start is not None:
            start()

    def follow_loop(self) -> None:
        """The loop's process is tuned for a real-time run (before the rig is armed): what the law runs
        beside the loop (an isolated plugin's process) is put beside it and warmed."""
        follow = getattr(self.law, "follow_loop", None)
        if follow is not None:
            follow()

    def close(self) -> None:
        """Release what the law holds (an isolated plugin's process); safe to call twice."""
        close = getattr(self.law, "close", None)
        if close is not None:
            close()

    @property
    def antistiction(self) -> bool:
        return self.feedforward is not None

    def reset(self) -> None:
        """Controller and observer state back to initial; the record to zeros."""
        self.law.reset()
        self.observer.reset()
        self._prev_ff = [0.0] * self.m
        self._beyond = 0
        self._fresh = self._moving_start
        rec = self.record
        for i in range(len(rec)):
            rec[i] = 0.0

    def observe(self, counts: Sequence[int], prev_applied: Sequence[float]) -> None:
        """Counts → q, then the observer step driven by the previous applied commands minus their V_ff."""
        q = self.positions(counts)
        ff = self._prev_ff
        if self.m == 1:
            u = [prev_applied[0] - ff[0]]
        else:
            u = [a - f for a, f in zip(prev_applied, ff, strict=True)]
        est = self._step(q, u)
        if self._fresh:  # the first tick: the observer's own start (its view of q), at the start's rates
            self._fresh = False
            est = [*est[: self.n], *self.start_rates]
            self.observer.initialize(est)
        rec = self.record
        n = self.n
        rec[self._pos_slice] = q
        rec[self._est_slice] = est[:n]
        rec[self._rate_slice] = est[n:]
        if self._n_dist:
            for i, d in zip(self._dist_i, self.observer.disturbance, strict=True):  # type: ignore[attr-defined]
                rec[i] = d

    def observe_state(self, q: Sequence[float], dq: Sequence[float]) -> None:
        """Exact-state mode (studies of the law alone): the state is taken as measured and estimated."""
        rec = self.record
        for i in range(self.n):
            rec[self._pos[i]] = rec[self._est[i]] = float(q[i])
            rec[self._rate[i]] = float(dq[i])
        self.observer.initialize([*map(float, q), *map(float, dq)])

    def control(self, t_s: float) -> list[float]:
        """commands = law + anti-stiction at time t_s (unclamped). Raises ControllerFault."""
        rec = self.record
        desired = self._sample(t_s)
        pos, vel, acc = desired
        for j, a, b, c in self._spec_slots:
            rec[a] = pos[j]
            rec[b] = vel[j]
            rec[c] = acc[j]
        dq = rec[self._rate_slice]
        if self._set_time is not None:
            self._set_time(t_s)
        law = self._update(rec[self._q_slice], dq, desired, self.period_s, rec)
        beyond = False
        for v in law:
            if not math.isfinite(v):
                raise ControllerFault(f"{self.law.name}: a command is not finite ({law!r})")
            if abs(v) > self.runaway_limit:
                beyond = True
        if beyond:
            self._beyond += 1
            if self._beyond > self.runaway_ticks:
                raise ControllerFault(
                    f"{self.law.name}: command {[round(v, 4) for v in law]} ran away: beyond "
                    f"±{self.runaway_limit:g} (runaway_factor × the input limit) for {self._beyond} ticks, "
                    f"t = {t_s:.4f} s"
                )
        else:
            self._beyond = 0
        if self._compensate:
            self._clamp_disturbances()
        prev_ff = self._prev_ff
        ff = self.feedforward
        if ff is not None:
            # the friction of the first actuated axis (the cart's drive); at standstill it follows the
            # command it adds to: the law's, less the d̂ subtracted (0 when none is)
            v_ff = ff.volts(dq[0], law[0] - self._subtracted[0])
            prev_ff[0] = v_ff
            rec[self._ff_i[0]] = v_ff
        law_i, cmd_i = self._law_i, self._cmd_i
        if self._compensate:
            return self._compensated(law, prev_ff)
        if self.m == 1:
            v = law[0]
            cmd = v + prev_ff[0]
            rec[law_i[0]] = v
            rec[cmd_i[0]] = cmd
            return [cmd]
        out: list[float] = []
        for j, v in enumerate(law):
            cmd = v + prev_ff[j]
            rec[law_i[j]] = v
            rec[cmd_i[j]] = cmd
            out.append(cmd)
        return out

    def _clamp_disturbances(self) -> None:
        """This tick's d̂ per input, clamped to ± disturbance_limit, into the subtracted values."""
        rec, lim, sub = self.record, self.disturbance_limit, self._subtracted
        for j, i in enumerate(self._dist_i):
            d = rec[i]
            sub[j] = lim if d > lim else -lim if d < -lim else d

    def _compensated(self, law: Sequence[float], prev_ff: Sequence[float]) -> list[float]:
        """commands = law + anti-stiction − d̂, the estimate clamped to ± disturbance_limit."""
        rec, sub = self.record, self._subtracted
        out: list[float] = []
        for j, v in enumerate(law):
            cmd = v + prev_ff[j] - sub[j]
            rec[self._law_i[j]] = v
            rec[self._cmd_i[j]] = cmd
            out.append(cmd)
        return out
