"""``labd sweep`` and ``labd tune`` on a real local Dask cluster of two worker processes.

The studies run as the command does (a subprocess, as a lab would type it), so the cluster, its
workers and the trials' log writers are real processes. Their tables are checked against direct runs
of ``labd run trajectory`` with the same overrides: the numbers must be identical. This module's studies
start labd's own local cluster; test_studies_cluster.py's go to one cluster started apart from labd.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from studies_support import LABD, METRICS, TUNE
from studies_support import direct_run as _direct_run
from studies_support import labd as _labd
from studies_support import rows as _rows
from studies_support import spec as _spec

from labd.cli import main
from labd.config import load_config

SWEEP = """
[study]
name = "t8"
duration_s = 2.0
metrics = ["rms_tracking_error_m", "max_abs_tracking_error_m", "max_abs_pendulum_rad", "max_abs_volts"]
workers = 2

[grid]
"sim.encoders.cart_offset_counts" = [0.0, 0.25, 0.5, 0.75]
"controller.dla.lambda[0]" = [0.85, 1.5]
"""


@pytest.mark.slow
def test_sweep_on_two_workers_matches_direct_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = _spec(tmp_path / "t8.toml", SWEEP)
    out = tmp_path / "study"
    done = _labd("sweep", str(spec), "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    rows = _rows(out / "results.csv")
    assert list(rows[0]) == [
        "trial", "sim.encoders.cart_offset_counts", "controller.dla.lambda[0]", *METRICS,
        "status", "fault", "log", "wall_s", "worker",
    ]  # fmt: skip
    assert [int(r["trial"]) for r in rows] == list(range(8))
    assert all(r["status"] == "ok" and r["fault"] == "" for r in rows)
    # two worker processes, neither of them this test's nor the command's
    assert len({r["worker"] for r in rows}) == 2
    for r in rows:
        assert Path(r["log"]).is_file() and Path(r["log"]).stat().st_size > 0
    assert (out / "plots" / "failure_map.png").is_file()
    assert (out / "plots" / "rms_tracking_error_m__vs__controller.dla.lambda_0_.png").is_file()
    # the grid is what the rows say: offsets × Λ₁₁, in order
    assert [
        (float(r["sim.encoders.cart_offset_counts"]), float(r["controller.dla.lambda[0]"])) for r in rows
    ] == [(o, lam) for o in (0.0, 0.25, 0.5, 0.75) for lam in (0.85, 1.5)]
    # Λ₁₁ changes the tracking (the override reached the law), the offset changes the counts
    assert float(rows[0]["rms_tracking_error_m"]) != float(rows[1]["rms_tracking_error_m"])
    # a trial on a worker and `labd run trajectory` with the same overrides: the same numbers
    lambda2 = load_config().controller.dla.lambda_[1]
    for i in (1, 6):
        r = rows[i]
        overrides = [
            f"sim.encoders.cart_offset_counts={r['sim.encoders.cart_offset_counts']}",
            # Λ₂₂ is the shipped constants' (the sweep varies only Λ₁₁ of the resolved config)
            f"controller.dla.lambda=[{r['controller.dla.lambda[0]']}, {lambda2}]",
        ]
        direct = _direct_run(capsys, tmp_path, f"direct{i}", overrides, 2.0)
        assert direct["status"] == "done"
        for m in METRICS:
            assert float(r[m]) == direct[m], (i, m)
    # an existing study directory is refused without --resume, before any trial
    capsys.readouterr()
    assert main(["sweep", str(spec), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exists and is not empty" in err and "--resume" in err


@pytest.mark.slow
def _sigint_ignored() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.long
# "ignored": started as `labd sweep … &` from a script or by a CI runner would start it; SIGINT
# (`kill -INT`) must still stop it in order
@pytest.mark.parametrize("sigint_at_start", ["default", "ignored"])
def test_sweep_resume_after_ctrl_c_redoes_nothing(tmp_path: Path, sigint_at_start: str) -> None:
    spec = _spec(
        tmp_path / "r.toml",
        """
