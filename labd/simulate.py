"""Closed-loop simulation for studies: a whole run through the loop on the simulated clock, in memory.

What the controller tests and ``make bench`` run, with the plant's true state beside every tick. It is
:func:`labd.loop.execute_run` itself (the same tick, safety, clamp and slew as any run), so a study and
a run cannot disagree. A fault ends the run at 0 V and is reported in the result (``fault``), not
raised, so that studies can count failures.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hw.base import Sample
from hw.sim import CartSimBackend
from labd.assembly import build_pipeline, true_plant
from labd.config import LabConfig, RigConfig, SimConfig
from labd.core.errors import ConfigError
from rigs.base import RigModel
from rigs.registry import rig_class

FloatArray = np.ndarray


@dataclass
class ClosedLoopResult:
    """Per-tick arrays of one run and its summary figures (SI units, volts)."""

    controller: str
    antistiction: bool
    rate_hz: float
    t_s: FloatArray  # tick times
    true_state: FloatArray  # (N, 4): x, θ, ẋ, θ̇ of the simulated plant at each sample
    records: FloatArray  # (N, number of control fields) the pipeline's record per tick
    volts_applied: FloatArray  # the first input's command after the clamp
    control_fields: tuple[str, ...] = ()
    fault: str | None = None  # the ControllerFault message if the run ended in one
    fault_t_s: float | None = None
    summary: dict[str, float] = field(default_factory=dict)

    def field(self, name: str) -> FloatArray:
        """One control-record column (e.g. ``"kd11"``)."""
        return self.records[:, self.control_fields.index(name)]

    @property
    def x_m(self) -> FloatArray:
        return self.true_state[:, 0]

    @property
    def theta_rad(self) -> FloatArray:
        return self.true_state[:, 1]

    @property
    def x_d_m(self) -> FloatArray:
        return self.field("x_d_m")

    @property
    def tracking_error_m(self) -> FloatArray:
        return self.x_m - self.x_d_m

    @property
    def rms_error_m(self) -> float:
        return self.summary["rms_error_m"]

    @property
    def max_abs_theta_rad(self) -> float:
        return self.summary["max_abs_theta_rad"]

    @property
    def max_abs_volts(self) -> float:
        return self.summary["max_abs_volts"]

    def plot(self, path: str | Path, title: str | None = None) -> Path:
        """A PNG of the run: x and x_d, θ and θ_d, volts (law, feed-forward, applied), K_D."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        out = Path(path)
        fig, ax = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
        t = self.t_s
        ax[0].plot(t, self.x_m * 1e3, label="x")
        ax[0].plot(t, self.x_d_m * 1e3, "--", label="x_d")
        ax[0].set_ylabel("cart (mm)")
        ax[1].plot(t, self.theta_rad * 1e3, label="θ")
        ax[1].plot(t, self.field("theta_d_rad") * 1e3, "--", label="θ_d")
        ax[1].set_ylabel("pendulum (mrad)")
        ax[2].plot(t, self.volts_applied, label="applied")
        stem = self.control_fields[-1].removesuffix("_cmd")
        ax[2].plot(t, self.field(f"{stem}_law"), lw=0.8, label="law")
        ax[2].plot(t, self.field(f"{stem}_antistiction"), lw=0.8, label="anti-stiction")
        ax[2].set_ylabel("command (V)")
        for name in ("kd11", "kd12", "kd22"):  # the DLA's own fields: another law declares none
            if name in self.control_fields:
                ax[3].plot(t, self.field(name), label=name)
        ax[3].set_ylabel("K_D")
        ax[3].set_xlabel("t (s)")
        for a in ax:
            a.legend(loc="upper right", fontsize=8)
            a.grid(alpha=0.3)
        s = self.summary
        head = (
            title
            or f"{self.controller}{' + anti-stiction' if self.antistiction else ''} @ {self.rate_hz:g} Hz"
        )
        fig.suptitle(
            f"{head}: RMS {s['rms_error_m'] * 1e3:.2f} mm, max|θ| {s['max_abs_theta_rad'] * 1e3:.1f} mrad, "
            f"max|V| {s['max_abs_volts']:.2f} V"
            + (f" — fault at {self.fault_t_s:.3f} s" if self.fault else "")
        )
        fig.tight_layout()
        fig.savefig(out, dpi=90)
        plt.close(fig)
        return out

    @property
    def diverged(self) -> bool:
        """Faulted, or left the rig's travel (the cart ran away)."""
        return self.fault is not None or self.summary["max_abs_x_m"] > self.summary["travel_m"]


