"""A log written before the EKF had its compiled tick reruns bit-exactly: the rerun runs the numpy EKF it
ran (a log without ``observer_kernels`` in its metadata), and a log with it the compiled one.

The ball and beam on its sensors (``observer.kind = "extended"``); the two EKF ticks round apart by about
1e-12, so a rerun through the other one would not be bit-exact, which the control case shows.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controllers.observer_extended import ExtendedObserver
from labd.assembly import OBSERVER_KERNELS, rig_model, sensors_section
from labd.config import config_dir, load_config
from labd.replay import rerun
from logs.reader import open_log


def _run(out: Path, *overrides: str) -> Path:
    sets = [arg for o in ("sim.exact_states=false", *overrides) for arg in ("--set", o)]
    done = subprocess.run(
        [sys.executable, "-m", "labd.cli", "run", "trajectory",
         "--config", str(config_dir() / "ball-beam.toml"), "--fast", "--duration", "1.5", "--json",
         "--out", str(out), *sets],
        capture_output=True, text=True, timeout=300, cwd=out.parent, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def numpy_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A log as the previous version wrote it: the numpy EKF, and no word of observer kernels."""
    return _run(tmp_path_factory.mktemp("ekf") / "numpy.mcap", "observer.extended.compiled=false")


def test_a_log_without_the_marker_reruns_the_numpy_ekf_bit_exactly(numpy_log: Path) -> None:
    log = open_log(numpy_log)
    del log.metadata["labd"][OBSERVER_KERNELS]  # as a log written before the compiled EKF
    res = rerun(log)
    assert res.exact and res.law_ticks > 0, res.field_max_abs_diff


def _the_two_ekfs_round_apart(log_path: Path) -> bool:
    """The premise of the control, checked on its own: the numpy and the compiled EKF, stepped side by
    side over the log's measured positions and commanded torques from one start, give estimates that are
    not all bit-identical. Which operations round apart depends on the CPU and its BLAS kernels: on some
    machines the two agree over the whole log, and there a rerun cannot tell them apart."""
    cfg = load_config(str(config_dir() / "ball-beam.toml"), overrides=["sim.exact_states=false"])
    rig = rig_model(cfg)
    scales = rig.sensor_scales(sensors_section(cfg))
    period_s = 1.0 / cfg.loop.rate_hz
    settings = cfg.observer.extended
    ekfs = [
        ExtendedObserver.for_rig(rig, scales, period_s, settings.model_copy(update={"compiled": c}))
        for c in (False, True)
    ]
    assert [e.compiled for e in ekfs] == [False, True]
    ticks = open_log(log_path).ticks()
    measured = np.stack([ticks[rig.axes[i].position_field] for i in rig.measured_axes], axis=1)
    torque = ticks[f"{rig.inputs[0].name}_applied"]
    start = [*measured[0], *[0.0] * (2 * rig.n - len(measured[0]))]
    for e in ekfs:
        e.initialize(start)
    for q, u in zip(measured.tolist(), torque.tolist(), strict=True):
        if ekfs[0].step(q, [u]) != ekfs[1].step(q, [u]):
            return True
    return False


def test_the_same_log_rerun_through_the_compiled_ekf_is_not_bit_exact(numpy_log: Path) -> None:
    """The control: through the compiled EKF the estimates round differently (so the marker matters),
    wherever the two EKFs round apart at all."""
    log = open_log(numpy_log)
    del log.metadata["labd"][OBSERVER_KERNELS]
    res = rerun(log, ["observer.extended.compiled=true"])
    assert res.max_abs_diff < 1e-6, res.field_max_abs_diff
    if not _the_two_ekfs_round_apart(numpy_log):
        pytest.skip("on this CPU the numpy and the compiled EKF round alike over this log")
    assert not res.exact, res.field_max_abs_diff


def test_a_log_of_the_compiled_ekf_says_so_and_reruns_bit_exactly(tmp_path: Path) -> None:
    log = open_log(_run(tmp_path / "compiled.mcap"))
    assert log.run_metadata[OBSERVER_KERNELS] == "extended"
    assert rerun(log).exact
