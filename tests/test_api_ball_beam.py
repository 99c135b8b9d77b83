"""The daemon configured with the ball and beam (configs/ball-beam.toml): a real uvicorn server on
loopback starts a run over REST, streams the rig's own fields live, and serves a log that reruns
bit-exactly."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from api_support import LiveServer, read_sse, start_server, wait_run_finished

from labd.config import config_dir, load_config
from labd.replay import rerun
from logs.reader import open_log

pytestmark = pytest.mark.realtime  # runs paced by the host clock

RATE_HZ = 500.0
DURATION_S = 1.5
BALL_FIELDS = {"t_s", "r_m", "r_d_m", "theta_rad", "theta_d_rad", "torque_nm_applied"}


def _r_d(t: np.ndarray) -> np.ndarray:
    """(3.4) with Table 3.3's a₁ = 0.1 m, ω = 0.3 rad/s, offset a₁."""
    return 0.1 * (1.0 - np.cos(0.3 * t)) + 0.1


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    tmp = tmp_path_factory.mktemp("api-ball")
    cfg = load_config(
        config_dir() / "ball-beam.toml",
        overrides=[
            f"log.dir={json.dumps(str(tmp / 'runs'))}",
            f"api.token_file={json.dumps(str(tmp / 'token'))}",
        ],
    )
    live = start_server(cfg)
    try:
        yield live
    finally:
        live.stop()


def test_the_daemon_describes_the_ball_and_beam(server: LiveServer) -> None:
    with server.client() as c:
        model = c.get("/rig").json()["model"]
    assert model["name"] == "ball-beam" and model["specified"] == ["r"]
    assert BALL_FIELDS - {"t_s"} <= set(model["live_fields"])
    fields = {f for p in model["plots"] for f in p["fields"]}
    assert {"r_m", "r_d_m", "theta_rad", "theta_d_rad", "torque_nm_applied", "s_norm", "bound_b"} <= fields


def test_a_ball_and_beam_run_over_rest_streams_its_fields_and_reruns_bit_exactly(
    server: LiveServer, tmp_path: Path
) -> None:
    with server.client() as c:
        r = c.post("/runs", json={"kind": "trajectory", "rate_hz": RATE_HZ, "duration_s": DURATION_S})
        assert r.status_code == 201, r.text
        run_id = r.json()["run_id"]
        with c.stream("GET", "/live") as live:
            assert live.status_code == 200
            t0 = time.monotonic()
            events: list[tuple[str, dict[str, Any]]] = list(read_sse(live))
            wall_s = time.monotonic() - t0
        run = wait_run_finished(c, run_id)
        body = c.get(f"/runs/{run_id}/log")
    assert events[0][0] == "run" and events[0][1]["run_id"] == run_id
    assert events[-1][0] == "end" and events[-1][1]["state"] == "done"
    samples = [d for e, d in events if e == "sample"]
    assert len(samples) / wall_s > 15.0  # ~50 Hz of the run, live
    assert all(set(s) >= BALL_FIELDS for s in samples)
    t = np.array([s["t_s"] for s in samples])
    np.testing.assert_allclose([s["r_d_m"] for s in samples], _r_d(t), atol=1e-9)  # the ball's (3.4)
    r = np.array([s["r_m"] for s in samples])
    assert np.max(np.abs(r - _r_d(t))) < 1e-3  # and the ball follows it, live

    assert run["state"] == "done", run
    assert run["summary"]["ticks"] == round(DURATION_S * RATE_HZ)
    assert run["summary"]["tracking_axes"] == ["r"]
    assert body.status_code == 200
    path = tmp_path / "ball.mcap"
    path.write_bytes(body.content)
    log = open_log(path)
    ticks = log.ticks()
    assert np.max(np.abs(ticks["torque_nm_applied"])) > 1.0  # the motor holds the ball off the pivot
    assert rerun(log).exact  # replay through the same observer and law gives every command bit for bit
