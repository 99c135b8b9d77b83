"""The simulator's plant against physics: (5.28) on blocks, the pendulum period, energy, solve_ivp."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hw.base import StatusFlags
from hw.sim import SimBackend
from labd.config import LabConfig, SimConfig, backend_setup, config_dir, load_config
from labd.core.errors import ConfigError
from rigs.cart.model import CartPendulumModel


def make_sim(overrides: Sequence[str] = (), path: str | None = None) -> SimBackend:
    return SimBackend.from_setup(backend_setup(load_config(path, list(overrides))))


def initial_state(sim_cfg: SimConfig) -> np.ndarray:
    i = sim_cfg.initial
    return np.array([i.cart_position_m, i.pendulum_angle_rad, i.cart_velocity_mps, i.pendulum_rate_radps])


def run_ticks(sim: SimBackend, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n more reads; returns (times s, true states) sampled after each read."""
    times = np.empty(n)
    states = np.empty((n, 4))
    for i in range(n):
        sim.read()
        times[i] = sim.time_s
        states[i] = sim.true_state
    return times, states


@pytest.mark.parametrize("volts", [3.0, 6.0, 9.0])
def test_on_blocks_step_response_matches_5_28(volts: float) -> None:
    sim = make_sim(["sim.friction.enabled=false"])
    sim.configure(period_s=1 / 400, on_blocks=True)
    sim.arm()
    assert sim.read().status & StatusFlags.ON_BLOCKS
    sim.write(volts)
    applied = sim.applied_volts
    assert abs(applied - volts) <= 20.0 / 4096  # within one DAC step
    t, x = run_ticks(sim, 1200)  # 3 s ≈ 7 time constants A2/A3
    reference = sim.model.on_blocks_step_velocity(t, applied)  # (5.28), from controllers.model
    np.testing.assert_allclose(x[:, 2], reference, rtol=1e-4, atol=1e-4 * abs(reference[-1]))
    # and the position is its integral
    a2, a3, a4 = sim.model.params.a2_kg, sim.model.params.a3_ns_per_m, sim.model.params.a4_n_per_v
    tau = a2 / a3
    x_ref = (a4 / a3) * applied * (t - tau * (1 - np.exp(-t / tau)))
    np.testing.assert_allclose(x[:, 0], x_ref, rtol=1e-4, atol=1e-9)
    sim.close()