def _summarise(res: ClosedLoopResult, travel_m: float) -> None:
    e = res.tracking_error_m
    n = len(e)
    res.summary = {
        "ticks": float(n),
        "duration_s": float(res.t_s[-1] + 1.0 / res.rate_hz) if n else 0.0,
        "rms_error_m": float(np.sqrt(np.mean(e * e))) if n else math.nan,
        "max_abs_error_m": float(np.max(np.abs(e))) if n else math.nan,
        "max_abs_theta_rad": float(np.max(np.abs(res.theta_rad))) if n else math.nan,
        "max_abs_volts": float(np.max(np.abs(res.volts_applied))) if n else math.nan,
        "max_abs_x_m": float(np.max(np.abs(res.x_m))) if n else math.nan,
        "travel_m": travel_m,
    }


def simulate(
    config: LabConfig,
    *,
    duration_s: float | None = None,
    controller: str | None = None,
    antistiction: bool | None = None,
    rate_hz: float | None = None,
    exact_states: bool = False,
    initial_state: Sequence[float] | None = None,
    overrides: Sequence[str] = (),
    prepare: Callable[[Any], None] | None = None,
) -> ClosedLoopResult:
    """Run the configured rig in closed loop through the loop itself, on the simulated clock.

    The ticks are :func:`labd.loop.execute_run`'s — the same safety, clamp and slew as any run — kept in
    memory instead of a log. ``exact_states`` feeds the law the plant's true state (no observer, no
    quantisation): the law alone. ``initial_state`` (q, q̇) overrides ``sim.initial``. ``prepare`` is
    handed the built pipeline before the first tick (``labd controllers check`` times the plugin).
    """
    from labd.loop import LoopControl, execute_run
    from labd.runs import RunSpec, resolve_run
    from logs.ring import WRITER_RUNNING, TickRing

    items = [*overrides, 'sim.clock="simulated"']
    if exact_states:
        items.append("sim.exact_states=true")
    if initial_state is not None:
        names = list(rig_class(config.rig.model).config_sections()["sim.initial"].model_fields)
        if len(initial_state) != len(names):
            raise ConfigError(f"initial_state needs {len(names)} values ({', '.join(names)})")
        items += [f"sim.initial.{k}={float(v)!r}" for k, v in zip(names, initial_state, strict=True)]
    spec = RunSpec(
        duration_s=duration_s,
        rate_hz=rate_hz,
        controller=controller,
        antistiction=antistiction,
        overrides=items,
        realtime=False,
    )
    run = resolve_run(config, spec, run_id="simulate")
    pipe = build_pipeline(run.config)
    if prepare is not None:
        prepare(pipe)
    n = run.n_ticks
    backend = _RecordingSim(
        run.config.rig, run.config.sim, true_plant(run.config), n, period_s=1.0 / run.config.loop.rate_hz
    )
    ring = TickRing.create(n + 256, run.schema)
    try:
        ring.set_writer_state(WRITER_RUNNING, 0)  # this process holds every tick: nothing to write
        with backend:
            outcome = execute_run(run, backend, ring, LoopControl(), pipeline=pipe)
        ticks = ring.pop(n + 256)
    finally:
        ring.close()
        ring.unlink()
    done = len(ticks)
    schema = run.schema
    fault = next((f for f in outcome.faults), None)
    records = (
        np.stack([ticks[name] for name in schema.control_fields], axis=1)
        if done
        else np.zeros((0, len(schema.control_fields)))
    )
    res = ClosedLoopResult(
        controller=pipe.controller_name,
        antistiction=pipe.antistiction,
        rate_hz=run.rate_hz,
        t_s=ticks["t_ns"] * 1e-9,
        true_state=backend.states[:done],
        records=records,
        volts_applied=ticks[schema.applied[0]],
        control_fields=schema.control_fields,
        fault=fault.message if fault is not None else None,
        fault_t_s=fault.t_s if fault is not None else None,
    )
    _summarise(
        res, run.config.rig.limits.travel_m if hasattr(run.config.rig.limits, "travel_m") else math.inf
    )
    return res


class _RecordingSim(CartSimBackend):
    """The simulator, keeping the plant's true state at each sample (what a study compares against)."""

    def __init__(self, rig: RigConfig, sim: SimConfig, plant: RigModel, n: int, *, period_s: float) -> None:
        super().__init__(rig, sim, plant, period_s=period_s)
        self.states = np.zeros((n, 2 * plant.n))
        self._i = 0

    def _read(self) -> Sample:
        sample = super()._read()
        if self._i < len(self.states):
            self.states[self._i] = self.true_state
            self._i += 1
        return sample
