"""The state database failing under the real daemon (uvicorn on loopback, real SQLite files): locked by
another process, read-only, full, and damaged. Each is a one-line 503 naming the file and the problem;
the e-stop works and latches, the logged runs stay listed, and nothing is answered 2xx without its
audit entry and queue edit committed. A damaged file is moved aside at start-up and the catalogue is
rebuilt from the log folder."""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from api_support import LiveServer, lab_config, start_server, wait_run_finished
from dashboard_support import labd_serve

from labd.state.db import BUSY_TIMEOUT_MS, DB_NAME, Database

FAST = {"kind": "trajectory", "duration_s": 0.3, "realtime": False}
#: root writes a 0444 file all the same: the daemon runs without that bypass, as a lab's service user
NO_DAC_BYPASS = [
    "setpriv",
    "--inh-caps=-dac_override,-dac_read_search",
    "--bounding-set=-dac_override,-dac_read_search",
]


def _as(server: LiveServer, key: str) -> httpx.Client:
    return httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {key}"}, timeout=30.0)


def _one_line_503(r: httpx.Response, db: Path, problem: str) -> None:
    assert r.status_code == 503, r.text
    body = r.json()
    assert body["detail"] == {"database": str(db), "problem": problem}, body
    assert str(db) in body["message"] and "\n" not in body["message"] and "Traceback" not in r.text


def _rows(db: Path, sql: str) -> list[tuple[Any, ...]]:
    """Read back by a connection of its own, not the daemon's."""
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return conn.execute(sql).fetchall()
    finally:
        conn.close()


def _wait_listed(c: httpx.Client, n: int, timeout_s: float = 60.0) -> list[dict[str, Any]]:
    deadline = time.monotonic() + timeout_s
    while True:
        runs: list[dict[str, Any]] = c.get("/runs").json()["runs"]
        if len(runs) >= n or time.monotonic() > deadline:
            return runs
        time.sleep(0.05)


def _build_lab(tmp: Path) -> tuple[str, list[str]]:
    """A daemon's life before the trouble: an operator, two runs logged by her, one item queued."""
    server = start_server(lab_config(tmp))
    try:
        with server.client() as admin:
            key: str = admin.post("/users", json={"name": "olga", "role": "operator"}).json()["key"]
        with _as(server, key) as olga:
            ids = []
            for label in ("first", "second"):
                r = olga.post("/runs", json={**FAST, "label": label})
                assert r.status_code == 201, r.text
                ids.append(wait_run_finished(olga, r.json()["run_id"])["run_id"])
            assert olga.post("/queue", json={**FAST, "label": "waiting"}).status_code == 201
            assert len(_wait_listed(olga, 2)) == 2
    finally:
        server.stop()
    return key, ids


@pytest.fixture(scope="module")
def lab_template(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, list[str]]:
    tmp = tmp_path_factory.mktemp("lab")
    key, ids = _build_lab(tmp)
    return tmp, key, ids


@pytest.fixture
def a_lab(lab_template: tuple[Path, str, list[str]], tmp_path: Path) -> tuple[str, list[str]]:
    """The lab's folders (logs, state, token) copied into the test's own: built once a module."""
    src, key, ids = lab_template
    shutil.copytree(src, tmp_path, dirs_exist_ok=True)
    return key, ids