def _crossing_times(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Times of upward zero crossings of y(t), linearly interpolated."""
    idx = np.nonzero((y[:-1] < 0) & (y[1:] >= 0))[0]
    return t[idx] - y[idx] * (t[idx + 1] - t[idx]) / (y[idx + 1] - y[idx])


@pytest.mark.parametrize(
    "lock",
    [
        ["sim.plant.a1_kg=1e9", "sim.friction.enabled=false"],  # a cart too heavy to move
        ["sim.friction.static_pos_n=1e6", "sim.friction.static_neg_n=1e6"],  # held by static friction
    ],
    ids=["heavy-cart", "stuck-cart"],
)
def test_hanging_pendulum_period_matches_linearised_model(lock: list[str]) -> None:
    amplitude = 0.02  # rad about hanging: the amplitude correction (1 + θ0²/16) is 2.5e-5
    sim = make_sim([*lock, f"sim.initial.pendulum_angle_rad={math.pi + amplitude}"])
    sim.configure(period_s=1 / 1000)
    t, x = run_ticks(sim, 8000)
    crossings = _crossing_times(t, x[:, 1] - math.pi)
    assert len(crossings) >= 4
    period = float(np.mean(np.diff(crossings)))
    p = sim.model.params
    linear_period = 2 * math.pi * math.sqrt(p.pendulum_inertia_kgm2 / (p.half_ml * p.gravity_mps2))
    assert period == pytest.approx(linear_period, rel=5e-3)
    assert period == pytest.approx(linear_period, rel=1e-4)  # what the integrator actually delivers
    assert np.max(np.abs(x[:, 0])) < 1e-9  # the cart did not move


def test_energy_is_conserved_without_damping_and_friction() -> None:
    sim = make_sim(
        [
            "sim.plant.a3_ns_per_m=0",
            "sim.friction.enabled=false",
            "sim.initial.pendulum_angle_rad=2.5",  # a large swing through hanging
            "sim.initial.cart_velocity_mps=0.3",
            "sim.initial.pendulum_rate_radps=-1.0",
        ]
    )
    sim.configure(period_s=1 / 400)
    e0 = sim.model.energy_j(sim.true_state)
    _, x = run_ticks(sim, 4000)  # 10 s
    energies = np.array([sim.model.energy_j(s) for s in x])
    drift = np.max(np.abs(energies - e0)) / abs(e0)
    assert drift < 1e-6
    # the motion is not trivial: the pendulum swings ±0.64 rad about hanging and the cart moves
    assert np.ptp(x[:, 1]) > 1.2
    assert np.ptp(x[:, 0]) > 0.1


@pytest.mark.parametrize("config_name", ["lab-cart.toml", "chapter3-cart.toml"])
def test_frictionless_motion_matches_solve_ivp_on_the_model(config_name: str) -> None:
    """Under a held input the plant follows model.dynamics integrated by scipy (DOP853)."""
    path = str(config_dir() / config_name)
    initial = ["sim.initial.pendulum_angle_rad=0.3", "sim.initial.pendulum_rate_radps=-0.5"]
    sim = make_sim(["sim.friction.enabled=false", *initial], path)
    sim.configure(period_s=0.01)
    sim.arm()
    sim.read()
    u = 1.5 if sim.sim.plant.input == "voltage" else 4.0
    sim.write(u)
    u_applied = sim.motor_force_n / sim.model.params.a4_n_per_v
    t, x = run_ticks(sim, 150)
    model = CartPendulumModel.from_config(sim.sim.plant)
    ref = solve_ivp(
        model.dynamics,
        (0.0, t[-1]),
        initial_state(sim.sim),
        args=(u_applied,),
        method="DOP853",
        t_eval=t,
        rtol=1e-12,
        atol=1e-12,
    )
    np.testing.assert_allclose(x, ref.y.T, rtol=0, atol=1e-8)
    sim.close()


def test_a_write_is_held_over_the_next_period_only() -> None:
    """Zero-order hold: a command written after read k acts on [t_k, t_k+1] and not before."""
    sim = make_sim(["sim.friction.enabled=false"])
    sim.configure(period_s=0.01, on_blocks=True)
    sim.arm()
    s0 = sim.read()
    assert (s0.t_ns, s0.seq) == (0, 0)
    sim.read()
    assert sim.true_state[2] == 0.0  # nothing written yet
    sim.write(3.0)
    s2 = sim.read()
    assert (s2.t_ns, s2.seq) == (20_000_000, 2)
    expected = sim.model.on_blocks_step_velocity(np.array([0.02]), sim.applied_volts, t0_s=0.01)[0]
    assert sim.true_state[2] == pytest.approx(expected, rel=1e-9)
    sim.close()


def test_on_blocks_needs_a_drive_inertia() -> None:
    sim = make_sim(path=str(config_dir() / "chapter3-cart.toml"))
    with pytest.raises(ConfigError, match=r"a2_kg"):
        sim.configure(period_s=0.001, on_blocks=True)
    with pytest.raises(ConfigError, match=r"a2_kg"):
        make_sim(["sim.on_blocks=true"], str(config_dir() / "chapter3-cart.toml"))


def test_on_blocks_from_the_config_locks_the_pendulum() -> None:
    sim = make_sim(["sim.on_blocks=true", "sim.initial.pendulum_angle_rad=0.2"])
    sim.configure(period_s=0.0025)  # the config's on_blocks holds even when configure does not ask
    assert sim.on_blocks
    sim.arm()
    first = sim.read()
    sim.write(5.0)
    _, x = run_ticks(sim, 400)
    last = sim.read()
    assert last.status & StatusFlags.ON_BLOCKS
    assert last.counts[1] == first.counts[1]  # locked
    assert np.all(x[:, 1] == 0.2) and np.all(x[:, 3] == 0.0)
    assert x[-1, 0] > 0.1  # the drive turned
    sim.close()


def test_true_plant_is_sim_plant_not_rig_plant() -> None:
    cfg: LabConfig = load_config(overrides=["sim.plant.a3_ns_per_m=13.0", "sim.friction.enabled=false"])
    sim = SimBackend.from_setup(backend_setup(cfg))
    sim.configure(period_s=0.0025, on_blocks=True)
    sim.arm()
    sim.read()
    sim.write(3.0)
    run_ticks(sim, 2000)
    steady = sim.true_state[2]
    assert steady == pytest.approx(cfg.sim.plant.a4_n_per_v * sim.applied_volts / 13.0, rel=1e-4)
    assert cfg.rig.plant.a3_ns_per_m != 13.0
    sim.close()
