"""The supervisor on the ball and beam and on the ideal (Chapter 3) cart, at 400 Hz with the sensors and
the observer in the loop, through the real loop: the LQR fallback holds the shipped trajectory, the LQR
as a plugin is never taken over, and the misbehaving plugins in real-time isolated runs end done with no
safety fault and no more late ticks than the same run without them. Where no certificate exists (the
rolling wheel) or the run starts outside it (the Chapter 3 cart's pendulum at 15 rad/s), a plugin run
is refused before arming, in one line."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from plugin_support import MISBEHAVING_LAWS, example_plugins_installed

from controllers import registry
from controllers.simplex import Mode, Reason
from labd.assembly import build_pipeline, rig_model
from labd.cli import main
from labd.config import config_dir, load_config
from labd.core.errors import ConfigError
from labd.loopproc import run_in_process
from labd.runs import RunSpec
from logs.reader import open_log

pytestmark = pytest.mark.slow

RATE_HZ = 400.0
#: the rigs, each at 400 Hz with sensors and observer; the Chapter 3 cart starts at rest (from its
#: thesis start, θ̇(0) = 15 rad/s, no certificate holds: tested below)
RIGS = {
    "ball-beam": ["sim.exact_states=false"],
    "chapter3-cart": [
        "sim.exact_states=false",
        "sim.initial.pendulum_rate_radps=0.0",
        "observer.initial_rates=[0.0, 0.0]",
    ],
}
#: (rig, the tracked axis and its safety limit, the unactuated axis, the input field)
AXES = {
    "ball-beam": ("r", "theta", "torque_nm"),
    "chapter3-cart": ("x", "theta", "force_n"),
}


@pytest.fixture(scope="module")
def laws(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    tmp = tmp_path_factory.mktemp("rigs")
    with example_plugins_installed(tmp):
        path = tmp / "laws.py"
        path.write_text(MISBEHAVING_LAWS)
        yield path


def _config(rig: str, tmp: Path, *extra: str) -> object:
    return load_config(
        config_dir() / f"{rig}.toml",
        overrides=[f"log.dir='{tmp}'", f"loop.rate_hz={RATE_HZ}", *RIGS[rig], *extra],
    )


def _run(
    rig: str, kind: str, tmp: Path, duration_s: float, *overrides: str, realtime: bool = False
) -> tuple[dict, np.ndarray]:
    extra = ("sim.clock='host'",) if realtime else ()
    spec = RunSpec(kind="trajectory", controller=kind, duration_s=duration_s, realtime=realtime)
    result = run_in_process(_config(rig, tmp, *extra, *overrides), spec, "sim")  # type: ignore[arg-type]
    return result.summary, open_log(result.log_path).ticks()


def _field(ticks: np.ndarray, prefix: str) -> np.ndarray:
    names = [n for n in ticks.dtype.names if n.startswith(prefix)]
    assert len(names) == 1, names
    return np.asarray(ticks[names[0]])


@pytest.mark.long
@pytest.mark.parametrize("rig", list(RIGS))
def test_the_lqr_plugin_tracks_bit_identically_to_the_built_in_and_is_never_taken_over_in_60_s(
    laws: Path, tmp_path: Path, rig: str
) -> None:
    built_in, ticks_b = _run(rig, "lqr", tmp_path / "b", 60.0)
    plugin, ticks_p = _run(rig, "lqr-plugin", tmp_path / "p", 60.0)
    assert built_in["status"] == plugin["status"] == "done", (built_in, plugin)
    assert built_in["faults"] == plugin["faults"] == []
    assert len(ticks_p) == len(ticks_b) == 24_000
    tracked, unactuated, u = AXES[rig]
    for name in (f"{tracked}_m", f"{unactuated}_rad", f"{u}_applied"):
        if name in ticks_b.dtype.names:
            np.testing.assert_array_equal(ticks_p[name], ticks_b[name])
    assert not ticks_p["supervisor_mode"].any() and not ticks_p["supervisor_reason"].any()
    # the fallback alone holds the trajectory: the ball never nears the beam's end (it did at 8–10 s
    # before the LQR held the ball's weight), the tracking error a few millimetres
    assert built_in["rms_tracking_error_m"] < 0.01, built_in


@pytest.fixture(scope="module")
def baselines(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], tuple[dict, np.ndarray]]:
    """Each rig's real-time run with the built-in LQR, once a module: the late ticks to compare with."""
    done: dict[str, tuple[dict, np.ndarray]] = {}

    def baseline(rig: str) -> tuple[dict, np.ndarray]:
        if rig not in done:
            done[rig] = _run(rig, "lqr", tmp_path_factory.mktemp("base"), 3.0, realtime=True)
        return done[rig]

    return baseline


