"""The run catalogue through the real daemon (uvicorn on loopback, a real SQLite file): logs written by
earlier versions indexed with their metadata, filters, a sort on a summary metric, pages, and a
missing index rebuilt from the log folder."""

from __future__ import annotations

import json
import shutil
import sqlite3
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from api_support import LiveServer, lab_config, start_server, wait_run_finished
from mcap.reader import make_reader

from labd.cli import main

DATA = Path(__file__).parent / "data"
FAST = {"kind": "trajectory", "duration_s": 0.3, "realtime": False}


def _metadata(path: Path) -> dict[str, dict[str, str]]:
    with path.open("rb") as f:  # the mcap library's own reader, not labd's
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


def _wait_listed(c: httpx.Client, n: int, timeout_s: float = 60.0) -> list[dict[str, Any]]:
    deadline = time.monotonic() + timeout_s
    while True:
        runs: list[dict[str, Any]] = c.get("/runs").json()["runs"]
        if len(runs) >= n:
            return runs
        if time.monotonic() > deadline:
            raise TimeoutError(f"{len(runs)} runs listed, not {n}")
        time.sleep(0.05)


def _as(server: LiveServer, key: str) -> httpx.Client:
    return httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {key}"}, timeout=30.0)


def test_the_catalogue_filters_sorts_pages_and_rebuilds(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    old = sorted(DATA.glob("*.mcap"))
    (tmp_path / "runs").mkdir()
    for path in old:  # logs written by earlier versions of labd, before users and the catalogue
        shutil.copy(path, tmp_path / "runs" / path.name)
    config = lab_config(tmp_path)
    server = start_server(config)
    try:
        with server.client() as admin:
            keys = {
                name: admin.post("/users", json={"name": name, "role": "operator"}).json()["key"]
                for name in ("otto", "uma")
            }
            # the empty catalogue was rebuilt from the log folder: the old runs are there, with their metadata
            listed = {r["run_id"]: r for r in _wait_listed(admin, len(old))}
            for path in old:
                meta = _metadata(path)["labd"]
                run = listed[meta["run_id"]]
                assert run["kind"] == meta["kind"] and run["started_by"] is None
                assert run["summary"]["ticks"] > 0
            old_ids = set(listed)
        plan = [("otto", "dla", "night-a"), ("uma", "lqr", "night-b"), ("otto", "lqr", "day-c")]
        ids: dict[str, str] = {}
        for user, controller, label in plan:
            with _as(server, keys[user]) as c:
                r = c.post("/runs", json={**FAST, "controller": controller, "label": label})
                assert r.status_code == 201, r.text
                ids[label] = wait_run_finished(c, r.json()["run_id"])["run_id"]
        with server.client() as c:
            _wait_listed(c, len(old) + 3)

            def ids_of(**params: Any) -> list[str]:
                answer = c.get("/runs", params=params)
                assert answer.status_code == 200, answer.text
                return [r["run_id"] for r in answer.json()["runs"]]

            assert set(ids_of(user="otto")) == {ids["night-a"], ids["day-c"]}
            assert ids_of(controller="lqr", user="uma") == [ids["night-b"]]
            assert set(ids_of(label="NIGHT")) == {ids["night-a"], ids["night-b"]}
            failed_before = {
                _metadata(p)["labd"]["run_id"] for p in old if _metadata(p)["summary"]["status"] == "failed"
            }
            assert set(ids_of(status="failed")) == failed_before
            assert set(ids_of(status="done")) >= set(ids.values())
            assert set(ids_of(kind="trajectory", since=time.time() - 600)) >= set(ids.values())
            assert ids_of(until=1.0) == []
            # newest first by default; a summary metric sorts as the logs' own summaries say
            newest = ids_of()
            assert newest[:3] == [ids["day-c"], ids["night-b"], ids["night-a"]]
            by_error = ids_of(sort="rms_tracking_error_m", order="asc")
            errors = {}
            for run_id in by_error:
                log = Path(server.daemon.run(run_id).log_path)
                errors[run_id] = float(_metadata(log)["summary"]["rms_tracking_error_m"])
            assert [errors[i] for i in by_error] == sorted(errors.values())
            assert set(ids.values()) <= set(by_error)
            # pages: every run once, in the same order as one page
            seen: list[str] = []
            offset: int | None = 0
            while offset is not None:
                page = c.get("/runs", params={"limit": 2, "offset": offset}).json()
                seen += [r["run_id"] for r in page["runs"]]
                offset = page["next_offset"]
            assert seen == newest and len(seen) == len(set(seen)) == len(old) + 3
            # and by keyset: each page goes on after the last run of the one before
            seen = []
            after: int | None = None
            while True:
                page = c.get("/runs", params={"limit": 2, **({"after": after} if after else {})}).json()
                seen += [r["run_id"] for r in page["runs"]]
                if page["next_after"] is None:
                    break
                after = page["next_after"]
            assert seen == newest
            assert c.get("/runs", params={"offset": 10_001}).status_code == 422  # deeper: by after
            assert c.get("/runs", params={"sort": "x; DROP TABLE runs"}).status_code == 422
            assert c.get("/runs", params={"limit": 0}).status_code == 422
            # the CLI reads the same catalogue
            monkeypatch.setenv("LABD_URL", server.url)
            monkeypatch.setenv("LABD_TOKEN", server.token)
            assert main(["runs", "list", "--user", "otto", "--json"]) == 0
            listed_by_cli = {r["run_id"] for r in json.loads(capsys.readouterr().out)}
            assert listed_by_cli == {ids["night-a"], ids["day-c"]}
            assert main(["runs", "list", "--limit", "2"]) == 0
            hint = capsys.readouterr().out.strip().splitlines()[-1]
            assert hint.startswith("next page: --after ")
            assert main(["runs", "list", "--limit", "2", "--after", hint.split()[-1], "--json"]) == 0
            assert [r["run_id"] for r in json.loads(capsys.readouterr().out)] == newest[2:4]
    finally:
        server.stop()
    # the index goes missing: the next daemon rebuilds it from the logs, who started each run kept
    with sqlite3.connect(tmp_path / "state" / "labd.sqlite3") as db:
        db.execute("DELETE FROM run_metrics")
        db.execute("DELETE FROM run_docs")
        db.execute("DELETE FROM runs")
    server = start_server(config)
    try:
        with server.client() as c:
            rebuilt = {r["run_id"]: r for r in _wait_listed(c, len(old) + 3)}
            assert set(rebuilt) == old_ids | set(ids.values())
            assert rebuilt[ids["night-b"]]["started_by"] == "uma"
            with _as(server, keys["otto"]) as operator:
                assert operator.post("/runs/reindex").status_code == 403  # an admin's
            monkeypatch.setenv("LABD_URL", server.url)
            monkeypatch.setenv("LABD_TOKEN", server.token)
            assert main(["runs", "reindex"]) == 0
            assert f"{len(old) + 3} runs" in capsys.readouterr().out
            assert c.get("/runs", params={"user": "uma"}).json()["runs"][0]["run_id"] == ids["night-b"]
    finally:
        server.stop()
