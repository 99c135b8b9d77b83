"""Rig models as plugins: the registry, consistency checks, the schema rule, old logs, exact-state runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from pinned import THESIS

from labd.assembly import build_law, build_observer_for, rig_model, schema_for
from labd.config import backend_setup, config_dir, load_config
from labd.core.errors import ConfigError
from labd.loopproc import run_in_process
from labd.replay import logged_config, rerun
from labd.runs import RunSpec, RunState
from labd.simulate import simulate
from logs.reader import open_log
from rigs.base import Axis, AxisKind, Input, check_rig
from rigs.cart import IdealCartRig, LabCartRig
from rigs.registry import available_rigs, rig_class

DATA = Path(__file__).parent / "data"
OLD_LAB_LOG = DATA / "lab-cart-c36f5ce.mcap"
OLD_CH3_LOG = DATA / "chapter3-cart-c36f5ce.mcap"


def test_the_carts_are_registered_and_an_unknown_rig_is_refused_in_one_line() -> None:
    assert {"lab-cart", "ideal-cart"} <= set(available_rigs())
    assert rig_class("lab-cart") is LabCartRig and rig_class("ideal-cart") is IdealCartRig
    with pytest.raises(ConfigError, match=r"rig.model: unknown rig 'nope'; available: .*lab-cart"):
        load_config(overrides=["rig.model=nope"])


def test_configs_select_their_rigs_and_blocks_are_validated_by_the_rig() -> None:
    assert rig_model(load_config()).name == "lab-cart"
    ch3 = load_config(config_dir() / "chapter3-cart.toml")
    assert rig_model(ch3).name == "ideal-cart" and ch3.rig.plant.a4_n_per_v == 1.0
    with pytest.raises(ConfigError, match=r"rig\.plant\.a4_n_per_v: -1 is not > 0 \(N/V\)"):
        load_config(overrides=["rig.plant.a4_n_per_v=-1"])
    with pytest.raises(ConfigError, match=r"observer\.poles: has 2 values; rig lab-cart needs 2n = 4"):
        load_config(overrides=["observer.poles=[-1.0, -2.0]"])
    with pytest.raises(
        ConfigError, match=r"trajectory\.kind: 'figure_eight' is not a trajectory of rig lab-cart"
    ):
        load_config(overrides=['trajectory.kind="figure_eight"'])


class _BadRig(LabCartRig):
    name = "bad-rig"


def test_an_inconsistent_rig_plugin_is_refused_naming_the_rig_and_what_is_expected() -> None:
    class Unactuated(_BadRig):
        axes: ClassVar[tuple[Axis, ...]] = (
            Axis("theta", AxisKind.ANGULAR, False, "pendulum"),
            Axis("x", AxisKind.LINEAR, True, "cart"),
        )

    class Elsewhere(_BadRig):
        specified = ("y",)

    class WrongShape(_BadRig):
        def gravity_vector(self, q: Any) -> Any:
            return np.zeros(3)

    plant = load_config().rig.plant
    with pytest.raises(ConfigError, match=r"rig bad-rig: the 1 actuated axes must come first"):
        check_rig(Unactuated(plant))
    with pytest.raises(
        ConfigError, match=r"rig bad-rig: trajectory specifies axis 'y', which the rig does not"
    ):
        check_rig(Elsewhere(plant))
    with pytest.raises(ConfigError, match=r"rig bad-rig: G\(q\) has shape \(3,\), expected \(2,\)"):
        check_rig(WrongShape(plant))


def test_the_schema_rule_gives_the_cart_the_names_every_cart_log_has() -> None:
    old = open_log(OLD_LAB_LOG)
    new = schema_for(load_config(overrides=THESIS))
    assert new.fields == old.schema.fields  # names, order and types of the c36f5ce layout
    assert new.rig == "lab-cart" and new.applied == ("volts_applied",)
    assert new.counts == ("cart_counts", "pendulum_counts")


def test_the_rule_names_any_rig_from_its_axes() -> None:
    from types import SimpleNamespace

    from rigs.schema import control_fields

    wheel = SimpleNamespace(
        axes=(
            Axis("psi", AxisKind.ANGULAR, True, "roll"),
            Axis("theta", AxisKind.ANGULAR, True, "tilt"),
            Axis("phi", AxisKind.ANGULAR, False, "heading"),
        ),
        inputs=(Input("tau_psi_nm", "N·m", "psi", ""), Input("tau_theta_nm", "N·m", "theta", "")),
        n=3,
        m=2,
    )
    fields = control_fields(wheel)  # type: ignore[arg-type]
    assert fields[:3] == ("psi_rad", "theta_rad", "phi_rad")
    assert fields[3:5] == ("psi_hat_rad", "dpsi_hat_radps")
    assert fields[9:12] == ("psi_d_rad", "dpsi_d_radps", "ddpsi_d_radps2")
    assert fields[18:24] == ("kd11", "kd12", "kd13", "kd22", "kd23", "kd33")
    vectors = tuple(f for f in fields if f.split("_")[0] in ("u1", "u2", "f1", "f2"))
    assert vectors == ("u1_1", "u1_2", "u2", "f1_1", "f1_2", "f2_1", "f2_2")
    assert fields[-2:] == ("tau_psi_nm_cmd", "tau_theta_nm_cmd")


def test_logs_of_the_previous_version_open_and_rerun_bit_exactly(tmp_path: Path) -> None:
    """A log without a recorded design is designed again here (LAPACK/BLAS of this CPU): what does not
    depend on the design reruns bit for bit, the rest within rounding unless this machine's fingerprint
    matches the log's, where every field must be bit-exact."""
    for path, rig in ((OLD_LAB_LOG, "lab-cart"), (OLD_CH3_LOG, "ideal-cart")):
        log = open_log(path)
        assert log.rig == rig
        ticks = log.ticks()
        res = rerun(log)
        assert res.ticks == len(ticks) and res.stopped_early is None
        assert res.law_ticks == int(np.sum(ticks["fault"] == 0)) > 0  # the law ran on the logged ticks
        assert any(name.endswith("_cmd") for name in res.field_max_abs_diff)  # the commands are compared
        assert res.design == "recomputed" and "records no design" in res.design_note
        model = rig_model(logged_config(log))
        law = ticks["fault"] == 0
        independent = [(a.position_field, ticks["seq"] >= 0) for a in model.axes]  # from the logged counts
        independent += [(f, law) for a in model.axes if a.actuated for f in a.desired_fields]  # trajectory
        for name, rows in independent:
            assert np.array_equal(res.records[name][rows].view(np.uint64), ticks[name][rows].view(np.uint64))
        if res.exact_expected:  # the log's machine rounds as this one: nothing may differ
            assert res.exact, (res.first_mismatch_tick, res.field_max_abs_diff)
        else:
            worst = max(res.field_max_rel_diff, key=lambda k: res.field_max_rel_diff[k])
            assert res.field_max_rel_diff[worst] <= 1e-6, (worst, res.first_mismatch_tick)
            assert res.exact or res.first_mismatch_tick is not None
    out = subprocess.run(
        [sys.executable, "-m", "labd.cli", "logs", "info", str(OLD_LAB_LOG)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0 and "/tick" in out.stdout, out.stderr
    out = subprocess.run(
        [sys.executable, "-m", "labd.cli", "replay", "--rerun", "--json", str(OLD_LAB_LOG)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stdout + out.stderr  # bit-exact, or within rounding on a redesign
    said = json.loads(out.stdout)["rerun"]
    assert said["design"] == "recomputed" and "recomputed on this machine" in said["design_note"]
    assert said["exact"] or (said["within_rounding"] and not said["exact_expected"])


def test_a_new_log_carries_its_rig_and_schema_version(tmp_path: Path) -> None:
    result = run_in_process(load_config(), RunSpec(duration_s=0.5, realtime=False, out=tmp_path / "n.mcap"))
    assert result.state is RunState.DONE
    log = open_log(tmp_path / "n.mcap")
    md = log.run_metadata
    assert md["rig"] == "lab-cart" and md["tick_schema_version"] == "1"
    assert result.summary["rig"] == "lab-cart" and result.summary["tracking_axes"] == ["x"]
    design = json.loads(md["design"])  # beside observer_start: the design the run's parts were built to
    assert md["observer_start"] == "run-rates" and design["version"] == 1
    assert design["parts"]["observer"]["kind"] == "DisturbanceKalmanObserver"
    machine = json.loads(md["machine"])
    assert {"cpu_class", "blas", "numpy", "scipy"} <= set(machine) and machine["numpy"] == np.__version__
    res = rerun(log)
    assert res.exact and res.design == "recorded" and res.machine_differences == [] and res.exact_expected


def test_chapter3_config_through_labd_is_the_closed_loop_of_table_3_2_tick_for_tick(tmp_path: Path) -> None:
    """The thesis's Chapter 3 study through the product (exact states, the run's MCAP log) for 2 s: every
    control field and state the same, bit for bit, as the in-memory closed loop whose 80 s run reproduces
    Table 3.2 (test_dla_thesis.py); the log shows its start: δ (largest at t = 0), c1, c2 = c4."""
    cfg = load_config(config_dir() / "chapter3-cart.toml")
    result = run_in_process(cfg, RunSpec(realtime=False, out=tmp_path / "ch3.mcap", duration_s=2.0))
    assert result.state is RunState.DONE, result.summary.get("faults")
    ticks = open_log(tmp_path / "ch3.mcap").ticks()
    assert len(ticks) == 2000
    direct = simulate(cfg, duration_s=2.0, exact_states=True)
    np.testing.assert_array_equal(ticks["t_ns"] * 1e-9, direct.t_s)
    np.testing.assert_array_equal(ticks["x_m"], direct.x_m)
    np.testing.assert_array_equal(ticks["theta_rad"], direct.theta_rad)
    for name in direct.control_fields:
        np.testing.assert_array_equal(ticks[name], direct.field(name), err_msg=name)
    assert ticks["bound_delta"][0] == ticks["bound_delta"].max() == pytest.approx(23.3836, abs=5e-4)
    assert ticks["bound_c1"][0] == pytest.approx(100.0, rel=1e-3)
    assert ticks["bound_c2"][0] == pytest.approx(750.1, rel=1e-3)
    assert np.all(ticks["x_m"] == ticks["x_hat_m"])  # the law saw the plant's exact state
    assert rerun(open_log(tmp_path / "ch3.mcap")).exact


def test_exact_states_are_refused_on_a_backend_that_measures(tmp_path: Path) -> None:
    from hw.base import Backend, Clock, Sample, StatusFlags
    from labd.loop import LoopControl, RunRefused, execute_run
    from labd.runs import resolve_run
    from logs.ring import TickRing

    class Daq(Backend):
        name = "daq"

        @property
        def clock(self) -> Clock:
            return Clock.SIMULATED

        def _read(self) -> Sample:
            return Sample(0, 0, (0, 0), StatusFlags.OK)

        def _write(self, command: Any) -> None:
            pass

        def _close(self) -> None:
            pass

    cfg = load_config(overrides=["sim.exact_states=true"])
    run = resolve_run(cfg, RunSpec(duration_s=0.1, realtime=False, out=tmp_path / "x.mcap"))
    ring = TickRing.create(256, run.schema)
    try:
        refused = pytest.raises(RunRefused, match=r"sim\.exact_states: only the simulator")
        with Daq.from_setup(backend_setup(run.config)) as bk, refused:
            execute_run(run, bk, ring, LoopControl())
    finally:
        ring.close()
        ring.unlink()


def test_the_generic_observer_and_lqr_equal_the_carts_fast_ones() -> None:
    from controllers.linear import LqrStateFeedback
    from controllers.observer import LinearObserver

    cfg = load_config()
    rig = rig_model(cfg)
    period = 1 / 400
    luenberger = cfg.observer.model_copy(update={"kind": "luenberger"})
    fast = build_observer_for(rig, luenberger, cfg.rig.encoders, period)  # the cart's unrolled one
    a, b = rig.linearized()
    generic = LinearObserver(a, b, rig.measurement_matrix(), cfg.observer.poles, period)
    rng = np.random.default_rng(3)
    for _ in range(200):
        y, u = rng.normal(0, 0.01, 2).tolist(), rng.normal(0, 1, 1).tolist()
        np.testing.assert_allclose(fast.step(y, u), generic.step(y, u), rtol=0, atol=1e-12)
    lq = cfg.controller.lqr
    gen = LqrStateFeedback(a, b, lq.q_diag, lq.r, period, rig.specified_indices)
    cart = build_law(rig, "lqr", cfg.controller, period)  # the cart's own
    rec = [0.0] * 64
    for _ in range(50):
        q, dq = rng.normal(0, 0.05, 2).tolist(), rng.normal(0, 0.1, 2).tolist()
        desired = ((0.1,), (0.02,), (0.0,))
        assert gen.update(q, dq, desired, period, rec)[0] == pytest.approx(
            cart.update(q, dq, desired, period, rec)[0], abs=1e-9
        )


def test_the_generic_simulator_plant_matches_the_carts_numba_kernel() -> None:
    """The RK4 plant every other rig runs on, given the cart's model, follows the cart's own kernel."""
    from hw.sim_base import SimBackend, open_sim

    cfg = load_config(overrides=["sim.friction.enabled=false", "sim.initial.pendulum_angle_rad=0.05"])

    class GenericCart(LabCartRig):
        sim_kernel = ""  # force the generic path

    fast = SimBackend.from_setup(backend_setup(cfg))
    generic = open_sim(cfg.rig, cfg.sim, GenericCart(cfg.sim.plant), period_s=1 / cfg.loop.rate_hz)
    assert type(generic).__name__ == "RigSimBackend"
    for bk in (fast, generic):
        bk.configure(period_s=1e-3)
        bk.arm()
    for k in range(500):
        a, b = fast.read(), generic.read()
        v = 1.0 if k < 250 else -1.0
        fast.write(v)
        generic.write(v)
    np.testing.assert_allclose(fast.true_state, generic.true_state, rtol=0, atol=1e-6)
    assert abs(a.counts[0] - b.counts[0]) <= 1
    fast.close()
    generic.close()


def test_the_generic_simulators_undisturbed_step_is_its_split_step_without_a_push() -> None:
    """Without ``sim.disturbances`` the generic simulator integrates each period in one call; a
    schedule whose only push is 0 N·m takes the general path (interval split at its edges, force
    refreshed per piece): the same RK4 steps on the same force, so every sample is bit-identical."""
    from hw.sim_base import SimBackend

    base = ["sim.exact_states=false", "sim.encoders.noise_counts_std=0.5"]
    zero = 'sim.disturbances=[{axis="r", start_s=0.2, end_s=0.4, value=0.0}]'
    runs = []
    for extra in ([], [zero]):
        cfg = load_config(str(config_dir() / "ball-beam.toml"), overrides=[*base, *extra])
        with SimBackend.from_setup(backend_setup(cfg)) as bk:
            bk.configure(period_s=1e-3)
            bk.arm()
            out = []
            for k in range(600):
                s = bk.read()
                out.append((s.counts, s.status, bk.true_state.tolist()))
                bk.write([0.3 if k < 300 else -0.2])
            runs.append(out)
    assert runs[0] == runs[1]


def test_a_disturbance_on_the_carts_simulator_is_the_force_of_5_27() -> None:
    """``sim.disturbances`` on the lab cart, on blocks (5.27): A2 ẍ + A3 ẋ = F, so ẋ after a 0.2 s push of
    F newtons is (F/A3)(1 − e^(−A3·0.2/A2)); and the cart's kernel refuses a torque on the pendulum."""
    import math

    from hw.sim import SimBackend

    push = 'sim.disturbances=[{axis="x", start_s=0.0, end_s=0.2, value=5.0}]'
    cfg = load_config(overrides=["sim.friction.enabled=false", push])
    p = cfg.sim.plant
    with SimBackend.from_setup(backend_setup(cfg)) as bk:
        bk.configure(period_s=1e-3, on_blocks=True)
        bk.arm()
        for _ in range(201):
            bk.read()
            bk.write(0.0)
        expected = 5.0 / p.a3_ns_per_m * (1.0 - math.exp(-p.a3_ns_per_m * 0.2 / p.a2_kg))
        assert bk.true_state[2] == pytest.approx(expected, rel=1e-6)
    bad = load_config(overrides=['sim.disturbances=[{axis="theta", start_s=0.0, end_s=0.2, value=1.0}]'])
    with pytest.raises(ConfigError, match=r"sim\.disturbances: axis .theta.: the cart.s simulator"):
        SimBackend.from_setup(backend_setup(bad))
