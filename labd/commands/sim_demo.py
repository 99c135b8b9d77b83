"""The simulations of ``labd sim demo`` and their figures against the thesis (what they are: the command's
description in :mod:`labd.commands.sim_cmd`). numpy, scipy and the simulator: imported when the demo runs.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.integrate import quad
from scipy.special import ellipk

from hw.sim_base import SimBackend, open_sim
from labd.cli_common import config_from_args
from labd.config import LabConfig


@dataclass(frozen=True)
class StepFigures:
    friction: bool
    volts: float  # applied DAQ volts (after quantisation)
    steady_velocity_mps: float
    predicted_velocity_mps: float  # (5.28): A4 V / A3, less F_c / A3 with friction
    time_constant_s: float  # time to 63.2 % of the steady velocity, from the step
    predicted_time_constant_s: float  # A2 / A3
    breakaway_delay_s: float  # time stuck after the step


@dataclass(frozen=True)
class SwingFigures:
    release_angle_rad: float  # from upright
    period_s: float
    exact_period_s: float  # rigid pendulum about a held pivot, this amplitude
    linear_period_s: float  # 2π sqrt(J / (m g l/2))
    cart_stuck_fraction: float
    energy_change_rel: float


@dataclass(frozen=True)
class FallFigures:
    release_angle_rad: float
    fall_time_s: float  # to horizontal
    held_fall_time_s: float  # the same for a pivot that never moves
    cart_breaks_loose_s: float | None
    cart_travel_m: float  # at the moment it reaches horizontal


#: time series of the demo runs for --plot: name -> (t_s, values)
Traces = dict[str, tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class DemoResult:
    steps: list[StepFigures]
    swing: SwingFigures
    fall: FallFigures


def demo_command(args: argparse.Namespace) -> int:
    """``labd sim demo`` (its arguments: :mod:`labd.commands.sim_cmd`)."""
    config = config_from_args(args)
    traces: Traces = {}
    result = run_demo(config, step_volts=args.volts, traces=traces)
    if args.json:
        print(json.dumps(asdict(result), indent=2))
    else:
        print_demo(config, result)
    if args.plot:
        plot_demo(result, traces, Path(args.plot))
        if not args.json:
            print(f"plot written to {args.plot}")
    return 0


def run_demo(config: LabConfig, *, step_volts: float = 3.0, traces: Traces | None = None) -> DemoResult:
    """Run the short simulations on ``config`` (about 20 s simulated, well under a second of CPU).

    ``traces``, when given, is filled with the runs' time series (for :func:`plot_demo`).
    """
    tr: Traces = {} if traces is None else traces
    return DemoResult(
        steps=[_on_blocks_step(config, step_volts, friction, tr) for friction in (False, True)],
        swing=_swing(config, tr),
        fall=_fall(config, tr),
    )


def _sim(config: LabConfig, overrides: dict[str, Any]) -> SimBackend:
    """A simulator on a copy of ``config`` with dotted-key overrides (validated on assignment)."""
    cfg = config.model_copy(deep=True)
    for dotted, value in overrides.items():
        *parents, last = dotted.split(".")
        node: Any = cfg
        for part in parents:
            node = getattr(node, part)
        setattr(node, last, value)
    return open_sim(cfg.rig, cfg.sim, period_s=1.0 / cfg.loop.rate_hz)


def _on_blocks_step(config: LabConfig, volts: float, friction: bool, traces: Traces) -> StepFigures:
    sim = _sim(config, {"sim.friction.enabled": friction and config.sim.friction.enabled})
    rate = config.loop.rate_hz
    p = sim.model.params
    tau = p.a2_kg / p.a3_ns_per_m
    n = round(12 * tau * rate)  # e^-12: the last sample is the steady state to 6e-6
    sim.configure(period_s=1.0 / rate, on_blocks=True)
    sim.arm()
    sim.read()
    sim.write((volts,))
    t = np.empty(n)
    v = np.empty(n)
    stuck_until = 0.0
    for i in range(n):
        sim.read()
        t[i], v[i] = sim.time_s, sim.true_state[2]
        if sim.stuck:
            stuck_until = sim.time_s
    applied = sim.applied_volts
    sim.close()
    coulomb = 0.0
    if friction and config.sim.friction.enabled:
        f = config.sim.friction
        coulomb = f.coulomb_pos_n if volts >= 0 else -f.coulomb_neg_n
    traces[f"step_velocity_{'friction' if friction else 'frictionless'}"] = (t, v)
    steady = float(v[-1])
    rise = (1.0 - math.exp(-1.0)) * steady
    k = int(np.argmax(np.abs(v) >= abs(rise)))
    t63 = t[k - 1] + (rise - v[k - 1]) * (t[k] - t[k - 1]) / (v[k] - v[k - 1])
    return StepFigures(
        friction=friction and config.sim.friction.enabled,
        volts=applied,
        steady_velocity_mps=steady,
        predicted_velocity_mps=(p.a4_n_per_v * applied - coulomb) / p.a3_ns_per_m,
        time_constant_s=float(t63),
        predicted_time_constant_s=tau,
        breakaway_delay_s=stuck_until,
    )


def _swing(config: LabConfig, traces: Traces) -> SwingFigures:
    release = math.pi - 1.0  # 57° from hanging: the swing's pull on the cart stays below breakaway
    sim = _sim(config, {"sim.initial.pendulum_angle_rad": release, "sim.initial.pendulum_rate_radps": 0.0})
    p = sim.model.params
    omega0 = math.sqrt(p.half_ml * p.gravity_mps2 / p.pendulum_inertia_kgm2)
    amplitude = math.pi - release  # about hanging
    exact = (4.0 / omega0) * float(ellipk(math.sin(amplitude / 2) ** 2))  # scipy's K takes m = k²
    rate = config.loop.rate_hz
    sim.configure(period_s=1.0 / rate)
    e0 = sim.energy_j()
    n = round(2.5 * exact * rate)
    t = np.empty(n)
    theta = np.empty(n)
    stuck = 0
    for i in range(n):
        sim.read()
        t[i], theta[i] = sim.time_s, sim.true_state[1]
        stuck += sim.stuck
    e1 = sim.energy_j()
    sim.close()
    traces["swing_theta"] = (t, theta)
    y = theta - math.pi  # about hanging
    idx = np.nonzero((y[:-1] < 0) & (y[1:] >= 0))[0]
    ups = t[idx] - y[idx] * (t[idx + 1] - t[idx]) / (y[idx + 1] - y[idx])
    period = float(np.mean(np.diff(ups))) if ups.size >= 2 else math.nan
    return SwingFigures(
        release_angle_rad=release,
        period_s=period,
        exact_period_s=exact,
        linear_period_s=2 * math.pi / omega0,
        cart_stuck_fraction=stuck / n,
        energy_change_rel=(e1 - e0) / abs(e0) if e0 else 0.0,
    )


def _fall(config: LabConfig, traces: Traces) -> FallFigures:
    release = 0.05
    sim = _sim(config, {"sim.initial.pendulum_angle_rad": release, "sim.initial.pendulum_rate_radps": 0.0})
    p = sim.model.params
    omega0_sq = p.half_ml * p.gravity_mps2 / p.pendulum_inertia_kgm2
    # a held pivot: θ̇² = 2 ω0² (cos θ0 − cos θ), so t = ∫ dθ / θ̇ from θ0 to π/2
    held, _ = quad(
        lambda th: 1.0 / math.sqrt(2 * omega0_sq * (math.cos(release) - math.cos(th))), release, math.pi / 2
    )
    rate = config.loop.rate_hz
    sim.configure(period_s=1.0 / rate)
    loose: float | None = None
    prev_t, prev_th = 0.0, release
    fall = math.nan
    ts: list[float] = []
    states: list[np.ndarray] = []
    for _ in range(round(10 * rate)):
        sim.read()
        ts.append(sim.time_s)
        states.append(sim.true_state)
        th = float(sim.true_state[1])
        if loose is None and not sim.stuck:
            loose = sim.time_s
        if th >= math.pi / 2:
            fall = prev_t + (math.pi / 2 - prev_th) * (sim.time_s - prev_t) / (th - prev_th)
            break
        prev_t, prev_th = sim.time_s, th
    travel = float(sim.true_state[0])
    sim.close()
    arr = np.array(states)
    traces["fall_theta"] = (np.array(ts), arr[:, 1])
    traces["fall_x"] = (np.array(ts), arr[:, 0])
    return FallFigures(
        release_angle_rad=release,
        fall_time_s=fall,
        held_fall_time_s=float(held),
        cart_breaks_loose_s=loose,
        cart_travel_m=travel,
    )


def print_demo(config: LabConfig, result: DemoResult) -> None:
    """The demo's figures as two small tables."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    if not console.is_terminal:
        console = Console(width=110)  # piped or captured: don't wrap at 80 columns
    steps = Table(
        title=f"On blocks ({config.name}): a {result.steps[0].volts:.3f} V step, (5.27)–(5.28)",
        caption="with friction (5.28) predicts (A4·V − F_c)/A3 once sliding",
    )
    for col in ("friction", "steady velocity", "(5.28)", "time constant", "A2/A3", "stuck after step"):
        steps.add_column(col, justify="left" if col == "friction" else "right")
    for s in result.steps:
        steps.add_row(
            "on" if s.friction else "off",
            f"{s.steady_velocity_mps:.4f} m/s",
            f"{s.predicted_velocity_mps:.4f} m/s",
            f"{s.time_constant_s:.4f} s",
            f"{s.predicted_time_constant_s:.4f} s",
            f"{s.breakaway_delay_s * 1e3:.1f} ms",
        )
    console.print(steps)

    sw, fa = result.swing, result.fall
    pend = Table(title="The pendulum released, cart on the floor")
    for col in ("release", "figure", "simulated", "reference"):
        pend.add_column(col, justify="right" if col == "simulated" else "left")
    swing_from = f"{math.pi - sw.release_angle_rad:.2f} rad from hanging"
    pend.add_row(
        swing_from, "swing period", f"{sw.period_s:.4f} s", f"{sw.exact_period_s:.4f} s exact pendulum"
    )
    pend.add_row("", "", "", f"{sw.linear_period_s:.4f} s linearised")
    pend.add_row("", "cart held by static friction", f"{sw.cart_stuck_fraction:.0%} of ticks", "")
    pend.add_row("", "energy change, 2.5 swings", f"{sw.energy_change_rel:.1e}", "0 while the cart is held")
    fall_from = f"{fa.release_angle_rad:.2f} rad off upright"
    pend.add_row(
        fall_from, "time to horizontal", f"{fa.fall_time_s:.4f} s", f"{fa.held_fall_time_s:.4f} s fixed pivot"
    )
    loose = "never" if fa.cart_breaks_loose_s is None else f"at {fa.cart_breaks_loose_s:.3f} s"
    pend.add_row("", "cart breaks loose", loose, "")
    pend.add_row("", "cart travel by horizontal", f"{fa.cart_travel_m * 1e3:.1f} mm", "")
    console.print(pend)


