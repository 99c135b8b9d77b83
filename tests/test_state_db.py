"""The state database on real SQLite files: migrations from an empty file and from the previous version,
WAL mode seen by an independent connection, and clear errors for damaged, foreign and linked files."""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path

import pytest

from labd.state.audit import AuditTrail
from labd.state.db import DB_NAME, MIGRATIONS, Database, StateError, state_dir
from labd.state.users import Role, UserExists, UserNotFound, Users


def _tables(path: Path) -> set[str]:
    with sqlite3.connect(path) as conn:
        return {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}


def test_an_empty_folder_gets_the_newest_schema_in_wal_mode(tmp_path: Path) -> None:
    folder = tmp_path / "state"
    db = Database.open(folder)
    try:
        assert db.version == len(MIGRATIONS) >= 2
    finally:
        db.close()
    path = folder / DB_NAME
    assert oct(folder.stat().st_mode & 0o777) == "0o700" and oct(path.stat().st_mode & 0o777) == "0o600"
    # an independent connection sees what the daemon's did: the version, the tables, WAL mode
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == len(MIGRATIONS)
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert {"users", "audit", "queue"} <= _tables(path)


def test_an_empty_file_is_migrated(tmp_path: Path) -> None:
    (tmp_path / DB_NAME).write_bytes(b"")  # sqlite treats a zero-length file as an empty database
    db = Database.open(tmp_path)
    assert db.version == len(MIGRATIONS)
    db.close()


@pytest.mark.parametrize("version", range(1, len(MIGRATIONS)))
def test_each_earlier_version_is_migrated_and_keeps_its_users(tmp_path: Path, version: int) -> None:
    path = tmp_path / DB_NAME
    with sqlite3.connect(path) as conn:  # a database as that version of the schema left it
        for step in MIGRATIONS[:version]:
            conn.executescript(step)
        conn.execute(
            "INSERT INTO users VALUES ('ada', 'operator', 'abcdefabcdef', x'00', x'00', 1.0, 1.0, NULL)"
        )
        conn.execute(f"PRAGMA user_version = {version}")
    db = Database.open(tmp_path)
    try:
        assert db.version == len(MIGRATIONS)
        assert [(u.name, u.role) for u in Users(db).list()] == [("ada", Role.OPERATOR)]
        AuditTrail(db).record(user="ada", address="127.0.0.1", action="POST /estop", status=200)
        assert [e.user for e in AuditTrail(db).query()] == ["ada"]
    finally:
        db.close()


def test_a_database_from_a_newer_labd_is_refused_untouched(tmp_path: Path) -> None:
    path = tmp_path / DB_NAME
    with sqlite3.connect(path) as conn:
        conn.execute("PRAGMA user_version = 99")
    with pytest.raises(StateError, match=r"schema version 99 is newer than this labd's"):
        Database.open(tmp_path)
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 99


def test_a_damaged_file_is_one_clear_error(tmp_path: Path) -> None:
    (tmp_path / DB_NAME).write_bytes(b"this is not sqlite at all " * 100)
    with pytest.raises(StateError) as info:
        Database.open(tmp_path)
    message = str(info.value)
    assert str(tmp_path / DB_NAME) in message and "damaged" in message and "\n" not in message


def test_links_are_not_followed(tmp_path: Path) -> None:
    elsewhere = tmp_path / "elsewhere.sqlite3"
    Database.open(tmp_path / "real").close()
    os.rename(tmp_path / "real" / DB_NAME, elsewhere)
    (tmp_path / "real" / DB_NAME).symlink_to(elsewhere)
    with pytest.raises(StateError, match="not a regular file"):
        Database.open(tmp_path / "real")
    (tmp_path / "linked").symlink_to(tmp_path / "real", target_is_directory=True)
    with pytest.raises(StateError, match=r"state\.dir: .* is not a directory"):
        Database.open(tmp_path / "linked")


def test_state_dir_follows_the_config_then_systemd_then_xdg(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/labd:/var/lib/other")
    assert state_dir("") == Path("/var/lib/labd")  # systemd's StateDirectory=
    assert state_dir("/srv/labd") == Path("/srv/labd")
    monkeypatch.delenv("STATE_DIRECTORY")
    monkeypatch.setenv("XDG_STATE_HOME", "/home/u/.state")
    assert state_dir("") == Path("/home/u/.state/labd")


def test_keys_are_stored_hashed_and_checked(tmp_path: Path) -> None:
    db = Database.open(tmp_path)
    try:
        users = Users(db)
        ada, key = users.add("ada", Role.OPERATOR)
        assert ada.role is Role.OPERATOR and key.startswith("lab_")
        raw = (tmp_path / DB_NAME).read_bytes() + (tmp_path / f"{DB_NAME}-wal").read_bytes()
        assert key.encode() not in raw and key.split(".")[1].encode() not in raw  # only the hash is kept
        checked = users.check(key)
        assert checked is not None and checked.name == "ada"
        assert users.check(key[:-1] + ("A" if key[-1] != "A" else "B")) is None
        assert users.check("lab_000000000000." + "x" * 43) is None
        with pytest.raises(UserExists):
            users.add("ada", Role.VIEWER)
        _, new_key = users.rotate("ada")
        assert users.check(key) is None and users.check(new_key) is not None
        users.disable("ada")
        assert users.check(new_key) is None
        with pytest.raises(UserNotFound):
            users.disable("nobody")
    finally:
        db.close()


def test_the_trail_lists_requests_in_the_order_they_arrived_not_written(tmp_path: Path) -> None:
    # the e-stop is answered before it is recorded: a later request's entry can be written first
    db = Database.open(tmp_path)
    try:
        trail = AuditTrail(db)
        trail.begin(user="ada", address="127.0.0.1", action="POST /reset", at=1000.5)
        trail.record(user="vera", address="127.0.0.1", action="POST /estop", status=200, at=1000.0)
        trail.record(user="ada", address="127.0.0.1", action="POST /runs", status=201, at=1001.0)
        assert [e.action for e in trail.query()] == ["POST /runs", "POST /reset", "POST /estop"]
        assert [e.action for e in trail.query(until=1000.5)] == ["POST /estop"]
    finally:
        db.close()