class _Locker:
    """Another process holding the database's write lock (``BEGIN EXCLUSIVE``) until told to let go."""

    def __init__(self, db: Path) -> None:
        script = (
            "import sqlite3, sys\n"
            f"c = sqlite3.connect({str(db)!r}, isolation_level=None)\n"
            "c.execute('BEGIN EXCLUSIVE')\n"
            'c.execute("INSERT INTO audit (at, user, address, action, status, outcome) '
            "VALUES (0, 'locker', '', 'lock', 0, 'begun')\")\n"
            "print('locked', flush=True)\n"
            "sys.stdin.read()\n"
            "c.execute('ROLLBACK')\n"
        )
        self.proc = subprocess.Popen(
            [sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        assert self.proc.stdout is not None and self.proc.stdout.readline().strip() == "locked"

    def release(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        assert self.proc.wait(30) == 0
        assert self.proc.stdout is not None
        self.proc.stdout.close()


def test_a_locked_database_refuses_changes_but_not_the_estop(
    a_lab: tuple[str, list[str]], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    db = tmp_path / "state" / DB_NAME
    key, ids = a_lab
    server = start_server(lab_config(tmp_path))
    locker: _Locker | None = None
    try:
        with _as(server, key) as olga, server.client() as admin:
            assert len(_wait_listed(olga, 2)) == 2
            queued_before = [i["id"] for i in olga.get("/queue").json()["pending"]]
            locker = _Locker(db)
            t = time.monotonic()
            r = olga.post("/queue", json={**FAST, "label": "refused"})
            waited = time.monotonic() - t
            _one_line_503(r, db, "locked")
            assert "another process holds it" in r.json()["message"]
            assert (
                BUSY_TIMEOUT_MS / 1e3 * 0.9 < waited < 10 * BUSY_TIMEOUT_MS / 1e3
            )  # one wait, no retry loop
            _one_line_503(olga.post("/runs", json={**FAST, "label": "refused"}), db, "locked")
            assert olga.get("/rig").json()["active_run"] is None  # nothing moved
            # reads go on beside the lock: the runs already logged, the rig, the queue
            listed = olga.get("/runs")
            assert listed.status_code == 200 and {r["run_id"] for r in listed.json()["runs"]} == set(ids)
            assert olga.get("/rig").status_code == 200
            assert [i["id"] for i in olga.get("/queue").json()["pending"]] == queued_before
            # the e-stop is not held up by the database: answered before its busy timeout, and latched
            t = time.monotonic()
            r = olga.post("/estop")
            assert r.status_code == 200 and r.json()["ok"], r.text
            assert time.monotonic() - t < BUSY_TIMEOUT_MS / 1e3
            assert olga.get("/rig").json()["faults"]
            # a reset cannot be put on the trail: refused, the fault stays latched
            _one_line_503(olga.post("/reset"), db, "locked")
            assert olga.get("/rig").json()["faults"]
            locker.release()
            locker = None
            # the lock gone, the same requests go through, each on the trail
            r = olga.post("/queue", json={**FAST, "label": "after"})
            assert r.status_code == 201, r.text
            assert olga.post("/reset").status_code == 200
            entries = admin.get("/audit", params={"user": "olga"}).json()["entries"]
            assert [(e["action"], e["status"]) for e in entries[:2]] == [
                ("POST /reset", 200),
                ("POST /queue", 201),
            ]
    finally:
        if locker is not None:
            locker.release()
        server.stop()
    # read back by another reader: no refused item was kept, every answered one was
    labels = [r[0] for r in _rows(db, "SELECT json_extract(request, '$.label') FROM queue ORDER BY id")]
    assert labels == ["waiting", "after"]
    assert _rows(db, "SELECT COUNT(*) FROM audit WHERE user = 'locker'") == [(0,)]
    refusals = [r for r in caplog.records if r.levelno >= logging.ERROR and "locked" in r.getMessage()]
    assert refusals and all("\n" not in r.getMessage() for r in refusals)


def test_a_full_database_refuses_what_it_cannot_keep(tmp_path: Path) -> None:
    state = tmp_path / "state"
    Database.open(state).close()
    db = state / DB_NAME
    size = db.stat().st_size  # the new schema's pages and not one more
    server = start_server(lab_config(tmp_path, f"state.max_bytes={size}"))
    answered: list[int] = []
    try:
        with server.client() as c:
            for n in range(400):
                r = c.post("/queue", json={**FAST, "label": f"item-{n:03d}-" + "x" * 100})
                if r.status_code != 201:
                    break
                answered.append(r.json()["id"])
            _one_line_503(r, db, "full")
            assert "state.max_bytes" in r.json()["message"]
            assert 0 < len(answered) < 400
            assert [i["id"] for i in c.get("/queue").json()["pending"]] == answered
            assert c.get("/runs").status_code == 200 and c.get("/rig").status_code == 200
            assert c.post("/estop").status_code == 200 and c.get("/rig").json()["faults"]
            # still full: refused again, whether the audit entry or the item is what no longer fits
            _one_line_503(c.post("/queue", json={**FAST, "label": "y" * 200}), db, "full")
    finally:
        server.stop()
    assert _rows(db, "PRAGMA integrity_check") == [("ok",)]
    assert [r[0] for r in _rows(db, "SELECT id FROM queue ORDER BY id")] == answered
    # each answered request's entry is complete (201, ok); none is left half-written
    statuses = _rows(db, "SELECT status, outcome FROM audit WHERE action = 'POST /queue' AND status = 201")
    assert len(statuses) == len(answered) and {s[1] for s in statuses} == {"ok"}


@pytest.mark.parametrize("what", ["file", "folder"])
def test_a_read_only_database_is_read_and_never_written(
    a_lab: tuple[str, list[str]], tmp_path: Path, what: str
) -> None:
    if os.geteuid() == 0 and shutil.which("setpriv") is None:
        pytest.skip("running as root, and setpriv is not here to drop root's bypass of file modes")
    key, ids = a_lab
    state = tmp_path / "state"
    db = state / DB_NAME
    before = hashlib.sha256(db.read_bytes()).hexdigest()
    (state / DB_NAME).chmod(0o444) if what == "file" else state.chmod(0o555)
    prefix = NO_DAC_BYPASS if os.geteuid() == 0 else []
    (tmp_path / "token").unlink()  # labd_serve makes a new one
    try:
        with labd_serve(tmp_path, prefix=prefix) as served, served.client() as admin:
            health = admin.get("/health").json()
            r = admin.post("/queue", json={**FAST, "label": "refused"})
            _one_line_503(r, db, "read-only")
            assert "read-only" in r.json()["message"]
            _one_line_503(admin.post("/runs", json=FAST), db, "read-only")
            listed = _wait_listed(admin, 2)
            assert {r["run_id"] for r in listed} == set(ids)
            assert admin.get("/rig").status_code == 200
            assert admin.post("/estop").status_code == 200 and admin.get("/rig").json()["faults"]
            if what == "file":  # the file opens read-only: olga signs in, the queue and trail are read
                assert health["state_database"]["ok"] is True
                with httpx.Client(base_url=served.url, headers={"Authorization": f"Bearer {key}"}) as olga:
                    assert [i["request"]["label"] for i in olga.get("/queue").json()["pending"]] == [
                        "waiting"
                    ]
                assert admin.get("/audit", params={"user": "olga"}).json()["entries"]
            else:  # not even its WAL can be made: the daemon runs without it, and says why
                assert (
                    health["state_database"]["ok"] is False
                    and "read-only" in health["state_database"]["error"]
                )
    finally:
        state.chmod(0o700)
        db.chmod(0o600)
    assert hashlib.sha256(db.read_bytes()).hexdigest() == before


def _page_of(db: Path, table: str) -> int:
    return int(_rows(db, f"SELECT rootpage FROM sqlite_master WHERE name = '{table}'")[0][0])


def test_garbage_over_the_catalogue_rebuilds_it_and_keeps_users_audit_and_queue(
    a_lab: tuple[str, list[str]], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    key, ids = a_lab
    db = tmp_path / "state" / DB_NAME
    audit_before = _rows(db, "SELECT id, user, action, status FROM audit ORDER BY id")
    page_size = int(_rows(db, "PRAGMA page_size")[0][0])
    with db.open("r+b") as f:  # the run documents' first page overwritten
        f.seek((_page_of(db, "run_docs") - 1) * page_size)
        f.write(os.urandom(page_size))
    damaged = db.read_bytes()
    server = start_server(lab_config(tmp_path))
    try:
        with server.client() as admin, _as(server, key) as olga:
            state = admin.get("/health").json()["state_database"]
            assert state["ok"] is False and state["users_recreated"] is False and state["lost"] == []
            moved = Path(state["recovered_from"])
            assert moved.parent == db.parent and moved.name.startswith(f"{DB_NAME}.corrupt-20")
            assert moved.read_bytes() == damaged  # kept as it was, for whoever wants to look
            # olga's key still works; the queue item and the audit trail are the ones from before
            assert [i["request"]["label"] for i in olga.get("/queue").json()["pending"]] == ["waiting"]
            entries = admin.get("/audit", params={"limit": 1000}).json()["entries"]
            assert [(e["id"], e["user"], e["action"], e["status"]) for e in reversed(entries)] == [
                tuple(r) for r in audit_before
            ]
            # the catalogue rebuilt from the log folder, who started each run kept
            listed = {r["run_id"]: r for r in _wait_listed(olga, 2)}
            assert set(listed) == set(ids) and {r["started_by"] for r in listed.values()} == {"olga"}
            assert [r["run_id"] for r in olga.get("/runs", params={"label": "second"}).json()["runs"]] == [
                ids[1]
            ]
    finally:
        server.stop()
    loud = [
        r.getMessage()
        for r in caplog.records
        if r.levelno >= logging.ERROR and "moved aside" in r.getMessage()
    ]
    assert len(loud) == 1 and "kept: users, audit, queue" in loud[0] and "\n" not in loud[0]


def test_garbage_over_the_whole_header_starts_anew_and_says_users_must_be_added(
    a_lab: tuple[str, list[str]], tmp_path: Path
) -> None:
    key, ids = a_lab
    db = tmp_path / "state" / DB_NAME
    with db.open("r+b") as f:
        f.write(b"\xde\xad" * 2048)
    server = start_server(lab_config(tmp_path))
    try:
        with server.client() as admin:
            health = admin.get("/health").json()
            state = health["state_database"]
            assert health["status"] == "degraded" and state["users_recreated"] is True
            assert set(state["lost"]) == {"users", "audit", "queue"}
            assert Path(state["recovered_from"]).exists()
            with _as(server, key) as olga:  # her key is gone with the users: she must be added again
                assert olga.get("/rig").status_code == 403
            assert admin.get("/users").json()["users"] == []  # the token file's key is an admin's
            listed = {r["run_id"]: r for r in _wait_listed(admin, 2)}
            assert set(listed) == set(ids)
            assert all(r["summary"]["ticks"] > 0 and r["started_by"] == "olga" for r in listed.values())
            assert admin.post("/users", json={"name": "olga", "role": "operator"}).status_code == 201
    finally:
        server.stop()
    assert _rows(db, "PRAGMA integrity_check") == [("ok",)]


def test_garbage_written_while_the_daemon_runs_leaves_the_lists_answering(
    a_lab: tuple[str, list[str]], tmp_path: Path
) -> None:
    key, ids = a_lab
    db = tmp_path / "state" / DB_NAME
    page_size = int(_rows(db, "PRAGMA page_size")[0][0])
    server = start_server(lab_config(tmp_path))
    try:
        with _as(server, key) as olga:
            with db.open("r+b") as f:  # the run documents' page, never read since this daemon opened it
                f.seek((_page_of(db, "run_docs") - 1) * page_size)
                f.write(os.urandom(page_size))
            listed = olga.get("/runs", params={"label": "first"})
            assert listed.status_code == 200, listed.text
            body = listed.json()
            assert [r["run_id"] for r in body["runs"]] == [ids[0]]  # from what the daemon holds
            assert "malformed" in body["catalogue_error"] and str(db) in body["catalogue_error"]
            assert olga.post("/estop").status_code == 200 and olga.get("/rig").json()["faults"]
            assert olga.get("/rig").status_code == 200
    finally:
        server.stop()
    # the next start moves the file aside and rebuilds the catalogue; olga's key is kept
    server = start_server(lab_config(tmp_path))
    try:
        with _as(server, key) as olga:
            assert olga.get("/health").json()["state_database"]["recovered_from"]
            assert {r["run_id"] for r in _wait_listed(olga, 2)} == set(ids)
    finally:
        server.stop()


def test_a_catalogue_gone_from_the_schema_is_rebuilt_and_the_users_kept(
    a_lab: tuple[str, list[str]], tmp_path: Path
) -> None:
    key, ids = a_lab
    db = tmp_path / "state" / DB_NAME
    with sqlite3.connect(db) as conn:  # the tables dropped by hand: the file is sound, its schema is not
        conn.executescript("DROP TABLE run_metrics; DROP TABLE run_docs; DROP TABLE runs;")
    server = start_server(lab_config(tmp_path))
    try:
        with _as(server, key) as olga:
            state = olga.get("/health").json()["state_database"]
            assert state["recovered_from"] and state["users_recreated"] is False and state["lost"] == []
            listed = {r["run_id"]: r for r in _wait_listed(olga, 2)}
            assert set(listed) == set(ids) and {r["started_by"] for r in listed.values()} == {"olga"}
    finally:
        server.stop()


def test_users_unreadable_while_running_503_an_unchecked_key_but_not_its_estop(
    a_lab: tuple[str, list[str]], tmp_path: Path
) -> None:
    key, _ = a_lab
    db = tmp_path / "state" / DB_NAME
    page_size = int(_rows(db, "PRAGMA page_size")[0][0])
    server = start_server(lab_config(tmp_path))
    try:
        with db.open("r+b") as f:  # the users' page, before this daemon has checked any key
            f.seek((_page_of(db, "users") - 1) * page_size)
            f.write(os.urandom(page_size))
        with _as(server, key) as olga, server.client() as admin:
            r = olga.get("/rig")
            assert r.status_code == 503, r.text
            message = r.json()["message"]
            assert message.startswith("the key cannot be checked: ") and str(db) in message
            assert "\n" not in message
            # the e-stop does not wait for a readable database: an unchecked key presses it, and it latches
            assert olga.post("/estop").status_code == 200 and admin.get("/rig").json()["faults"]
            # the token file's key needs no database: its e-stop latches too
            assert admin.post("/estop").status_code == 200
    finally:
        server.stop()
