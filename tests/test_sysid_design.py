"""Bad identification requests are refused before anything moves; designs are plain data."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path
from typing import ClassVar

import pytest

import hw.registry
from hw.base import Backend, Clock, Sample, StatusFlags
from labd.cli import main
from labd.config import load_config
from labd.core.errors import ConfigError
from labd.runkinds.sysid import plan_test
from sysid.design import FrictionTestDesign, StepTestDesign


class NoBlocksBackend(Backend):
    """A third-party rig without an on-blocks mode (registered by name for these tests)."""

    name: ClassVar[str] = "noblocks"
    supports_on_blocks: ClassVar[bool] = False
    opened: ClassVar[int] = 0

    def __init__(self, *, period_s: float) -> None:  # pragma: no cover - must never be opened here
        type(self).opened += 1
        super().__init__(period_s=period_s)

    @property
    def clock(self) -> Clock:  # pragma: no cover
        return Clock.HOST

    def _read(self) -> Sample:  # pragma: no cover
        return Sample(0, 0, (0, 0), StatusFlags.OK)

    def _write(self, volts: float) -> None:  # pragma: no cover
        raise AssertionError("nothing may move")

    def _close(self) -> None:  # pragma: no cover
        pass


@pytest.fixture
def noblocks(monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.setitem(hw.registry.BUILTIN_BACKENDS, "noblocks", f"{__name__}:NoBlocksBackend")
    return "noblocks"


def cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    return code, err.getvalue()


def test_the_default_series_is_the_thesis_steps_at_the_motor_both_ways() -> None:
    cfg = load_config()
    design = StepTestDesign.from_config(cfg.sysid.step)
    # DAQ volts × amplifier gain 3 = the thesis's 3, 6, 9, 12 V steps
    assert [abs(v) * cfg.sim.amplifier.gain for v in design.series_v()[::2]] == [3.0, 6.0, 9.0, 12.0]
    assert design.series_v() == [1.0, -1.0, 2.0, -2.0, 3.0, -3.0, 4.0, -4.0]
    segs = design.segments()
    assert segs[0] == (0.5, 0.0, 0.0) and segs[1] == (3.0, 1.0, 1.0) and segs[2] == (2.0, 0.0, 0.0)
    assert design.duration_s == pytest.approx(0.5 + 8 * 5.0)


def test_friction_design_ramps_up_and_down_each_way() -> None:
    design = FrictionTestDesign(peak_volts=1.5, ramp_s=4.0, rest_s=1.0)
    assert design.segments()[1:4] == [(4.0, 0.0, 1.5), (4.0, 1.5, 0.0), (1.0, 0.0, 0.0)]
    assert design.series_v() == [1.5, -1.5]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--volts", "3,6,9,12"], r"12 V is outside the DAQ range ±10 V"),
        (["--volts", "1,0"], r"0.0 is not a step"),
        (["--repeat", "0"], r"repeat: 0 is not >= 1"),
        (["--duration-each", "-1"], r"duration_each_s: -1.0 is not > 0"),
    ],
)
def test_bad_step_input_is_refused_before_anything_moves(
    tmp_path: Path, argv: list[str], message: str
) -> None:
    code, err = cli(["sysid", "step", "--out", str(tmp_path / "runs"), *argv])
    assert code == 2
    assert re.search(message, err), err
    assert not (tmp_path / "runs").exists()  # no run was started, no log opened


def test_bad_friction_input_is_refused(tmp_path: Path) -> None:
    code, err = cli(["sysid", "friction", "--peak-volts", "11", "--out", str(tmp_path)])
    assert code == 2 and "outside the DAQ range" in err
    with pytest.raises(ConfigError, match="repeat"):
        FrictionTestDesign(repeat=0).validate(10.0)


def test_a_backend_without_on_blocks_is_refused_before_it_is_opened(noblocks: str, tmp_path: Path) -> None:
    code, err = cli(["sysid", "step", "--backend", noblocks, "--on-blocks", "--out", str(tmp_path)])
    assert code == 2 and "cannot do on-blocks runs" in err
    assert NoBlocksBackend.opened == 0


def test_a_real_rig_needs_the_on_blocks_confirmation() -> None:
    cfg = load_config()
    design = StepTestDesign.from_config(cfg.sysid.step)
    with pytest.raises(ConfigError, match="--on-blocks"):
        plan_test(cfg, design, backend="can")
    plan = plan_test(cfg, design, backend="can", on_blocks_confirmed=True)
    assert plan.spec.on_blocks and plan.spec.kind == "sysid_step"
    assert plan.spec.profile is not None and plan.spec.profile.max_abs_volts == 4.0


def test_the_simulator_needs_no_confirmation_and_goes_on_blocks_itself() -> None:
    cfg = load_config()
    plan = plan_test(cfg, FrictionTestDesign.from_config(cfg.sysid.friction))
    assert plan.backend == "sim" and plan.spec.on_blocks and plan.kind == "friction_ramp"
    assert plan.spec.profile is not None
    assert plan.spec.profile.volts_at(0.5 + 8.0) == pytest.approx(2.0)  # the top of the first ramp
