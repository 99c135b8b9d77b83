"""Static friction in the simulator: Karnopp sticking, breakaway, stick-slip, convergence to solve_ivp."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

from hw.base import StatusFlags
from hw.sim import SimBackend
from labd.config import FrictionParams, backend_setup, load_config
from rigs.cart.model import CartPendulumModel

Array = NDArray[np.float64]


def make_sim(overrides: Sequence[str] = ()) -> SimBackend:
    return SimBackend.from_setup(backend_setup(load_config(None, list(overrides))))


def holding_force(model: CartPendulumModel, state: Array, drive_n: float) -> float:
    """What static friction must supply to keep the cart at rest, from the model's matrices.

    Rows of (5.26) with ẍ = ẋ = 0: row 2 gives θ̈ = −(C22 θ̇ + G2)/M22; row 1 then needs
    F_hold = F − M12 θ̈ − C12 θ̇ from friction.
    """
    q, dq = state[:2], np.array([0.0, state[3]])
    m = model.mass_matrix(q)
    c = model.coriolis_matrix(q, dq)
    g = model.gravity_vector(q)
    theta_dd = -(c[1] @ dq + g[1]) / m[1, 1]
    return float(drive_n - m[0, 1] * theta_dd - c[0] @ dq)


# --- sticking and breakaway under a constant force ---------------------------------------------------
@pytest.mark.parametrize("direction", [+1, -1], ids=["forward", "backward"])
@pytest.mark.parametrize("source", ["motor", "external"])
@pytest.mark.parametrize("on_blocks", [False, True], ids=["floor", "on-blocks"])
def test_sticking_holds_below_and_releases_above_breakaway(
    direction: int, source: str, on_blocks: bool
) -> None:
    friction = FrictionParams()
    breakaway = friction.static_pos_n if direction > 0 else friction.static_neg_n
    for factor, moves in [(0.99, False), (1.01, True)]:
        sim = make_sim(["sim.initial.pendulum_angle_rad=0.0"])  # upright and at rest: no reaction force
        sim.configure(period_s=1 / 400, on_blocks=on_blocks)
        sim.arm()
        sim.read()
        force = direction * factor * breakaway
        if source == "motor":
            sim.write(force / sim.model.params.a4_n_per_v)
            # the DAC rounds to 4.9 mV ≈ 0.024 N: still well inside the ±1 % margin
            assert sim.motor_force_n == pytest.approx(force, abs=0.013)
            assert abs(sim.motor_force_n) < breakaway if not moves else abs(sim.motor_force_n) > breakaway
        else:
            sim.external_force_n = force
        stuck_flags = []
        for _ in range(800):  # 2 s
            stuck_flags.append(bool(sim.read().status & StatusFlags.STUCK))
        x = sim.true_state
        if moves:
            assert not sim.stuck
            assert direction * x[0] > 1e-3 and direction * x[2] > 0
            assert not stuck_flags[0]  # broke away in the first period
        else:
            assert sim.stuck and all(stuck_flags)
            assert x[0] == 0.0 and x[2] == 0.0  # not a micrometre of creep
        sim.close()


def _pendulum_swing(
    static_pos_n: float, static_neg_n: float, n: int = 900
) -> tuple[SimBackend, Array, Array]:
    """A cart at rest with the pendulum swinging ±1.2 rad about hanging; (sim, t, states)."""
    sim = make_sim(
        [
            f"sim.friction.static_pos_n={static_pos_n}",
            f"sim.friction.static_neg_n={static_neg_n}",
            f"sim.friction.coulomb_pos_n={0.5 * static_pos_n}",
            f"sim.friction.coulomb_neg_n={0.5 * static_neg_n}",
            f"sim.initial.pendulum_angle_rad={math.pi - 1.2}",
        ]
    )
    sim.configure(period_s=1 / 2000)
    t = np.empty(n)
    x = np.empty((n, 4))
    for i in range(n):
        sim.read()
        t[i], x[i] = sim.time_s, sim.true_state
    return sim, t, x


def test_the_swinging_pendulum_alone_can_break_the_cart_loose() -> None:
    # 1. Cart held by a huge breakaway: the force the swing needs from friction, from the model.
    locked, _, x = _pendulum_swing(1e6, 1e6)
    assert np.all(x[:, 0] == 0.0)
    model = locked.model
    f_hold = np.array([holding_force(model, s, 0.0) for s in x])
    peak_pos, peak_neg = float(f_hold.max()), float(-f_hold.min())
    assert peak_pos > 0.5 and peak_neg > 0.5  # the swing pushes both ways, about 2 N
    for s in x[::97]:
        assert locked.model.energy_j(s) == pytest.approx(locked.model.energy_j(x[0]), rel=1e-9)

    # 2. Breakaway 1 % above the peaks: the cart never moves.
    held, _, x_held = _pendulum_swing(1.01 * peak_pos, 1.01 * peak_neg)
    assert np.all(x_held[:, 0] == 0.0) and held.stuck
    np.testing.assert_allclose(x_held, x, atol=1e-12)

    # 3. Breakaway 1 % below one peak: the cart breaks loose that way, when the force gets there.
    cases = [(+1, (0.99 * peak_pos, 1.01 * peak_neg)), (-1, (1.01 * peak_pos, 0.99 * peak_neg))]
    for direction, levels in cases:
        _, _, x3 = _pendulum_swing(*levels)
        moved = np.nonzero(x3[:, 0] != 0.0)[0]
        assert moved.size > 0
        first = moved[0]
        assert direction * x3[first, 0] > 0  # it went the way the pendulum pushed
        threshold = levels[0] if direction > 0 else -levels[1]
        crossing = np.nonzero(direction * f_hold >= direction * threshold)[0][0]
        assert abs(first - crossing) <= 1  # within one 0.5 ms sample of the analytic crossing
        np.testing.assert_allclose(x3[:first], x[:first], atol=1e-12)  # identical while stuck


def test_holding_force_property_matches_the_model() -> None:
    sim = make_sim([f"sim.initial.pendulum_angle_rad={math.pi - 0.7}", "sim.initial.pendulum_rate_radps=2.0"])
    sim.configure(period_s=0.0025)
    sim.external_force_n = 1.25
    expected = holding_force(sim.model, sim.true_state, 1.25)
    assert sim.holding_force_n == pytest.approx(expected, rel=1e-12)


# --- slow ramps ---------------------------------------------------------------------------------------
def test_slow_voltage_ramp_shows_stick_slip_on_blocks() -> None:
    """The friction identification test: ramp up, down through zero and back, watching stick and slip."""
    friction = FrictionParams()
    sim = make_sim()
    sim.configure(period_s=1 / 400, on_blocks=True)
    sim.arm()
    sim.read()
    rate_v_per_s = 0.4
    # 0 → +1.2 V → −1.4 V: breakaway forward, slide, stick on the way down, breakaway backward
    segments = [(3.0, 0.0, 1.2), (6.5, 1.2, -1.4)]
    force: list[float] = []
    stuck: list[bool] = []
    x: list[float] = []
    for duration, v0, v1 in segments:
        n = round(duration * 400)
        for i in range(n):
            sim.write(v0 + (v1 - v0) * i / n)
            s = sim.read()
            force.append(sim.motor_force_n)
            stuck.append(bool(s.status & StatusFlags.STUCK))
            x.append(sim.true_state[0])
    f = np.array(force)
    st = np.array(stuck)
    pos = np.array(x)
    assert rate_v_per_s == pytest.approx(1.2 / 3.0)
    # 1. rest until the motor force reaches the forward breakaway, then slide forward
    first_slip = int(np.argmin(st))
    assert np.all(st[:first_slip]) and np.all(pos[:first_slip] == 0.0)
    assert f[first_slip] >= friction.static_pos_n > f[first_slip - 1]
    assert pos[first_slip + 200] > 1e-2  # the Stribeck drop lets it run away from the sticking force
    # 2. on the way down it sticks again, with the force below breakaway (near the Coulomb level)
    restick = first_slip + int(np.argmax(st[first_slip:]))
    assert restick > first_slip and st[restick]
    assert -friction.static_neg_n < f[restick] < friction.static_pos_n
    assert abs(f[restick]) < friction.coulomb_pos_n + 0.5
    # 3. held while the force passes through zero, until the backward breakaway
    second_slip = restick + int(np.argmin(st[restick:]))
    assert second_slip > restick
    held = slice(restick, second_slip)
    assert np.all(pos[held] == pos[restick])
    assert f[second_slip] <= -friction.static_neg_n < f[second_slip - 1]
    assert pos[-1] < pos[restick] - 1e-3
    assert sim.true_state[2] < 0


def test_slow_ramp_on_the_floor_breaks_away_at_the_static_level() -> None:
    """On the floor, with the pendulum hanging at rest, the first breakaway is at F_s as well."""
    friction = FrictionParams()
    sim = make_sim([f"sim.initial.pendulum_angle_rad={math.pi}"])
    sim.configure(period_s=1 / 400)
    sim.arm()
    sim.read()
    for i in range(1600):  # 0 → −1.6 V over 4 s
        sim.write(-0.001 * i)
        sim.read()
        if not sim.stuck:
            break
    assert not sim.stuck
    assert sim.motor_force_n <= -friction.static_neg_n < sim.motor_force_n + 0.03


# --- convergence to an independent event-driven reference --------------------------------------------
@dataclass(frozen=True)
class Friction:
    fc_pos: float
    fc_neg: float
    fs_pos: float
    fs_neg: float
    vs: float

    def sliding(self, v: float, direction: int) -> float:
        fc, fs = (self.fc_pos, self.fs_pos) if direction > 0 else (self.fc_neg, self.fs_neg)
        return direction * (fc + (fs - fc) * math.exp(-((v / self.vs) ** 2)))


def reference_run(
    model: CartPendulumModel, fr: Friction, x0: Array, forces: Sequence[float], period_s: float
) -> Array:
    """Event-driven integration with solve_ivp: sliding modes ±1 and a stuck mode, switched at events.

    Written independently of the simulator: the dynamics come from ``model.accelerations``, the
    transitions from the holding force above.
    """
    state = np.array(x0, dtype=float)
    mode = 0 if state[2] == 0 else int(np.sign(state[2]))
    out = [state.copy()]
    for drive in forces:
        t, t_end = 0.0, period_s
        while t < t_end - 1e-15:
            if mode == 0:
                fh = holding_force(model, state, drive)
                if fh >= fr.fs_pos:
                    mode = 1
                elif fh <= -fr.fs_neg:
                    mode = -1

            def rhs(_t: float, y: Array, m: int = mode, f: float = drive) -> Array:
                if m == 0:
                    th_dd = (
                        model.params.half_ml
                        * model.params.gravity_mps2
                        * math.sin(y[1])
                        / (model.params.pendulum_inertia_kgm2)
                    )
                    return np.array([0.0, y[3], 0.0, th_dd])
                acc = model.accelerations(y[:2], y[2:], f - fr.sliding(y[2], m))
                return np.array([y[2], y[3], acc[0], acc[1]])

            events = []
            if mode == 0:

                def break_pos(_t: float, y: Array, f: float = drive) -> float:
                    return holding_force(model, y, f) - fr.fs_pos

                def break_neg(_t: float, y: Array, f: float = drive) -> float:
                    return -holding_force(model, y, f) - fr.fs_neg

                events = [break_pos, break_neg]
            else:

                def velocity_zero(_t: float, y: Array, m: int = mode) -> float:
                    return m * y[2]

                events = [velocity_zero]
            for ev in events:
                ev.terminal = True  # type: ignore[attr-defined]
                ev.direction = 1 if mode == 0 else -1  # type: ignore[attr-defined]
            sol = solve_ivp(rhs, (t, t_end), state, method="DOP853", events=events, rtol=1e-12, atol=1e-13)
            state = sol.y[:, -1].copy()
            t = float(sol.t[-1])
            if sol.status == 1:  # an event ended the segment
                fired = next(i for i, te in enumerate(sol.t_events) if te.size)
                if mode == 0:
                    mode = 1 if fired == 0 else -1
                else:
                    state[2] = 0.0
                    fh = holding_force(model, state, drive)
                    held = -fr.fs_neg < fh < fr.fs_pos
                    mode = 0 if held else (1 if fh > 0 else -1)
        out.append(state.copy())
    return np.array(out)


def test_friction_run_converges_to_event_driven_solve_ivp_as_the_step_shrinks() -> None:
    period = 0.05
    t = np.arange(60) * period
    # ±7 N at 0.7 Hz: well past breakaway both ways, so the cart sticks and slips several times
    volts = 1.4 * np.sin(2 * math.pi * 0.7 * t + 0.3)
    base = [
        "sim.friction.stick_band_mps=1e-13",  # Karnopp band → 0: the reference sticks at ẋ = 0
        f"sim.initial.pendulum_angle_rad={math.pi - 0.8}",
    ]
    steps = [1e-2, 5e-3, 2.5e-3, 1.25e-3, 2.5e-5]  # the last is the default
    runs = {}
    forces: list[float] = []
    for h in steps:
        sim = make_sim([*base, f"sim.internal_step_s={h}"])
        sim.configure(period_s=period)
        sim.arm()
        states = [sim.true_state]
        sim.read()
        forces = []
        modes = []
        for v in volts:
            sim.write(float(v))
            forces.append(sim.motor_force_n)
            sim.read()
            states.append(sim.true_state)
            modes.append(sim.friction_mode)
        runs[h] = np.array(states)
        # the run really sticks and slips both ways, several times
        assert modes.count(0) >= 8 and modes.count(1) >= 8 and modes.count(-1) >= 8
        assert sum(a != b for a, b in itertools.pairwise(modes)) >= 8
    f = sim.sim.friction
    fr = Friction(f.coulomb_pos_n, f.coulomb_neg_n, f.static_pos_n, f.static_neg_n, f.stribeck_velocity_mps)
    ref = reference_run(sim.model, fr, runs[steps[0]][0], forces, period)
    errors = [float(np.max(np.abs(runs[h][:, [0, 2]] - ref[:, [0, 2]]))) for h in steps]
    # measured: 3.1e-7, 1.9e-8, 1.2e-9, 1.8e-10 — RK4's 16× per halving, a little less where a stick
    # event grazes (the cart decelerates slowly near breakaway, so its time is sensitive); transitions
    # snapped to step boundaries instead of located inside the step would give only 2×
    for coarse, fine in itertools.pairwise(errors[:4]):
        assert fine < coarse / 4
    assert errors[3] < errors[0] / 1000
    assert errors[0] > 1e-8  # the coarse runs are really off: the test can see the difference
    np.testing.assert_allclose(runs[steps[-1]], ref, rtol=0, atol=1e-9)