[study]
name = "resume"
duration_s = 2.0
workers = 2
[zip]
"sim.encoders.cart_offset_counts" = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]
""",
    )
    out = tmp_path / "study"
    proc = subprocess.Popen(
        [*LABD, "sweep", str(spec), "--out", str(out), "--no-plots"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group: the SIGINT below is a terminal's Ctrl-C
        preexec_fn=_sigint_ignored if sigint_at_start == "ignored" else None,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if (out / "results.csv").exists() and len(_rows(out / "results.csv")) >= 3:
                break
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert "--resume" in err and "Traceback" not in err
    first = _rows(out / "results.csv")
    assert 3 <= len(first) < 10
    kept = {r["trial"]: (r, Path(r["log"]).stat().st_mtime_ns) for r in first}
    _wait_group_gone(proc.pid)

    done = _labd("sweep", str(spec), "--out", str(out), "--resume", "--no-plots")
    assert done.returncode == 0, done.stderr
    rows = _rows(out / "results.csv")
    assert [int(r["trial"]) for r in rows] == list(range(10))
    assert all(r["status"] == "ok" for r in rows)
    for r in rows:
        if r["trial"] in kept:
            before, mtime = kept[r["trial"]]
            assert r == before  # the same row: not run again
            assert Path(r["log"]).stat().st_mtime_ns == mtime
    assert f"{10 - len(kept)} run now" in done.stdout
    # a resumed study must be the same study
    spec.write_text(spec.read_text().replace("duration_s = 2.0", "duration_s = 4.0"))
    changed = _labd("sweep", str(spec), "--out", str(out), "--resume")
    assert changed.returncode == 2 and "differs" in changed.stderr


CLOSING_WORKER_LOGS = """
import logging
from distributed import WorkerPlugin
from labd.studies.engine import TrialCluster

class ErrorOnClose(WorkerPlugin):
    # what a heartbeat lost to the scheduler's shutdown does: an ERROR with a traceback
    def teardown(self, worker):
        try:
            raise OSError("Stream is closed")
        except OSError:
            logging.getLogger("distributed.worker").exception("error while %s", worker.status)

    def setup(self, worker):
        logging.getLogger("distributed.worker").error("a worker's error while the study runs")

if __name__ == "__main__":  # the workers are spawned: they import this file too
    with TrialCluster(workers=1) as cluster:
        cluster._client.register_plugin(ErrorOnClose())
    print("closed")
"""


@pytest.mark.slow
def test_a_closing_study_prints_no_worker_tracebacks(tmp_path: Path) -> None:
    """Dask's lines from workers that are being shut down do not reach the terminal."""
    script = tmp_path / "closing.py"
    script.write_text(CLOSING_WORKER_LOGS, encoding="utf-8")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "closed", done.stderr
    assert "a worker's error while the study runs" in done.stderr  # the worker's stderr is this one
    assert "Traceback" not in done.stderr and "Stream is closed" not in done.stderr, done.stderr


def _wait_group_gone(pgid: int) -> None:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    pytest.fail(f"processes of the interrupted study (group {pgid}) are still alive")


@pytest.mark.slow
def test_a_tune_where_no_candidate_survives_writes_no_parameter_set(tmp_path: Path) -> None:
    # every scenario starts the pendulum beyond safety.pendulum_limit_rad (0.6 rad): each run faults
    body = (
        TUNE.replace("duration_s = 2.0", "duration_s = 0.5")
        .replace("trials = 3", "trials = 2")
        .replace("batch = 3", "batch = 2")
        .replace('"sim.encoders.cart_offset_counts" = [0.0, 0.5]', '"sim.initial.pendulum_angle_rad" = [0.7]')
    )
    spec = _spec(tmp_path / "doomed.toml", body)
    out = tmp_path / "tune"
    params = tmp_path / "params"
    done = _labd("tune", str(spec), "--out", str(out), "--params-dir", str(params))
    assert done.returncode == 1, done.stderr
    assert done.stderr.strip() == (
        "labd: error: no candidate ran every scenario without a failure; no parameter set written"
    )
    cands = _rows(out / "candidates.csv")
    assert len(cands) == 2 and all(c["feasible"] == "False" and c["failures"] == "1" for c in cands)
    rows = _rows(out / "results.csv")
    assert len(rows) == 2 and all(r["status"] == "failed" and "pendulum" in r["fault"] for r in rows)
    assert not (out / "report.csv").exists()  # nothing won, so nothing was held out against the thesis
    assert not list(params.glob("controller-v*.toml"))


