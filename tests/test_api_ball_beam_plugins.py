"""POST /runs of an installed plugin on a ball-and-beam daemon (a real uvicorn server on loopback, the
example plugins installed for real): in real time under the supervisor, with the sensors and the
observer in the loop at 400 Hz, the run ends done with no fault, the ball on its reference, and its
log reruns the supervisor's decisions bit-exactly."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from api_support import LiveServer, start_server, wait_run_finished
from plugin_support import example_plugins_installed

from labd.config import config_dir, load_config
from labd.replay import rerun
from logs.reader import open_log

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    tmp = tmp_path_factory.mktemp("api-ball-plugins")
    with example_plugins_installed(tmp / "plugins"):
        cfg = load_config(
            config_dir() / "ball-beam.toml",
            overrides=[
                f"log.dir={json.dumps(str(tmp / 'runs'))}",
                f"api.token_file={json.dumps(str(tmp / 'token'))}",
                "sim.exact_states=false",
            ],
        )
        live = start_server(cfg)
        try:
            yield live
        finally:
            live.stop()


def test_an_installed_ball_and_beam_plugin_runs_in_real_time_under_the_supervisor(
    server: LiveServer, tmp_path: Path
) -> None:
    with server.client() as c:
        body = {"kind": "trajectory", "controller": "ball-beam-poles", "duration_s": 3.0, "rate_hz": 400.0}
        r = c.post("/runs", json=body)
        assert r.status_code in (200, 201, 202), r.text
        run_id = r.json()["run_id"]
        run = wait_run_finished(c, run_id)
        got = c.get(f"/runs/{run_id}/log")
    summary = run["summary"]
    assert run["state"] == "done" and summary["faults"] == [], summary
    assert summary["supervisor_c"] > 0
    assert got.status_code == 200
    path = tmp_path / "ball.mcap"
    path.write_bytes(got.content)
    log = open_log(path)
    ticks = log.ticks()
    # the ball on its reference (3.4) within half of the room it leaves on the beam (0.5 − 0.3 m)
    assert np.abs(ticks["r_m"] - ticks["r_d_m"]).max() <= 0.1
    assert np.abs(ticks["theta_rad"]).max() <= 0.5 * 0.35
    start = next(e for e in log.events() if e.kind == "run_start")
    assert start.payload["supervisor"]["hold"] == [[pytest.approx(1.5 * 9.81, rel=1e-6)]]  # N = m g
    res = rerun(log)
    assert res.exact, res.field_max_abs_diff
    assert {"supervisor_mode", "supervisor_reason", "supervisor_ratio"} <= set(res.field_max_abs_diff)
