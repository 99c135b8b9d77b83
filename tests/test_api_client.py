"""The `labd runs|estop|reset|status` client against a real daemon on loopback."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from api_support import LiveServer, lab_config, start_server, wait_run_finished

from labd.cli import main as cli_main
from logs.reader import open_log

pytestmark = pytest.mark.realtime  # runs paced by the host clock


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    live = start_server(lab_config(tmp_path_factory.mktemp("client")))
    try:
        yield live
    finally:
        live.stop()


@pytest.fixture()
def env(server: LiveServer, monkeypatch: pytest.MonkeyPatch) -> LiveServer:
    monkeypatch.setenv("LABD_URL", server.url)
    monkeypatch.setenv("LABD_TOKEN", server.token)
    monkeypatch.setenv("COLUMNS", "160")
    return server


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = cli_main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_start_wait_list_show_and_fetch_the_log(env: LiveServer, capsys: pytest.CaptureFixture[str],
                                                tmp_path: Path) -> None:  # fmt: skip
    code, out, _ = _run(capsys, "runs", "start", "--duration", "0.5", "--rate", "400", "--traj",
                        "amplitude_m=0.1", "--wait", "--json")  # fmt: skip
    assert code == 0, out
    run = json.loads(out[out.index("{") :])
    assert run["state"] == "done" and run["summary"]["ticks"] == 200
    assert run["request"]["trajectory"] == {"amplitude_m": 0.1}
    run_id = run["run_id"]
    code, out, _ = _run(capsys, "runs", "list")
    assert code == 0 and run_id in out and "done" in out
    code, out, _ = _run(capsys, "runs", "show", run_id)
    assert code == 0 and "rms_tracking_error_m" in out
    target = tmp_path / "copy.mcap"
    code, out, _ = _run(capsys, "runs", "log", run_id, "-o", str(target))
    assert code == 0 and str(target) in out
    ticks = open_log(target).ticks()
    assert len(ticks) == 200 and float(ticks["x_d_m"].max()) <= 0.2 + 1e-12  # a(1 - cos ωt) ≤ 2a


def test_start_and_follow_live_then_watch_with_nothing_active(
    env: LiveServer, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, _ = _run(capsys, "runs", "start", "--duration", "0.6", "--wait")
    assert code == 0, out
    assert "started run" in out and "done" in out and "rms_tracking_error_m" in out
    code, _, err = _run(capsys, "runs", "watch")
    assert code == 2 and "no run is active" in err


def test_estop_status_reset(env: LiveServer, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "estop")
    assert code == 0 and "e-stop latched" in out
    code, out, _ = _run(capsys, "status")
    assert code == 0 and "estop" in out
    code, _, err = _run(capsys, "runs", "start", "--duration", "0.2")
    assert code == 2 and "409" in err and "estop" in err
    code, out, _ = _run(capsys, "reset")
    assert code == 0 and "faults cleared" in out
    code, out, _ = _run(capsys, "status", "--json")
    assert json.loads(out)["rig"]["faults"] == []


def test_bad_requests_and_bad_tokens_are_clear_errors(env: LiveServer, capsys: pytest.CaptureFixture[str],
                                                      monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    code, _, err = _run(capsys, "runs", "start", "--rate", "30000")
    assert code == 2 and "422" in err and "rate_hz" in err and "20000" in err
    code, _, err = _run(capsys, "runs", "show", "nope")
    assert code == 2 and "404" in err
    monkeypatch.setenv("LABD_TOKEN", "wrong-token-wrong-token")
    code, _, err = _run(capsys, "estop")
    assert code == 2 and "403" in err
    monkeypatch.setenv("LABD_URL", "http://127.0.0.1:9")
    code, _, err = _run(capsys, "status")
    assert code == 2 and "cannot reach the daemon" in err
    with env.client() as c:
        assert c.get("/rig").json()["faults"] == []  # the refused e-stop did nothing
        active = c.get("/rig").json()["active_run"]
        if active:
            wait_run_finished(c, active)


def test_a_local_table_is_uploaded_as_points(
    env: LiveServer, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    table = tmp_path / "move.csv"
    table.write_text("t_s,x_m\n0,0\n0.3,0.01\n0.6,0.02\n")
    code, out, _ = _run(capsys, "runs", "start", "--points", str(table), "--duration", "0.5", "--wait",
                        "--json")  # fmt: skip
    assert code == 0, out
    run = json.loads(out[out.index("{") :])
    assert run["state"] == "done"
    assert run["request"]["trajectory"] == {"kind": "csv", "points": [[0.0, 0.0], [0.3, 0.01], [0.6, 0.02]]}
    code, _, err = _run(capsys, "runs", "start", "--points", str(tmp_path / "nope.csv"))
    assert code == 2 and err.startswith("labd: error: --points") and len(err.strip().splitlines()) == 1
    code, _, err = _run(capsys, "runs", "start", "--body", "{not json")
    assert code == 2 and "--body: not valid JSON" in err