def test_a_scenario_without_a_finite_figure_makes_its_candidate_infeasible() -> None:
    from labd.studies.tune import FAILED_SCORE, score_of

    ok = {"status": "ok", "rms_tracking_error_m": 0.002}
    for missing in (math.nan, math.inf, None):
        rows = [ok, {"status": "ok", "rms_tracking_error_m": missing}]
        score, failures = score_of(rows, "rms_tracking_error_m", "mean")
        assert failures == 1 and score == pytest.approx((0.002 + FAILED_SCORE) / 2)
    assert score_of([ok, ok], "rms_tracking_error_m", "max") == (0.002, 0)


# --- refused before any trial, with one line ---------------------------------------------------------


@pytest.mark.parametrize(
    ("body", "says"),
    [
        (
            '[study]\nname = "x"\ncolour = "red"\n[grid]\n"controller.dla.gamma" = [1.0]\n',
            "study.colour: unknown key",
        ),
        ('[study]\nname = "x"\n[grids]\n"controller.dla.gamma" = [1.0]\n', "grids: unknown key"),
        ('[study]\nname = "x"\n[grid]\n"controller.dla.gama" = [1.0]\n', "controller.dla.gama: no such key"),
        ('[study]\nname = "x"\n[grid]\n"sim.friction" = [1.0]\n', "sim.friction: is a section"),
        ('[study]\nname = "x"\n[fixed]\n"loop.rate_hz" = 500.0\n', "empty search space"),
        ('[study]\nname = "x"\n[grid]\n"controller.dla.gamma" = []\n', "controller.dla.gamma: empty list"),
        ('[study]\nname = "x"\n[grid]\n"controller.dla.gamma" = [0.5, -1.0]\n', "controller.dla.gamma"),
        (
            '[study]\nname = "x"\n[random]\nsamples = 2\n[random.draw]\n'
            '"controller.dla.beta" = { uniform = [1, 1] }\n',
            "low < high",
        ),
        ('[study]\nname = "x"\nmetrics = ["speed"]\n[grid]\n"controller.dla.gamma" = [1.0]\n', "'speed'"),
        ('[study]\nname = "x"\n[grid]\n"controller.dla.lambda[2]" = [1.0]\n', "index 2 is out of range"),
    ],
)
def test_bad_sweep_specs_are_refused_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], body: str, says: str
) -> None:
    spec = _spec(tmp_path / "bad.toml", body)
    out = tmp_path / "study"
    assert main(["sweep", str(spec), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("labd: error: ") and err.count("\n") == 1, err
    assert says in err
    assert not (out / "results.csv").exists()


def test_bad_tune_specs_are_refused_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = _spec(tmp_path / "e.toml", '[study]\nname = "x"\n[tune]\ntrials = 2\n[tune.space]\n')
    assert main(["tune", str(empty), "--out", str(tmp_path / "o1")]) == 2
    assert "empty search space" in capsys.readouterr().err
    refused = _spec(
        tmp_path / "r.toml",
        '[study]\nname = "x"\n[tune]\ntrials = 2\n[tune.space]\n'
        '"controller.dla.beta" = { uniform = [-50.0, 5.0] }\n',
    )
    assert main(["tune", str(refused), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert "tune.space.controller.dla.beta: 5.0 is refused" in err and err.count("\n") == 1
    assert not (tmp_path / "o2").exists()