def plot_demo(result: DemoResult, traces: Traces, path: Path) -> None:
    """Three panels: the on-blocks steps against (5.28), the swing, and the fall with the cart."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), constrained_layout=True)
    ax = axes[0]
    for step in result.steps:
        key = f"step_velocity_{'friction' if step.friction else 'frictionless'}"
        t, v = traces[key]
        label = "friction on" if step.friction else "friction off"
        ax.plot(t, v, lw=2, label=f"simulated, {label}")
        tau = step.predicted_time_constant_s
        ax.plot(t, step.predicted_velocity_mps * (1 - np.exp(-t / tau)), "k--", lw=1)
    ax.plot([], [], "k--", lw=1, label="(5.28)")
    ax.set(
        title=f"On blocks, {result.steps[0].volts:.3f} V step", xlabel="t (s)", ylabel="cart velocity (m/s)"
    )
    ax.legend()
    ax = axes[1]
    t, th = traces["swing_theta"]
    ax.plot(t, th - math.pi, lw=2)
    amplitude = math.pi - result.swing.release_angle_rad
    ax.set(
        title=f"Swing from {amplitude:.2f} rad: period {result.swing.period_s:.4f} s",
        xlabel="t (s)",
        ylabel="angle from hanging (rad)",
    )
    ax = axes[2]
    t, th = traces["fall_theta"]
    _, x = traces["fall_x"]
    ax.plot(t, th, lw=2, label="pendulum angle (rad)")
    ax.axhline(math.pi / 2, color="grey", lw=0.8)
    ax2 = ax.twinx()
    ax2.plot(t, x * 1e3, color="tab:red", lw=1.5, label="cart position (mm)")
    ax2.set_ylabel("cart position (mm)", color="tab:red")
    if result.fall.cart_breaks_loose_s is not None:
        ax.axvline(result.fall.cart_breaks_loose_s, color="tab:red", ls=":", lw=1)
    ax.set(
        title=f"Fall from {result.fall.release_angle_rad} rad off upright",
        xlabel="t (s)",
        ylabel="pendulum angle from upright (rad)",
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)
