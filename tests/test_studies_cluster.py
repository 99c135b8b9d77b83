"""``labd sweep --address`` and ``labd tune --address``: studies sent to a Dask scheduler and workers
started apart from labd, one cluster for the session (``dask_cluster`` in conftest.py). The trials are
real runs in the workers' processes; a tune's winner is checked against a direct run of
``labd run trajectory`` with its parameter set, and a trial that faults is recorded, not fatal.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from dask_cluster import ExternalCluster, free_loopback_address
from studies_support import TUNE
from studies_support import direct_run as _direct_run
from studies_support import labd as _labd
from studies_support import rows as _rows
from studies_support import spec as _spec

from labd.config import load_config
from sysid.paramsets import use_set


@pytest.mark.slow
def test_faulting_trial_is_recorded_and_the_study_goes_on(
    tmp_path: Path, dask_cluster: ExternalCluster
) -> None:
    spec = _spec(
        tmp_path / "f.toml",
        """
[study]
name = "faults"
duration_s = 1.0
metrics = ["rms_tracking_error_m", "max_abs_pendulum_rad"]
workers = 2
[zip]
"sim.initial.pendulum_angle_rad" = [0.0, 0.7]
""",
    )
    out = tmp_path / "study"
    done = _labd("sweep", str(spec), "--out", str(out), "--no-plots", "--address", dask_cluster.address)
    assert done.returncode == 0, done.stderr
    ok, bad = _rows(out / "results.csv")
    assert ok["status"] == "ok"
    # 0.7 rad is beyond safety.pendulum_limit_rad (0.6): the run faults on its first tick
    assert bad["status"] == "failed" and "pendulum" in bad["fault"]
    assert "1 failed" in done.stdout


@pytest.mark.slow
def test_tiny_tune_writes_a_parameter_set_that_params_use_applies(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], dask_cluster: ExternalCluster
) -> None:
    spec = _spec(tmp_path / "tune.toml", TUNE)
    out = tmp_path / "tune"
    params = tmp_path / "params"
    done = _labd(
        "tune", str(spec), "--out", str(out), "--params-dir", str(params), "--address", dask_cluster.address
    )
    assert done.returncode == 0, done.stderr
    cands = _rows(out / "candidates.csv")
    assert len(cands) == 3
    rows = _rows(out / "results.csv")
    assert len(rows) == 3 * 2 + 2 * 1  # candidates × scenarios, then the thesis and the winner held out
    best = min((c for c in cands if c["feasible"] == "True"), key=lambda c: float(c["score"]))
    mine = [r for r in rows if r["candidate"] == f"c{int(best['trial']):03d}"]
    assert len(mine) == 2
    # the score is the mean RMS tracking error over the scenarios the search saw
    assert float(best["score"]) == pytest.approx(
        sum(float(r["rms_tracking_error_m"]) for r in mine) / 2, rel=1e-12
    )
    report = {r["constants"]: r for r in _rows(out / "report.csv")}
    assert set(report) == {"thesis", "tuned"}
    # the parameter set: kind controller, the winner's constants, provenance
    (set_file,) = params.glob("controller-v*.toml")
    pset = tomllib.loads(set_file.read_text())
    assert pset["set"]["kind"] == "controller"
    assert pset["dla"]["gamma"] == pytest.approx(float(best["controller.dla.gamma"]), rel=1e-15)
    base_poles = [-30.0, -32.0, -34.0, -36.0]
    factor = float(best["observer.poles"])
    assert pset["observer"]["poles"] == pytest.approx([p * factor for p in base_poles], rel=1e-12)
    assert pset["provenance"]["study"] == "tiny" and pset["provenance"]["scenarios"] == 2
    assert pset["fit"]["score"] == pytest.approx(float(best["score"]), rel=1e-12)
    # `labd params use` makes the controller run with it: the held-out run of the winner, repeated
    use_set(params, set_file.stem)
    config = load_config(overrides=[f"params.dir={params}"])
    assert config.controller.dla.gamma == pset["dla"]["gamma"]
    assert config.params.rig_applied == set_file.stem
    held = next(r for r in rows if r["candidate"] == "tuned")
    direct = _direct_run(
        capsys,
        tmp_path,
        "tuned",
        [f"params.dir={params}", "sim.encoders.cart_offset_counts=0.25", "sim.friction.static_pos_n=4.8"],
        2.0,
    )
    assert direct["rms_tracking_error_m"] == float(held["rms_tracking_error_m"])
    assert float(report["tuned"]["mean_rms_tracking_error_m"]) == float(held["rms_tracking_error_m"])


@pytest.mark.slow
def test_address_sends_the_study_to_an_existing_cluster(
    tmp_path: Path, dask_cluster: ExternalCluster
) -> None:
    """A scheduler and two workers started apart from labd (``dask scheduler`` / ``dask worker``)."""
    spec = _spec(
        tmp_path / "a.toml",
        '[study]\nname = "addr"\nduration_s = 1.0\n[zip]\n"sim.encoders.cart_offset_counts" = [0.0, 0.5]\n',
    )
    done = _labd(
        "sweep", str(spec), "--out", str(tmp_path / "study"), "--address", dask_cluster.address, "--no-plots"
    )
    assert done.returncode == 0, done.stderr
    rows = _rows(tmp_path / "study" / "results.csv")
    assert [r["status"] for r in rows] == ["ok", "ok"]
    # the trials ran in the worker processes of the `dask worker` started apart, not in labd's own
    for r in rows:
        pid = r["worker"].rsplit(":", 1)[1]
        stat = Path(f"/proc/{pid}/stat").read_text()
        assert int(stat[stat.rindex(")") + 2 :].split()[1]) == dask_cluster.workers.pid
    # an address nobody answers: one line, and no study directory left behind
    dead = _labd("sweep", str(spec), "--out", str(tmp_path / "nobody"), "--address", free_loopback_address())
    assert dead.returncode == 2 and "cannot reach the scheduler" in dead.stderr
    assert dead.stderr.count("\n") == 1
    assert not (tmp_path / "nobody").exists()
