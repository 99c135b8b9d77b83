"""End to end: a fast sim run through `labd run trajectory`, then `labd replay` on its log.

The run is real (the simulator's physics, the real loop, the writer process); the rerun rebuilds the
controller from the logged config and must reproduce every logged controller output bit for bit.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from labd.assembly import schema_for
from labd.cli import main as labd_main
from labd.config import load_config
from labd.replay import rerun
from logs.reader import open_log

DURATION_S = 3.0
RATE_HZ = 400.0


@pytest.fixture(scope="module")
def run_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("run") / "run.mcap"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = labd_main(
            [
                "run",
                "trajectory",
                "--fast",
                "--duration",
                str(DURATION_S),
                "--rate",
                str(RATE_HZ),
                "--out",
                str(out),
                "--json",
            ]
        )
    assert code == 0
    summary = json.loads(buf.getvalue().strip().splitlines()[-1])
    return out, summary


def test_a_fast_sim_run_logs_every_tick_readable_by_the_plain_mcap_reader(run_log: tuple[Path, dict]) -> None:
    path, summary = run_log
    n = round(DURATION_S * RATE_HZ)
    assert summary["ticks"] == summary["ticks_logged"] == n
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        msgs = [m for _, _, _, m in reader.iter_decoded_messages(topics=["/tick"])]
    assert len(msgs) == n
    assert [m.seq for m in msgs] == list(range(msgs[0].seq, msgs[0].seq + n))
    # the physics made it into the file: the cart followed the trajectory within the run's error
    err = np.array([m.x_m - m.x_d_m for m in msgs])
    assert np.sqrt(np.mean(err**2)) == pytest.approx(summary["rms_tracking_error_m"], rel=1e-9)
    log = open_log(path)
    assert log.summary["ticks_logged"] == n
    assert log.config["loop"]["rate_hz"] == RATE_HZ
    assert log.params is not None  # the model constants in use, from the run's rig.plant
    assert log.params["pendulum_mass_kg"] == log.config["rig"]["plant"]["pendulum_mass_kg"]


def test_rerun_without_changes_is_bit_exact(
    run_log: tuple[Path, dict], capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = run_log
    assert labd_main(["replay", str(path), "--rerun", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    r = out["rerun"]
    assert r["exact"] is True and r["max_abs_diff"] == 0.0
    assert r["ticks"] == out["ticks"] == round(DURATION_S * RATE_HZ)
    assert r["law_ticks"] == r["ticks"]
    # every control field of the shipped default's layout (z_I and d̂ included) is compared
    assert set(r["field_max_abs_diff"]) == set(schema_for(load_config()).control_fields)
    assert out["summary"]["status"] == "done"


def test_rerun_with_other_constants_shows_what_the_controller_would_have_commanded(
    run_log: tuple[Path, dict], capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = run_log
    log = open_log(path)
    res = rerun(log, ["controller.dla.gamma=2.0"])
    assert not res.exact and res.first_mismatch_tick is not None
    # the measurements are the logged ones; the observer is driven by the logged volts less V_ff, which
    # follows the law's command only at standstill (antistiction.standstill_knee_v): its estimates barely move
    for name in ("x_m", "theta_rad"):
        assert res.field_max_abs_diff[name] == 0.0
    assert res.field_max_abs_diff["x_hat_m"] < 1e-4 and res.field_max_abs_diff["dx_hat_mps"] < 1e-2
    change = res.volts_cmd_change(log.ticks())
    assert change["max_abs_v"] > 1e-3
    assert labd_main(["replay", str(path), "--set", "controller.dla.gamma=2.0"]) == 0
    text = capsys.readouterr().out
    assert "would have commanded" in text
    # a bad override is a config error naming the key, not a traceback
    assert labd_main(["replay", str(path), "--set", "controller.dla.gamma=-1"]) == 2
    assert "controller.dla.gamma" in capsys.readouterr().err


def test_csv_export_holds_every_tick_field_exactly(run_log: tuple[Path, dict], tmp_path: Path) -> None:
    path, _ = run_log
    out = tmp_path / "ticks.csv"
    assert labd_main(["replay", str(path), "--csv", str(out), "--json"]) == 0
    ticks = open_log(path).ticks()
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    names = schema_for(load_config()).names  # the shipped default's layout
    assert tuple(rows[0]) == names
    assert len(rows) - 1 == len(ticks)
    for k in (0, len(ticks) // 2, len(ticks) - 1):
        for j, name in enumerate(names):
            assert float(rows[k + 1][j]) == float(ticks[name][k]) or np.isnan(ticks[name][k])


def test_plots_are_written_as_png(run_log: tuple[Path, dict], tmp_path: Path) -> None:
    import matplotlib.image

    path, _ = run_log
    out_dir = tmp_path / "plots"
    assert labd_main(["replay", str(path), "--plots", str(out_dir), "--json"]) == 0
    names = sorted(p.name for p in out_dir.iterdir())
    assert names == ["cart.png", "lateness.png", "pendulum.png", "sliding.png", "volts.png"]
    for name in names:
        img = matplotlib.image.imread(out_dir / name)
        assert img.shape[0] > 400 and img.shape[1] > 800
        assert img[..., :3].std() > 0.05  # not a blank canvas


def test_replay_of_a_truncated_log_points_to_recover(
    run_log: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = run_log
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert labd_main(["replay", str(cut)]) == 2
    err = capsys.readouterr().err
    assert "truncated" in err and "labd logs recover" in err
