"""People and roles through the real daemon (uvicorn on loopback, a real SQLite file): every route of the
OpenAPI schema against every role, one rule for the Authorization header, the audit trail, and the user
named in the run's log."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from api_support import LiveServer, lab_config, start_server, wait_run_finished
from mcap.reader import make_reader

from labd.cli import main

#: what the issue asks of each role (the oracle the schema's roles are checked against)
EXPECTED_ROLE = {
    ("post", "/estop"): "viewer",
    ("get", "/rig"): "viewer",
    ("get", "/runs"): "viewer",
    ("get", "/live"): "viewer",
    ("post", "/runs"): "operator",
    ("post", "/runs/{run_id}/stop"): "operator",
    ("post", "/reset"): "operator",
    ("get", "/users"): "admin",
    ("post", "/users"): "admin",
    ("post", "/users/{name}/disable"): "admin",
    ("post", "/users/{name}/rotate"): "admin",
    ("get", "/audit"): "admin",
    ("get", "/health"): "public",
}
RANK = {"public": 0, "viewer": 1, "operator": 2, "admin": 3}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    live = start_server(lab_config(tmp_path_factory.mktemp("roles")))
    try:
        yield live
    finally:
        live.stop()


@pytest.fixture(scope="module")
def keys(server: LiveServer) -> dict[str, str]:
    out = {"admin": server.token}
    with server.client() as c:
        for name, role in [("vera", "viewer"), ("otto", "operator"), ("ada", "admin"), ("dora", "viewer")]:
            r = c.post("/users", json={"name": name, "role": role})
            assert r.status_code == 201, r.text
            assert r.json()["user"]["role"] == role
            out[name] = r.json()["key"]
        assert c.post("/users/dora/disable").json()["disabled"] is True
    return out


def _as(server: LiveServer, key: str | None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    return httpx.Client(base_url=server.url, headers=headers, timeout=30.0)


def _settle(server: LiveServer) -> None:
    with server.client() as c:
        active = c.get("/rig").json()["active_run"]
        if active:
            c.post(f"/runs/{active}/stop")
            wait_run_finished(c, active)
        if c.get("/rig").json()["faults"]:
            assert c.post("/reset").status_code == 200


def test_every_route_declares_its_role_as_the_issue_asks(server: LiveServer) -> None:
    with _as(server, None) as c:
        spec = c.get("/openapi.json").json()
    roles = {
        (method, path): op.get("x-labd-role")
        for path, item in spec["paths"].items()
        for method, op in item.items()
    }
    assert all(role in RANK for role in roles.values()), roles
    for route, role in EXPECTED_ROLE.items():
        assert roles[route] == role, route
    # nothing but /health is open, and every closed route names the bearer scheme
    assert [r for r, role in roles.items() if role == "public"] == [("get", "/health")]
    for path, item in spec["paths"].items():
        for op in item.values():
            if op["x-labd-role"] != "public":
                assert op["security"] == [{"bearer": [op["x-labd-role"]]}], path
    assert spec["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"


def test_each_role_against_every_route_of_the_schema(server: LiveServer, keys: dict[str, str]) -> None:
    """Generated from /openapi.json: a route added later is checked without touching this test."""
    with _as(server, None) as c:
        spec = c.get("/openapi.json").json()
    callers: list[tuple[str, str | None, int]] = [  # (who, key, rank)
        ("nobody", None, 0),
        ("wrong key", "lab_0123456789ab." + "x" * 43, 0),
        ("disabled viewer", keys["dora"], 0),
        ("viewer", keys["vera"], 1),
        ("operator", keys["otto"], 2),
        ("admin user", keys["ada"], 3),
        ("token file", keys["admin"], 3),
    ]
    checked = 0
    try:
        for path, item in spec["paths"].items():
            url = re.sub(r"\{[^}]+\}", "nosuch", path)
            for method, op in item.items():
                needed = RANK[op["x-labd-role"]]
                for who, key, rank in callers:
                    with _as(server, key) as c:
                        if method == "get" and path == "/live":
                            with c.stream("GET", url) as r:
                                status = r.status_code
                        else:
                            # an empty JSON object: never a valid run, user or replay; nothing moves
                            r = c.request(method, url, json={} if method == "post" else None)
                            status = r.status_code
                    if rank >= needed:
                        assert status not in (401, 403), (who, method, path, r.text)
                    elif key is None:
                        assert status == 401, (who, method, path, r.text)
                    else:
                        assert status == 403, (who, method, path, r.text)
                        if who in ("viewer", "operator"):  # the role needed is named
                            assert f"needs the {op['x-labd-role']} role" in r.json()["message"]
                    checked += 1
                _settle(server)  # an allowed e-stop latched: clear it before the next route
    finally:
        _settle(server)
    assert checked >= 7 * len(EXPECTED_ROLE)


def test_two_authorization_headers_are_refused_and_latch_nothing(
    server: LiveServer, keys: dict[str, str]
) -> None:
    good, wrong = f"Bearer {keys['admin']}", "Bearer not-the-token-at-all"
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        for pair in ([good, wrong], [wrong, good], [good, good]):
            headers = [("Authorization", value) for value in pair]
            r = c.post("/estop", headers=headers)
            assert r.status_code == 400 and "2 Authorization headers" in r.json()["message"], r.text
            assert c.get("/rig", headers=headers).status_code == 400
    with server.client() as c:
        assert c.get("/rig").json()["faults"] == []  # the e-stop was never latched


def test_a_viewer_may_stop_the_rig_but_not_start_or_reset_it(
    server: LiveServer, keys: dict[str, str]
) -> None:
    try:
        with _as(server, keys["vera"]) as c:
            assert c.get("/whoami").json() == {"name": "vera", "role": "viewer"}
            r = c.post("/runs", json={"kind": "trajectory", "duration_s": 0.2, "realtime": False})
            assert r.status_code == 403 and "needs the operator role; vera is a viewer" in r.json()["message"]
            assert c.post("/estop").status_code == 200
            assert c.get("/rig").json()["faults"]
            assert c.post("/reset").status_code == 403
        with _as(server, keys["otto"]) as c:
            assert c.post("/reset").status_code == 200
            assert c.get("/users").status_code == 403
    finally:
        _settle(server)


def test_a_run_names_who_started_it_in_its_record_and_log(server: LiveServer, keys: dict[str, str]) -> None:
    with _as(server, keys["otto"]) as c:
        r = c.post("/runs", json={"kind": "trajectory", "duration_s": 0.2, "realtime": False})
        assert r.status_code == 201, r.text
        run = wait_run_finished(c, r.json()["run_id"])
        assert run["started_by"] == "otto"
        log_path = Path(server.daemon.run(run["run_id"]).log_path)
    with log_path.open("rb") as f:  # the mcap library's own reader, not labd's
        metadata = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert metadata["labd"]["started_by"] == "otto"


def test_rotate_and_disable_take_effect_at_once(server: LiveServer, keys: dict[str, str]) -> None:
    with server.client() as admin:
        first = admin.post("/users", json={"name": "rita", "role": "operator"}).json()["key"]
        with _as(server, first) as c:
            assert c.get("/whoami").json()["name"] == "rita"
        second = admin.post("/users/rita/rotate").json()["key"]
        with _as(server, first) as c:
            assert c.get("/whoami").status_code == 403
        with _as(server, second) as c:
            assert c.get("/whoami").json()["role"] == "operator"
        admin.post("/users/rita/disable")
        with _as(server, second) as c:
            assert c.get("/rig").status_code == 403
        listed = {u["name"]: u for u in admin.get("/users").json()["users"]}
        assert listed["rita"]["disabled"] is True and listed["vera"]["role"] == "viewer"
        assert "key" not in listed["rita"]
        assert admin.post("/users", json={"name": "Bad Name", "role": "viewer"}).status_code == 422
        assert admin.post("/users", json={"name": "rita", "role": "viewer"}).status_code == 409
        assert admin.post("/users", json={"name": "x", "role": "root"}).status_code == 422


def test_the_audit_trail_names_who_from_where_what_and_how(server: LiveServer, keys: dict[str, str]) -> None:
    since = time.time()
    try:
        with _as(server, keys["vera"]) as c:
            c.post("/estop")
            c.post("/reset")  # denied: a viewer
        with _as(server, "lab_0123456789ab." + "y" * 43) as c:
            c.get("/rig")  # a failed sign-in on a read
    finally:
        _settle(server)
    with _as(server, keys["ada"]) as c:
        entries = c.get("/audit", params={"since": since}).json()["entries"]
        assert c.get("/audit", params={"limit": 0}).status_code == 422
        only_vera = c.get("/audit", params={"user": "vera", "since": since}).json()["entries"]
        estops = c.get("/audit", params={"action": "/estop", "since": since}).json()["entries"]
    mine = [(e["user"], e["action"], e["status"], e["outcome"]) for e in reversed(entries)]
    assert mine[:3] == [
        ("vera", "POST /estop", 200, "ok"),
        ("vera", "POST /reset", 403, "denied"),
        ("-", "GET /rig", 403, "denied"),
    ], mine
    assert all(e["address"] == "127.0.0.1" for e in entries)
    denied = next(e for e in entries if e["action"] == "POST /reset" and e["user"] == "vera")
    assert "needs the operator role" in denied["detail"]
    assert {e["user"] for e in only_vera} == {"vera"} and len(only_vera) == 2
    assert [e["action"] for e in estops] == ["POST /estop"]
    # no key is ever written into the trail
    assert not any(k in json.dumps(entries) for k in keys.values())


def test_users_and_audit_from_the_command_line(
    server: LiveServer,
    keys: dict[str, str],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("LABD_URL", server.url)
    monkeypatch.setenv("LABD_TOKEN", keys["admin"])
    assert main(["users", "add", "cli-user", "--role", "operator"]) == 0
    out = capsys.readouterr().out
    key = re.search(r"lab_[0-9a-f]{12}\.\S+", out)
    assert key is not None and "shown once" in out
    with _as(server, key.group(0)) as c:
        assert c.get("/whoami").json() == {"name": "cli-user", "role": "operator"}
    assert main(["users", "list"]) == 0
    assert "cli-user" in capsys.readouterr().out
    assert main(["users", "rotate", "cli-user"]) == 0
    assert re.search(r"lab_[0-9a-f]{12}\.\S+", capsys.readouterr().out)
    assert main(["users", "disable", "cli-user"]) == 0
    capsys.readouterr()
    assert main(["audit", "--user", "token-file", "--action", "/users", "--json"]) == 0
    entries = json.loads(capsys.readouterr().out)["entries"]
    assert {e["detail"] for e in entries} >= {"user cli-user added as operator", "user cli-user disabled"}
    monkeypatch.setenv("LABD_TOKEN", keys["vera"])
    assert main(["users", "list"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "403" in err and "needs the admin role" in err


def test_users_and_audit_survive_a_restart(tmp_path: Path) -> None:
    config = lab_config(tmp_path)
    first = start_server(config)
    try:
        with first.client() as c:
            key = c.post("/users", json={"name": "kept", "role": "viewer"}).json()["key"]
    finally:
        first.stop()
    second = start_server(config)
    try:
        with _as(second, key) as c:
            assert c.get("/whoami").json() == {"name": "kept", "role": "viewer"}
        with second.client() as c:
            actions = [e["detail"] for e in c.get("/audit").json()["entries"]]
        assert "user kept added as viewer" in actions
    finally:
        second.stop()


def test_without_a_database_the_token_file_and_the_estop_work_and_nothing_changes(tmp_path: Path) -> None:
    (tmp_path / "state").write_text("a file where the state folder should be")
    live = start_server(lab_config(tmp_path))
    try:
        with live.client() as c:
            r = c.get("/users")
            assert r.status_code == 503 and f"state.dir: {tmp_path / 'state'}" in r.json()["message"]
            assert c.post("/estop").status_code == 200
            assert c.get("/rig").json()["faults"]
            # nothing can be put on the audit trail: a reset is refused and the fault stays latched
            r = c.post("/reset")
            assert r.status_code == 503 and "audit trail cannot be written" in r.json()["message"]
            assert c.get("/rig").json()["faults"]
            assert c.get("/audit").status_code == 503
            assert c.get("/health").json()["state_database"]["ok"] is False
    finally:
        live.stop()