@pytest.mark.realtime  # paced by the host clock: alone on the machine, as a rig's loop would be
@pytest.mark.parametrize("rig", list(RIGS))
@pytest.mark.parametrize(
    ("law", "t_bad", "reason"),
    [
        ("Flipped", None, Reason.CERTIFICATE),
        ("RaisesAfter2s", 2.0, Reason.RAISED),
        ("NanAfter1s", 1.0, Reason.NON_FINITE),
        ("TwiceTheLimit", 1.0, Reason.OUT_OF_RANGE),
        ("StallsOnce", 1.0, Reason.LATE),
        ("KillsItself", 1.0, Reason.DEAD),
    ],
)
def test_a_misbehaving_isolated_plugin_in_real_time_on_the_rig_ends_done_with_the_rig_safe(
    laws: Path,
    baselines: Callable[[str], tuple[dict, np.ndarray]],
    tmp_path: Path,
    rig: str,
    law: str,
    t_bad: float | None,
    reason: Reason,
) -> None:
    kind = registry.load_file(f"{laws}:{law}")
    # the flipped law is the certificate's case: in the loop's own process, so that no late answer (a
    # stall of the VM's other CPU) hands the rig to the fallback before the certificate has spoken
    extra = ("supervisor.isolation='none'",) if reason is Reason.CERTIFICATE else ()
    summary, ticks = _run(rig, kind, tmp_path / "law", 3.0, *extra, realtime=True)
    baseline, ticks0 = baselines(rig)
    assert summary["status"] == "done" and summary["faults"] == [], summary["faults"]  # no fault latches
    assert baseline["status"] == "done", baseline["faults"]
    cfg = _config(rig, tmp_path)
    tracked, unactuated, u = AXES[rig]
    limits = {s.axis: s.limit for s in _limits(cfg)}
    reach = float(np.abs(_field(ticks, f"{tracked}_d_")).max())
    # the tracked axis within half of the room the trajectory leaves it (the ball's reference itself
    # goes to 0.3 m of the beam's 0.5 m), the unactuated (or, on the ball and beam, the beam) within half
    err = np.abs(_field(ticks, f"{tracked}_m") - _field(ticks, f"{tracked}_d_"))
    assert err.max() <= 0.5 * (limits[tracked] - reach), err.max()
    assert np.abs(ticks[f"{unactuated}_rad"]).max() <= 0.5 * limits[unactuated]
    assert np.abs(ticks[f"{u}_applied"]).max() <= cfg.safety.max_volts  # type: ignore[attr-defined]
    mode, why = ticks["supervisor_mode"], ticks["supervisor_reason"]
    assert (why == reason).any()
    if t_bad is not None:
        t = ticks["t_ns"] * 1e-9
        k_bad = int(np.argmax(t >= t_bad - 1e-9))
        # the fallback acts on the tick where the problem appears (late if, loaded, the answer missed its
        # deadline on that very tick, or a dying process was not yet gone)
        assert mode[k_bad] == Mode.FALLBACK and why[k_bad] in (reason, Reason.LATE)
        # before it only a late answer (a loaded machine), and the dwell after one, is the fallback's
        assert set(np.unique(why[:k_bad][mode[:k_bad] == Mode.FALLBACK])) <= {Reason.LATE, Reason.DWELL}
        if reason is not Reason.LATE:
            assert (mode[k_bad:] == Mode.FALLBACK).all()
    # no more late ticks than the same run without the plugin: the loop never waits past the deadline.
    # Tolerance for the shared machine: 0.5 % of the ticks (6 of 1200) over the baseline run's count
    half = 0.5e9 / RATE_HZ
    late, late0 = int((ticks["lateness_ns"] > half).sum()), int((ticks0["lateness_ns"] > half).sum())
    assert late <= late0 + max(6, len(ticks) // 200), (late, late0)
    assert ticks["control_ns"].max() < 15_000_000  # never near the 20 ms stall


def _limits(cfg: object) -> list:
    return rig_model(cfg).safety_limits(cfg.safety, balancing=True)  # type: ignore[arg-type,attr-defined]


#: a plugin for any rig: no command at all
IDLE_LAW = """
from controllers.plugin import ControllerPlugin


class Idle(ControllerPlugin):
    name = "idle"

    def command(self, t_s, q, dq, desired):
        return [0.0] * self.rig.m
"""


def test_a_plugin_on_the_rolling_wheel_is_refused_before_arming_naming_why(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    law = tmp_path / "idle.py"
    law.write_text(IDLE_LAW)
    wheel = str(config_dir() / "rolling-wheel.toml")
    rc = main(
        ["run", "trajectory", "--config", wheel, "--controller", f"{law}:Idle", "--fast",
         "--duration", "1", "--set", f"log.dir='{tmp_path}'"]
    )  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "Traceback" not in err
    assert "supervisor: no certificate" in err and "not stabilisable" in err
    assert "phi rate" in err  # at rest no input moves the wheel's rolling rate: its linearisation says so
    assert "rig rolling-wheel" in err and "supervisor.enabled = false" in err
    assert not list(tmp_path.rglob("*.mcap"))  # nothing ran


def test_a_supervised_run_that_starts_outside_the_certificate_is_refused_in_one_line(
    laws: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ch3 = str(config_dir() / "chapter3-cart.toml")
    rc = main(
        ["run", "trajectory", "--config", ch3, "--controller", "lqr-plugin", "--fast", "--duration", "1",
         "--set", f"log.dir='{tmp_path}'", "--set", "sim.exact_states=false",
         "--set", f"loop.rate_hz={RATE_HZ}"]
    )  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err
    assert "supervisor: the run starts outside the certificate" in err
    assert "sim.initial.pendulum_rate_radps = 15 rad/s" in err and "supervisor.enabled = false" in err


@pytest.mark.parametrize("rig", ["lab-cart", "ball-beam"])
def test_the_dla_fallback_is_refused_in_one_line_saying_why(tmp_path: Path, rig: str) -> None:
    cfg = load_config(
        config_dir() / f"{rig}.toml", overrides=["supervisor.enabled=true", 'supervisor.fallback="dla"']
    )
    with pytest.raises(ConfigError) as err:
        build_pipeline(cfg)
    text = str(err.value)
    assert "\n" not in text and text.startswith("supervisor.fallback: 'dla': no certificate")
    assert f"on rig {rig}" in text and "use fallback = 'lqr'" in text
