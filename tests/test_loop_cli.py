"""``labd run trajectory``: the summary as JSON and as a table, plots, and clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from labd.cli import main
from labd.runs import SUMMARY_KEYS
from logs.reader import open_log


def test_run_trajectory_json_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli.mcap"
    rc = main(
        [
            "run",
            "trajectory",
            "--duration",
            "2",
            "--fast",
            "--controller",
            "lqr",
            "--json",
            "--out",
            str(out),
            "--plots",
            str(tmp_path / "plots"),
        ]
    )
    assert rc == 0
    captured = capsys.readouterr()
    assert captured.out, captured.err
    summary = json.loads(captured.out)
    assert set(SUMMARY_KEYS) <= set(summary)
    assert summary["status"] == "done" and summary["ticks"] == summary["ticks_logged"] == 800
    assert summary["log"] == str(out) and summary["faults"] == []
    log = open_log(out)
    assert len(log.ticks()) == 800
    assert log.summary["ticks_logged"] == 800
    assert log.run_metadata["controller"] == "lqr"
    assert summary["plots"] and all(Path(p).stat().st_size > 1000 for p in summary["plots"])


def test_run_trajectory_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t.mcap"
    rc = main(["run", "trajectory", "--duration", "1", "--no-antistiction", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    assert "run summary" in text and "RMS tracking error (m)" in text and "t.mcap" in text
    assert len(open_log(out).ticks()) == 400


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--duration", "0"], "duration_s: 0.0 is not > 0 (s)"),
        (["--rate", "0"], "loop.rate_hz: 0.0 is not > 0 (Hz)"),
        (["--backend", "warp-drive"], "unknown backend 'warp-drive'"),
        (["--set", "safety.max_volts=-1"], "safety.max_volts: -1 is not > 0 (volts"),
    ],
)
def test_bad_arguments_are_clear_errors(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["run", "trajectory", "--duration", "1", *argv, "--out", str(tmp_path / "x.mcap")])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("labd: error: ") and message in err
    assert not (tmp_path / "x.mcap").exists()
