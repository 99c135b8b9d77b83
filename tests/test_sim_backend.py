"""The simulator behind the backend interface: signal chain, encoders, clocks, delay and lifecycle."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hw.base import Clock, Lifecycle, StatusFlags
from hw.registry import open_backend
from hw.sim import SimBackend
from labd.config import backend_setup, config_dir, load_config
from labd.core.errors import ConfigError, HardwareError, LifecycleError
from rigs.cart.sensors import EncoderScale

LSB = 20.0 / 4096  # ±10 V, 12 bits


def make_sim(overrides: Sequence[str] = (), path: str | None = None) -> SimBackend:
    return SimBackend.from_setup(backend_setup(load_config(path, list(overrides))))


def armed_sim(
    overrides: Sequence[str] = (), *, on_blocks: bool = True, period_s: float = 0.0025
) -> SimBackend:
    sim = make_sim(overrides)
    sim.configure(period_s=period_s, on_blocks=on_blocks)
    sim.arm()
    sim.read()
    return sim


def test_registry_opens_the_simulator() -> None:
    sim = open_backend("sim", backend_setup(load_config()))
    assert isinstance(sim, SimBackend)
    assert sim.name == "sim" and sim.supports_on_blocks
    assert sim.clock is Clock.SIMULATED
    assert make_sim(["sim.clock=host"]).clock is Clock.HOST
    sim.close()


# --- DAQ and amplifier --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("volts", "daq", "saturated"),
    [
        (3.0, 614 * LSB, False),  # 3/LSB = 614.4 → code 614
        (-3.0, -614 * LSB, False),
        (1.0 * LSB * 0.49, 0.0, False),  # below half a step: 0 V
        (2.5 * LSB, 3 * LSB, False),  # halves round up
        (9.2, 1884 * LSB, False),  # 27.6 V at the motor, inside the 28 V supply
        (12.0, 2047 * LSB, True),  # DAQ range: the top code is 10 V − 1 LSB
        (-12.0, -10.0, True),
        (1e308, 2047 * LSB, True),  # absurd, but finite: clamped and flagged, not an overflow
    ],
)
def test_daq_quantisation_and_clamp(volts: float, daq: float, saturated: bool) -> None:
    sim = armed_sim()
    sim.write(volts)
    assert sim.applied_volts == daq  # exact: codes times the step
    assert sim.saturated is saturated
    assert bool(sim.read().status & StatusFlags.SATURATED) is saturated
    sim.close()


def test_amplifier_supply_saturation_is_visible() -> None:
    sim = armed_sim()
    a4 = sim.model.params.a4_n_per_v
    sim.write(9.0)  # 27 V: linear
    assert not sim.saturated
    assert sim.amplifier_output_v == pytest.approx(3 * sim.applied_volts)
    assert sim.motor_force_n == pytest.approx(a4 * sim.applied_volts)
    sim.write(9.6)  # 28.8 V asked of a 28 V amplifier
    assert sim.applied_volts == pytest.approx(9.6, abs=LSB / 2)  # the DAQ delivers it…
    assert sim.amplifier_output_v == 28.0  # …the amplifier clips it
    assert sim.motor_force_n == pytest.approx(a4 / 3 * 28.0)
    assert sim.saturated and sim.read().status & StatusFlags.SATURATED
    sim.write(-10.0)
    assert sim.amplifier_output_v == -28.0 and sim.saturated
    sim.write(1.0)
    assert not sim.saturated and not sim.read().status & StatusFlags.SATURATED
    sim.close()


def test_force_input_plant_takes_newtons() -> None:
    sim = make_sim(path=str(config_dir() / "chapter3-cart.toml"))
    sim.configure(period_s=0.001)
    sim.arm()
    sim.write(123.4)  # far beyond any DAQ range: newtons, no DAQ or amplifier in the way
    assert sim.motor_force_n == 123.4 and sim.applied_volts == 123.4 and not sim.saturated
    sim.close()


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "3 V"])
def test_bad_commands_are_refused_and_leave_zero_volts(bad: object) -> None:
    sim = armed_sim()
    sim.write(2.0)
    with pytest.raises(HardwareError, match="sim: write"):
        sim.write(bad)  # type: ignore[arg-type]
    assert sim.applied_volts == 0.0 and sim.motor_force_n == 0.0
    sim.close()


# --- encoders -----------------------------------------------------------------------------------------
def test_encoder_counts_are_floored_with_zero_and_grid_offset() -> None:
    sim = make_sim(
        [
            "rig.encoders.cart_zero_counts=1000",
            "rig.encoders.pendulum_zero_counts=-7",
            "sim.encoders.cart_offset_counts=0.25",
        ]
    )
    sim.configure(period_s=0.001)
    cases = [
        # (x m, θ rad, expected cart counts, expected pendulum counts)
        (0.0, 0.0, 1000, -7),
        (0.1234567, 2 * math.pi * 1000.3 / 4096, 1000 + math.floor(2469.134 + 0.25), -7 + 1000),
        (-1e-6, -1e-9, 1000 + math.floor(-0.02 + 0.25), -7 - 1),
        (-0.5 / 20000, 0.0, 1000 - 1, -7),  # −0.5 + 0.25 → −1
        (-0.25 / 20000 + 1e-12, 2 * math.pi * 2.0, 1000, -7 + 2 * 4096),  # continuous count, no wrap
        (0.33, -2 * math.pi * 0.5 / 4096, 1000 + 6600, -7 - 1),
    ]
    for x, th, cart, pend in cases:
        sim.set_state([x, th, 0.0, 0.0])
        s = sim.read()
        assert (s.counts[0], s.counts[1]) == (cart, pend)
        assert isinstance(s.counts[0], int) and isinstance(s.counts[1], int)


def test_encoder_quantisation_is_exact_against_integer_arithmetic() -> None:
    """Random positions placed a known fraction inside a count: the reading is that count, exactly."""
    sim = make_sim(["sim.encoders.pendulum_offset_counts=0.5"])  # pendulum rounds to nearest
    sim.configure(period_s=0.001)
    scale = EncoderScale.from_config(sim.rig.encoders)
    rng = np.random.default_rng(7)
    carts, pends = rng.integers(-9000, 9000, 200), rng.integers(-5000, 5000, 200)
    for n_cart, n_pend, frac in zip(carts, pends, rng.uniform(0.01, 0.99, 200), strict=True):
        x = (int(n_cart) + frac) / 20000.0
        th = (int(n_pend) + frac - 0.5) * 2 * math.pi / 4096  # after +0.5: n + frac
        sim.set_state([x, th, 0.0, 0.0])
        s = sim.read()
        assert s.counts[0] == n_cart
        assert s.counts[1] == n_pend
        assert abs(scale.cart_position_m(s.counts[0]) - x) < 1 / 20000
        assert abs(scale.pendulum_angle_rad(s.counts[1]) - th) <= 0.5 * 2 * math.pi / 4096


def test_encoder_noise_is_seeded() -> None:
    def counts(seed: int) -> np.ndarray:
        sim = make_sim(["sim.encoders.noise_counts_std=3.0", f"sim.encoders.seed={seed}"])
        sim.configure(period_s=0.001)
        sim.set_state([0.01, 0.0, 0.0, 0.0])  # 200 counts
        return np.array([sim.read().counts[0] for _ in range(2000)])

    a, b, c = counts(1), counts(1), counts(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.mean(a) == pytest.approx(200 - 0.5, abs=0.3)  # floor takes half a count on average
    assert np.std(a) == pytest.approx(math.sqrt(9 + 1 / 12), rel=0.08)  # noise plus quantisation


# --- clocks, sequence and delay ------------------------------------------------------------------------
def test_simulated_clock_timestamps_and_sequence() -> None:
    sim = make_sim()
    sim.configure(period_s=1 / 3000)
    samples = [sim.read() for _ in range(3001)]
    assert [s.seq for s in samples] == list(range(3001))
    assert samples[0].t_ns == 0
    assert samples[1].t_ns == 333_333 and samples[2].t_ns == 666_667
    assert samples[-1].t_ns == 1_000_000_000
    assert sim.time_s == pytest.approx(1.0)
    sim.configure(period_s=1 / 400)  # configure resets to t = 0 and the initial state
    assert sim.read().t_ns == 0 and sim.time_s == 0.0


def test_configure_resets_the_plant() -> None:
    sim = make_sim(["sim.initial.pendulum_angle_rad=0.1", "sim.initial.cart_position_m=0.05"])
    sim.configure(period_s=0.0025)
    for _ in range(200):
        sim.read()
    assert sim.true_state[1] > 0.2  # it fell
    sim.configure(period_s=0.0025)
    np.testing.assert_array_equal(sim.true_state, [0.05, 0.1, 0.0, 0.0])


def test_transport_delay_shifts_the_response_by_one_tick() -> None:
    def velocities(delay: int) -> tuple[np.ndarray, list[float]]:
        sim = armed_sim(["sim.friction.enabled=false", f"sim.transport_delay_ticks={delay}"])
        applied = []
        v = []
        for k in range(40):
            sim.write(3.0 if k < 20 else -1.0)
            applied.append(sim.applied_volts)
            sim.read()
            v.append(sim.true_state[2])
        return np.array(v), applied

    v0, applied0 = velocities(0)
    v1, applied1 = velocities(1)
    assert applied0[0] == 614 * LSB and applied1[0] == 0.0  # right after the write: not yet
    assert applied1[1] == 614 * LSB
    assert v1[0] == 0.0
    np.testing.assert_allclose(v1[1:], v0[:-1], rtol=1e-12, atol=1e-15)


def test_disarm_with_delay_zeroes_at_once() -> None:
    sim = armed_sim(["sim.transport_delay_ticks=1"])
    sim.write(5.0)
    sim.read()
    assert sim.applied_volts > 4.9
    sim.write(6.0)
    sim.disarm()
    assert sim.applied_volts == 0.0
    sim.read()
    assert sim.applied_volts == 0.0  # the delayed 6 V never arrives
    sim.close()


@pytest.mark.realtime
def test_host_clock_runs_in_real_time() -> None:
    sim = armed_sim(["sim.clock=host", "sim.friction.enabled=false"])
    sim.write(3.0)
    t_write = sim.time_s
    start = time.monotonic()
    time.sleep(0.3)
    s = sim.read()
    elapsed = time.monotonic() - start
    assert s.t_ns * 1e-9 == pytest.approx(sim.time_s, abs=1e-9)
    assert 0.3 <= sim.time_s - t_write <= elapsed + 0.05
    # the plant moved under the held 3 V as (5.28) says, for the time that really passed
    expected = sim.model.on_blocks_step_velocity(np.array([sim.time_s]), sim.applied_volts, t0_s=t_write)[0]
    assert sim.true_state[2] == pytest.approx(expected, rel=1e-6)
    later = sim.read()
    assert later.t_ns > s.t_ns and later.seq == s.seq + 1
    sim.close()


# --- lifecycle ------------------------------------------------------------------------------------------
def test_lifecycle_refuses_writes_unless_armed_and_leaves_zero_volts() -> None:
    sim = make_sim()
    sim.configure(period_s=0.0025, on_blocks=True)
    with pytest.raises(LifecycleError, match="not armed"):
        sim.write(1.0)
    sim.arm()
    sim.write(4.0)
    assert sim.read().status & StatusFlags.ARMED
    sim.disarm()
    assert sim.applied_volts == 0.0 and sim.motor_force_n == 0.0
    assert not sim.read().status & StatusFlags.ARMED
    with pytest.raises(LifecycleError):
        sim.write(1.0)
    with make_sim() as ctx:
        ctx.arm()
        ctx.write(2.0)
        assert ctx.applied_volts > 0
    assert ctx.state is Lifecycle.CLOSED and ctx.applied_volts == 0.0
    ctx.close()  # idempotent


def test_set_state_and_external_force_validate_their_input() -> None:
    sim = make_sim()
    with pytest.raises(ConfigError, match="4 finite numbers"):
        sim.set_state([0.0, 1.0])
    with pytest.raises(ConfigError, match="4 finite numbers"):
        sim.set_state([0.0, math.nan, 0.0, 0.0])
    with pytest.raises(ConfigError, match="newtons"):
        sim.external_force_n = math.inf
    sim.set_state([0.0, 0.0, 0.2, 0.0])
    assert not sim.stuck and sim.friction_mode == 1
    sim.set_state([0.0, 0.0, 0.0, 0.0])
    assert sim.stuck


def test_bad_sim_config_names_key_and_unit() -> None:
    with pytest.raises(ConfigError, match=r"sim\.internal_step_s: 0\.0 is not > 0 \(seconds"):
        load_config(overrides=["sim.internal_step_s=0.0"])
    with pytest.raises(ConfigError, match=r"sim\.friction\.static_pos_n: -1\.0 is not >= 0 \(newtons"):
        load_config(overrides=["sim.friction.static_pos_n=-1.0"])


def test_impossible_plant_and_period_are_config_errors() -> None:
    with pytest.raises(ConfigError, match=r"mass matrix is not positive definite"):
        # A1 carries the pendulum's mass (5.26); a small J makes det M(0) = (A1 + A2)·J − (m_p l/2)² < 0
        make_sim(["sim.plant.a1_kg=0.5", "sim.plant.a2_kg=0.0", "sim.plant.pendulum_inertia_kgm2=0.01"])
    sim = make_sim()
    for period in (math.inf, 100.0):
        with pytest.raises(ConfigError, match=r"sim: period_s .* is not <= 10 \(seconds\)"):
            sim.configure(period_s=period)


def test_a_diverged_plant_is_a_hardware_error_not_a_numpy_traceback() -> None:
    sim = make_sim(path=str(config_dir() / "chapter3-cart.toml"))
    sim.configure(period_s=0.001)
    sim.arm()
    sim.read()
    sim.write(1e308)  # newtons: the ideal-force cart takes what it is given
    with pytest.raises(HardwareError, match="diverged"):
        for _ in range(100):
            sim.read()
    sim.close()
    assert sim.motor_force_n == 0.0


@pytest.mark.realtime
def test_host_clock_transport_delay_is_one_period_of_real_time() -> None:
    sim = armed_sim(
        ["sim.clock=host", "sim.friction.enabled=false", "sim.transport_delay_ticks=1"], period_s=0.1
    )
    sim.write(3.0)
    t_write = sim.time_s
    assert sim.applied_volts == 0.0
    time.sleep(0.05)
    sim.read()
    if sim.time_s < t_write + 0.1:  # (a loaded machine may have slept past the delay)
        assert sim.true_state[2] == 0.0 and sim.applied_volts == 0.0
    time.sleep(0.2)
    sim.read()
    assert sim.applied_volts == 614 * LSB
    expected = sim.model.on_blocks_step_velocity(
        np.array([sim.time_s]), sim.applied_volts, t0_s=t_write + 0.1
    )
    assert sim.true_state[2] == pytest.approx(expected[0], rel=1e-6)
    sim.close()


_DEFAULT_CONFIG = load_config()


@settings(max_examples=200, deadline=None)
@given(st.floats(min_value=-1e6, max_value=1e6, allow_nan=False))
def test_signal_chain_properties(volts: float) -> None:
    """For any command: the DAC's nearest code, clamped; saturation flagged exactly when clipped."""
    sim = SimBackend.from_setup(backend_setup(_DEFAULT_CONFIG))
    sim.arm()
    sim.write(volts)
    top = 2047 * LSB
    clamped = min(max(volts, -10.0), top)
    assert abs(sim.applied_volts - clamped) <= LSB / 2 + 1e-12
    assert round(sim.applied_volts / LSB) * LSB == sim.applied_volts  # always a DAC code
    daq_clipped = volts >= top + LSB / 2 or volts < -10.0 - LSB / 2
    amp_clipped = abs(3 * sim.applied_volts) > 28.0
    assert sim.saturated is (daq_clipped or amp_clipped)
    assert abs(sim.amplifier_output_v) <= 28.0
    assert sim.motor_force_n == pytest.approx(sim.model.params.a4_n_per_v / 3 * sim.amplifier_output_v)
    sim.close()
