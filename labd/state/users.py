"""People, their roles and their API keys (stored as scrypt hashes, compared in constant time).

A key reads ``lab_<key id>.<secret>``: the key id finds the user's row, so a wrong key costs one
scrypt at most and an unknown one none; the secret is checked against its salted scrypt hash.
A key that passed is remembered (by its SHA-256) until any user changes, so each request after the
first costs microseconds: ``POST /estop`` from a signed-in viewer is not held up by the KDF.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import re
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Any

from labd.core.errors import LabError
from labd.state.db import Database

#: scrypt cost (interactive-login strength: 16 MiB of memory per check)
SCRYPT_N = 2**14
SCRYPT_R = 8
SCRYPT_P = 1
#: keys remembered after a successful check (all forgotten when any user changes)
CACHE_SIZE = 1024

KEY_PREFIX = "lab_"
_KEY = re.compile(r"lab_([0-9a-f]{12})\.([A-Za-z0-9_-]{32,64})")
NAME = re.compile(r"[a-z][a-z0-9._-]{0,31}")


class Role(enum.IntEnum):
    """What a person may do; each role may do everything the one below it may."""

    VIEWER = 1  # reads everything, presses e-stop
    OPERATOR = 2  # starts, stops and queues runs, resets faults
    ADMIN = 3  # manages users and parameter sets, changes the daemon's configuration

    @property
    def label(self) -> str:
        return self.name.lower()

    @classmethod
    def parse(cls, text: str) -> Role:
        try:
            return cls[text.strip().upper()]
        except KeyError:
            names = ", ".join(r.label for r in cls)
            raise UserError(f"role: {text!r} is not one of {names}") from None


class UserError(LabError, ValueError):
    """A user change that cannot be made: a bad name or role."""


class UserNotFound(UserError, LookupError):
    """No user of that name."""


class UserExists(UserError):
    """A user of that name exists already."""


@dataclass(frozen=True)
class User:
    """A person as the daemon knows them (never their key)."""

    name: str
    role: Role
    created_at: float
    key_set_at: float
    disabled_at: float | None

    @property
    def active(self) -> bool:
        return self.disabled_at is None

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "role": self.role.label,
            "created_at": self.created_at,
            "key_set_at": self.key_set_at,
            "disabled": not self.active,
            "disabled_at": self.disabled_at,
        }


def _hash(secret: str, salt: bytes) -> bytes:
    return hashlib.scrypt(
        secret.encode("ascii"), salt=salt, n=SCRYPT_N, r=SCRYPT_R, p=SCRYPT_P, maxmem=64 * 2**20, dklen=32
    )


def _new_key() -> tuple[str, str, bytes, bytes]:
    """(key, key id, salt, hash) of a fresh key."""
    key_id = secrets.token_hex(6)
    secret = secrets.token_urlsafe(32)
    salt = secrets.token_bytes(16)
    return f"{KEY_PREFIX}{key_id}.{secret}", key_id, salt, _hash(secret, salt)


class Users:
    """The users table, and the one place a key is turned into a user."""

    def __init__(self, db: Database) -> None:
        self.db = db
        self._known: dict[bytes, User] = {}  # sha256(key) -> user, of keys that passed scrypt
        self._lock = threading.Lock()

    def add(self, name: str, role: Role) -> tuple[User, str]:
        """A new user and their key (returned once; only its hash is stored)."""
        _check_name(name)
        key, key_id, salt, digest = _new_key()
        now = time.time()
        with self.db.write() as cur:
            if cur.execute("SELECT 1 FROM users WHERE name = ?", (name,)).fetchone():
                raise UserExists(f"user: {name!r} exists already (rotate its key with `labd users rotate`)")
            cur.execute(
                "INSERT INTO users (name, role, key_id, key_salt, key_hash, created_at, key_set_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                (name, role.label, key_id, salt, digest, now, now),
            )
        self._forget()
        return self.get(name), key

    def rotate(self, name: str) -> tuple[User, str]:
        """A new key for ``name``; the old one stops working at once. Re-enables a disabled user."""
        key, key_id, salt, digest = _new_key()
        with self.db.write() as cur:
            cur.execute(
                "UPDATE users SET key_id = ?, key_salt = ?, key_hash = ?, key_set_at = ?, disabled_at = NULL "
                "WHERE name = ?",
                (key_id, salt, digest, time.time(), name),
            )
            if cur.rowcount != 1:
                raise UserNotFound(f"user: no user named {name!r}")
        self._forget()
        return self.get(name), key

    def disable(self, name: str) -> User:
        """The user's key stops working at once; the row stays for the audit trail."""
        with self.db.write() as cur:
            cur.execute(
                "UPDATE users SET disabled_at = COALESCE(disabled_at, ?) WHERE name = ?", (time.time(), name)
            )
            if cur.rowcount != 1:
                raise UserNotFound(f"user: no user named {name!r}")
        self._forget()
        return self.get(name)

    def get(self, name: str) -> User:
        rows = self.db.read(
            "SELECT name, role, created_at, key_set_at, disabled_at FROM users WHERE name = ?", (name,)
        )
        if not rows:
            raise UserNotFound(f"user: no user named {name!r}")
        return _user(rows[0])

    def list(self) -> list[User]:
        rows = self.db.read("SELECT name, role, created_at, key_set_at, disabled_at FROM users ORDER BY name")
        return [_user(r) for r in rows]

    def check(self, key: str) -> User | None:
        """The active user whose key this is, else None (compared in constant time)."""
        match = _KEY.fullmatch(key)
        if match is None:
            return None
        fingerprint = hashlib.sha256(key.encode("ascii")).digest()
        with self._lock:
            known = self._known.get(fingerprint)
        if known is not None:  # only this daemon changes users, and every change forgets them all
            return known
        rows = self.db.read(
            "SELECT name, key_salt, key_hash FROM users WHERE key_id = ? AND disabled_at IS NULL",
            (match.group(1),),
        )
        if not rows:
            return None
        row = rows[0]
        if not hmac.compare_digest(_hash(match.group(2), bytes(row["key_salt"])), bytes(row["key_hash"])):
            return None
        try:
            user = self.get(str(row["name"]))
        except UserNotFound:
            return None
        with self._lock:
            if len(self._known) >= CACHE_SIZE:
                self._known.clear()
            self._known[fingerprint] = user
        return user if user.active else None

    def cheap(self, key: str) -> bool:
        """True when :meth:`check` of ``key`` needs no scrypt (malformed, or already seen)."""
        if _KEY.fullmatch(key) is None:
            return True
        with self._lock:
            return hashlib.sha256(key.encode("ascii")).digest() in self._known

    def _forget(self) -> None:
        with self._lock:
            self._known.clear()


def _check_name(name: str) -> None:
    if not NAME.fullmatch(name):
        raise UserError(f"name: {name!r} is not a user name (1-32 of a-z 0-9 . _ -, starting with a letter)")


def _user(row: Any) -> User:
    return User(
        name=str(row["name"]),
        role=Role.parse(str(row["role"])),
        created_at=float(row["created_at"]),
        key_set_at=float(row["key_set_at"]),
        disabled_at=None if row["disabled_at"] is None else float(row["disabled_at"]),
    )
