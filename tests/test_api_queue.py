"""The run queue through the real daemon (uvicorn on loopback, a real SQLite file, short simulated runs):
five runs with a fault in the middle, 20 clients queueing at once, edits, and kill -9 mid-queue."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from api_support import LiveServer, lab_config, start_server
from dashboard_support import labd_serve
from mcap.reader import make_reader

from labd.cli import main

FAST = {"kind": "trajectory", "duration_s": 0.3, "realtime": False}
#: the linear law with every gain's sign flipped pushes the pendulum over: the loop faults (runaway)
FAULTY = {
    "kind": "trajectory",
    "duration_s": 3.0,
    "realtime": False,
    "controller": "linear",
    "overrides": {"controller.linear.gains": [-10.55, -15.78, 100.38, 31.33]},
}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    live = start_server(lab_config(tmp_path_factory.mktemp("queue")))
    try:
        yield live
    finally:
        live.stop()


@pytest.fixture(scope="module")
def operator(server: LiveServer) -> str:
    with server.client() as c:
        key: str = c.post("/users", json={"name": "olga", "role": "operator"}).json()["key"]
    return key


def _as(url: str, key: str) -> httpx.Client:
    return httpx.Client(base_url=url, headers={"Authorization": f"Bearer {key}"}, timeout=30.0)


def _wait_queue(c: httpx.Client, done: Any, timeout_s: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        queue: dict[str, Any] = c.get("/queue").json()
        if done(queue):
            return queue
        if time.monotonic() > deadline:
            raise TimeoutError(f"queue did not get there: {json.dumps(queue)[:2000]}")
        time.sleep(0.05)


def _clear(c: httpx.Client) -> None:
    c.post("/queue/pause")
    for item in c.get("/queue").json()["pending"]:
        c.delete(f"/queue/{item['id']}")


def test_five_runs_with_a_fault_in_the_middle(server: LiveServer, operator: str) -> None:
    with _as(server.url, operator) as c:
        queue = c.get("/queue").json()
        assert queue["paused"] is True and "nothing moves until an operator resumes" in queue["reason"]
        labels = ["one", "two", "three", "four", "five"]
        ids = []
        for label in labels:
            body = {**(FAULTY if label == "three" else FAST), "label": label}
            r = c.post("/queue", json=body)
            assert r.status_code == 201, r.text
            assert r.json()["queued_by"] == "olga" and r.json()["state"] == "pending"
            ids.append(r.json()["id"])
        assert [i["id"] for i in c.get("/queue").json()["pending"]] == ids
        time.sleep(0.3)
        assert server.daemon.active_run is None  # paused: nothing started
        assert c.post("/queue/resume").json()["paused"] is False
        queue = _wait_queue(c, lambda q: q["paused"] and q["running"] is None)
        # the fault paused the queue after the third run, and was not reset
        history = {i["id"]: i for i in queue["history"]}
        assert [history[i]["state"] for i in ids[:3]] == ["done", "done", "failed"]
        assert "ran away" in history[ids[2]]["error"] and f"queue item {ids[2]}" in queue["reason"]
        assert [i["id"] for i in queue["pending"]] == ids[3:]
        rig = c.get("/rig").json()
        assert rig["faults"] and rig["active_run"] is None
        time.sleep(0.3)
        assert c.get("/queue").json()["pending"][0]["state"] == "pending"
        # resuming over a latched fault is refused; an operator resets, then resumes
        refused = c.post("/queue/resume")
        assert refused.status_code == 409 and "POST /reset" in refused.json()["message"]
        assert c.post("/reset").status_code == 200
        assert c.post("/queue/resume").status_code == 200
        queue = _wait_queue(c, lambda q: not q["pending"] and q["running"] is None)
        history = {i["id"]: i for i in queue["history"]}
        assert [history[i]["state"] for i in ids[3:]] == ["done", "done"]
        runs = [c.get(f"/runs/{history[i]['run_id']}").json() for i in ids]
    # each run is the one queued, and its log (read by the mcap library) names who queued it
    assert [r["request"]["label"] for r in runs] == labels
    for run in runs:
        path = Path(server.daemon.run(run["run_id"]).log_path)
        with path.open("rb") as f:
            meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        assert meta["labd"]["started_by"] == "olga" and meta["labd"]["label"] == run["request"]["label"]


def test_twenty_clients_queue_at_once(server: LiveServer, operator: str) -> None:
    with _as(server.url, operator) as c:
        c.post("/queue/pause")
    barrier = threading.Barrier(20)
    answers: list[httpx.Response] = []
    lock = threading.Lock()

    def client(n: int) -> None:
        with _as(server.url, operator) as c:
            barrier.wait(10)
            r = c.post("/queue", json={**FAST, "label": f"client-{n}"})
            with lock:
                answers.append(r)

    threads = [threading.Thread(target=client, args=(n,)) for n in range(20)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    refused = [r.text for r in answers if r.status_code != 201]
    assert sorted(r.status_code for r in answers) == [201] * 20, refused
    with _as(server.url, operator) as c:
        pending = c.get("/queue").json()["pending"]
        ours = [i for i in pending if i["request"]["label"].startswith("client-")]
        assert sorted(i["request"]["label"] for i in ours) == sorted(f"client-{n}" for n in range(20))
        assert len({i["id"] for i in ours}) == 20 and len({i["position"] for i in ours}) == 20
        assert {r.json()["id"] for r in answers} == {i["id"] for i in ours}
        _clear(c)
        assert c.get("/queue").json()["pending"] == []


def test_remove_move_and_an_estop_that_pauses(server: LiveServer, operator: str) -> None:
    with _as(server.url, operator) as c:
        c.post("/queue/pause")
        a, b, d = (c.post("/queue", json={**FAST, "label": x}).json()["id"] for x in "abd")
        order = [i["id"] for i in c.post(f"/queue/{d}/move", json={"index": 0}).json()]
        assert order == [d, a, b]
        assert [i["id"] for i in c.post(f"/queue/{a}/move", json={"index": 99}).json()] == [d, b, a]
        assert c.delete(f"/queue/{b}").json()["state"] == "removed"
        assert c.delete(f"/queue/{b}").status_code == 404
        assert c.post("/queue/12345/move", json={"index": 0}).status_code == 404
        assert c.post("/queue", json={"kind": "trajectory", "duration_s": -1}).status_code == 422
        assert [i["id"] for i in c.get("/queue").json()["pending"]] == [d, a]
        c.post("/queue", json={**FAST, "duration_s": 20.0, "realtime": True, "label": "long"})
        c.post(f"/queue/{d}/move", json={"index": 5})
        c.post(f"/queue/{a}/move", json={"index": 5})
        assert c.post("/queue/resume").status_code == 200
        running = _wait_queue(c, lambda q: q["running"] is not None and q["running"]["run_id"])["running"]
        assert running["request"]["label"] == "long"
        # the e-stop while its run runs (pressed between the item's claim and its run's start, it would
        # only put the item back in its place: it never ran)
        _wait_queue(c, lambda q: c.get("/rig").json()["run_state"] == "running")
        assert c.post("/estop").status_code == 200
        queue = _wait_queue(c, lambda q: q["running"] is None)
        assert queue["paused"] and "e-stop" in queue["reason"]
        assert [i["id"] for i in queue["pending"]] == [d, a]  # nothing after the e-stop started
        assert queue["history"][0]["state"] in ("failed", "aborted")
        assert c.post("/reset").status_code == 200
        _clear(c)


@pytest.mark.long
def test_kill_9_mid_queue_then_restart_paused_with_the_item_interrupted(tmp_path: Path) -> None:
    state = f"state.dir={json.dumps(str(tmp_path / 'state'))}"
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with labd_serve(tmp_path / "a", "--set", state) as first:
        with first.client() as c:
            body = {**FAST, "duration_s": 30.0, "realtime": True}
            ids = [c.post("/queue", json={**body, "label": f"q{n}"}).json()["id"] for n in range(3)]
            c.post("/queue/resume")
            running = _wait_queue(c, lambda q: q["running"] is not None and q["running"]["run_id"])["running"]
            assert running["id"] == ids[0]
            _wait_queue(c, lambda q: c.get("/rig").json()["run_state"] == "running")
        os.kill(first.proc.pid, signal.SIGKILL)
        first.proc.wait(30)
    # an independent look at the file the killed daemon left: the item it ran is still 'running'
    with sqlite3.connect(tmp_path / "state" / "labd.sqlite3") as db:
        states = dict(db.execute("SELECT id, state FROM queue"))
    assert [states[i] for i in ids] == ["running", "pending", "pending"]
    with labd_serve(tmp_path / "b", "--set", state) as second, second.client() as c:
        queue = c.get("/queue").json()
        assert queue["paused"] is True and f"queue item {ids[0]}" in queue["reason"]
        assert queue["history"][0]["id"] == ids[0] and queue["history"][0]["state"] == "interrupted"
        assert [i["id"] for i in queue["pending"]] == ids[1:]
        assert all(i["queued_by"] == "token-file" for i in queue["pending"])
        time.sleep(0.5)
        assert c.get("/rig").json()["active_run"] is None  # nothing moves until an operator resumes
        c.delete(f"/queue/{ids[2]}")
        c.post(f"/queue/{ids[1]}/move", json={"index": 0})
        assert c.post("/queue/resume").status_code == 200
        running = _wait_queue(c, lambda q: q["running"] is not None)["running"]
        assert running["id"] == ids[1]  # the next one, never the interrupted one again
        c.post("/queue/pause")
        run_id = _wait_queue(c, lambda q: q["running"]["run_id"])["running"]["run_id"]
        c.post(f"/runs/{run_id}/stop")
        _wait_queue(c, lambda q: q["running"] is None)


def test_the_queue_from_the_command_line(
    server: LiveServer, operator: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("LABD_URL", server.url)
    monkeypatch.setenv("LABD_TOKEN", operator)
    assert main(["queue", "pause"]) == 0
    assert "paused" in capsys.readouterr().out
    for label in ("cli-a", "cli-b"):
        assert main(["queue", "add", "--duration", "0.3", "--fast", "--label", label]) == 0
    ids = [int(line.split()[2]) for line in capsys.readouterr().out.splitlines()]
    assert main(["queue", "move", str(ids[1]), "0"]) == 0
    assert capsys.readouterr().out.split()[1:3] == [str(ids[1]), str(ids[0])]
    assert main(["queue", "list", "--json"]) == 0
    pending = json.loads(capsys.readouterr().out)["pending"]
    assert [(i["request"]["label"], i["request"]["realtime"], i["queued_by"]) for i in pending] == [
        ("cli-b", False, "olga"),
        ("cli-a", False, "olga"),
    ]
    assert main(["queue", "rm", str(ids[0])]) == 0 and main(["queue", "rm", str(ids[1])]) == 0
    capsys.readouterr()
    assert main(["queue", "rm", str(ids[1])]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "404" in err and f"no pending item {ids[1]}" in err
    assert main(["queue", "list"]) == 0
    assert "queue paused" in capsys.readouterr().out
