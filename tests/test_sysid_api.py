"""``POST /runs`` with ``kind: "sysid_step"`` / ``"friction_ramp"`` over HTTP to a real uvicorn server."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from api_support import LiveServer, lab_config, start_server, wait_run_finished

from labd.runkinds.sysid import fit_after_run

TRUE_A2_KG = 2.35
TRUE_A3_NS_PER_M = 7.3


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    tmp = tmp_path_factory.mktemp("sysid-api")
    config = lab_config(
        tmp,
        f"sim.plant.a2_kg={TRUE_A2_KG}",
        f"sim.plant.a3_ns_per_m={TRUE_A3_NS_PER_M}",
        f"params.dir={json.dumps(str(tmp / 'params'))}",
    )
    live = start_server(config)
    try:
        yield live
    finally:
        live.stop()


def test_a_step_series_posted_over_http_runs_on_blocks_and_fits(server: LiveServer, tmp_path: Path) -> None:
    body = {"kind": "sysid_step", "volts": [2.0, 3.0], "duration_each_s": 2.5, "rest_s": 1.5}
    with server.client() as c:
        r = c.post("/runs", json=body)
        assert r.status_code == 201, r.text
        run_id = r.json()["run_id"]
        run = wait_run_finished(c, run_id, timeout_s=90.0)
        assert run["state"] == "done", run
        assert run["kind"] == "sysid_step"
        deadline = time.monotonic() + 60.0
        while run["analysis_pending"] or run["analysis"] is None:  # the daemon fits after the run
            assert time.monotonic() < deadline, run
            time.sleep(0.05)
            run = c.get(f"/runs/{run_id}").json()
        log = c.get(f"/runs/{run_id}/log")
        assert log.status_code == 200
    summary: dict[str, Any] = run["analysis"]
    assert "fit_error" not in summary, summary
    assert summary["A2"] == pytest.approx(TRUE_A2_KG, rel=0.02)
    assert summary["A3"] == pytest.approx(TRUE_A3_NS_PER_M, rel=0.02)
    assert [s["volts"] for s in summary["steps"]] == [2.0, -2.0, 3.0, -3.0]
    assert Path(summary["parameter_set"]).is_file()
    # the downloaded log refits to the same numbers
    path = tmp_path / f"{run_id}.mcap"
    path.write_bytes(log.content)
    cfg = server.daemon.config.model_copy(deep=True)
    cfg.params.dir = str(tmp_path / "params")
    refit = fit_after_run(cfg, "sysid_step", path)
    assert refit["A2"] == pytest.approx(summary["A2"], rel=1e-9)


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ({"kind": "sysid_step", "volts": [3.0, 12.0]}, "outside the DAQ range"),
        ({"kind": "sysid_step", "repeat": 0}, "repeat"),
        ({"kind": "sysid_step", "volts": []}, "volts"),
        ({"kind": "friction_ramp", "peak_volts": 10.5}, "outside the DAQ range"),
        ({"kind": "sysid_step", "duration_each_s": 2.0, "speed": 3}, "speed"),
    ],
)
def test_bad_identification_requests_are_422_and_nothing_moves(
    server: LiveServer, body: dict[str, Any], words: str
) -> None:
    with server.client() as c:
        before = len(c.get("/runs").json()["runs"])
        r = c.post("/runs", json=body)
        assert r.status_code == 422, r.text
        assert words in r.text
        rig = c.get("/rig").json()
        assert rig["armed"] is False and rig["active_run"] is None
        assert len(c.get("/runs").json()["runs"]) == before


def test_fit_after_run_reports_a_failed_fit_without_writing_a_set(tmp_path: Path, server: LiveServer) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n not really")
    cfg = server.daemon.config.model_copy(deep=True)
    cfg.params.dir = str(tmp_path / "params")
    result = fit_after_run(cfg, "sysid_step", junk)
    assert "no parameter set was written" in result["fit_error"]
    assert not (tmp_path / "params").exists()
    assert fit_after_run(cfg, "trajectory", junk) == {}
