"""Bearer-token access: the token file, the users' keys, and the one rule that decides who is asking.

The token lives in one file (``api.token_file``) readable by its owner only, like an ssh key: the
daemon refuses to start when the file is missing, empty or readable by group or others. It is the
admin key of the lab (so setups from before users keep working); people get their own keys
(``labd users add``, :mod:`labd.state.users`).

:func:`authenticate` is the only place that reads the ``Authorization`` header: the request guard,
the route dependencies and the audit trail all use its one answer. A request with more than one
``Authorization`` header is refused (400) whatever they hold. :meth:`KeyCheck.accepts_viewer_key`
is the same key check for servers that are not HTTP routes (the Foxglove stream).
"""

from __future__ import annotations

import hmac
import os
import secrets
import stat
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from labd.core.errors import ConfigError
from labd.state.db import StateError
from labd.state.users import Role, Users

#: bytes of randomness in a new token (256 bits, URL-safe base64)
TOKEN_BYTES = 32


def token_path(path: str | os.PathLike[str]) -> Path:
    """The token file's path with ``~`` expanded."""
    return Path(os.path.expanduser(os.fspath(path)))


def new_token(path: str | os.PathLike[str], *, force: bool = False) -> Path:
    """Write a fresh random token to ``path`` with owner-only permissions (0600; parent 0700 if new).

    Refuses to replace an existing file unless ``force``.
    """
    target = token_path(path)
    if target.exists() and not force:
        raise ConfigError(f"api.token_file: {target} already exists (use --force to replace it)")
    target.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    token = secrets.token_urlsafe(TOKEN_BYTES)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, (token + "\n").encode("ascii"))
        os.fchmod(fd, 0o600)  # the umask cannot widen it, but an odd one could narrow it oddly
    finally:
        os.close(fd)
    os.replace(tmp, target)
    return target


def read_token(path: str | os.PathLike[str], *, check_permissions: bool = True) -> str:
    """The token stored in ``path``; a :class:`ConfigError` naming ``api.token_file`` if unusable."""
    target = token_path(path)
    try:
        info = target.stat()
        text = target.read_text(encoding="ascii").strip()
    except FileNotFoundError as err:
        raise ConfigError(
            f"api.token_file: {target} does not exist (create it with `labd token new`)"
        ) from err
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"api.token_file: cannot read {target}: {err}") from err
    if check_permissions and info.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(
            f"api.token_file: {target} is accessible by group or others "
            f"(mode {stat.S_IMODE(info.st_mode):o}); run `chmod 600 {target}`"
        )
    if len(text) < 16 or any(c.isspace() for c in text):
        raise ConfigError(
            f"api.token_file: {target} does not hold a token (create one with `labd token new`)"
        )
    return text


def token_matches(expected: str, offered: str) -> bool:
    """Constant-time comparison, so response timing does not leak how much of a guess was right."""
    return hmac.compare_digest(expected.encode("utf-8"), offered.encode("utf-8"))


#: ASGI scope key of the answer of :func:`authenticate` for the request
AUTH = "labd.auth"
#: methods that change nothing (open to nobody-in-particular under api.public_read)
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
#: the answer to a request that needs a key and has none
NO_TOKEN = "a bearer token is required (Authorization: Bearer <token>)"
#: the name the audit trail gives whoever signs in with the token file
TOKEN_FILE_USER = "token-file"
#: who pressed the e-stop with a key that could not be checked (the users could not be read)
UNVERIFIED_USER = "unverified-key"


@dataclass(frozen=True)
class Principal:
    """Who is asking, and with which role."""

    name: str
    role: Role


@dataclass(frozen=True)
class Refusal:
    """Credentials that were offered and refused; ``failed_sign_in`` when a key was simply wrong."""

    status: int
    message: str
    failed_sign_in: bool = False
    unverifiable: bool = False  # a key offered while the users cannot be read: neither good nor bad


class KeyCheck:
    """The daemon's one answer to "whose key is this?": the token file's (admin) or a user's."""

    def __init__(self, token: str, users: Users | None) -> None:
        self.token = token
        self.users = users

    def user_for_key(self, key: str) -> Principal | None:
        """The active user this key belongs to, else None. May cost one scrypt (see :meth:`quick`)."""
        if not key:
            return None
        if token_matches(self.token, key):
            return Principal(TOKEN_FILE_USER, Role.ADMIN)
        if self.users is None:
            return None
        user = self.users.check(key)
        return None if user is None else Principal(user.name, user.role)

    def accepts_viewer_key(self, key: str) -> bool:
        """True for the key of any active user (every role may watch): what the Foxglove server asks."""
        try:
            return self.user_for_key(key) is not None
        except StateError:  # the users cannot be read: a key not seen before is not accepted
            return False

    def quick(self, key: str) -> bool:
        """True when checking ``key`` costs no KDF (the token file's, a key seen before, or malformed)."""
        return self.users is None or token_matches(self.token, key) or self.users.cheap(key)


def bearer_key(headers: Iterable[tuple[bytes, bytes]]) -> str | Refusal | None:
    """The offered bearer key; None when there is none; a :class:`Refusal` for two or more headers."""
    values = [value for name, value in headers if name.lower() == b"authorization"]
    if not values:
        return None
    if len(values) > 1:
        return Refusal(400, f"{len(values)} Authorization headers: send exactly one")
    scheme, _, offered = values[0].decode("latin-1").partition(" ")
    if scheme.lower() != "bearer" or not offered.strip():
        return None
    return offered.strip()


def authenticate(keys: KeyCheck, headers: Iterable[tuple[bytes, bytes]]) -> Principal | Refusal | None:
    """Who sent these request headers: a :class:`Principal`, a :class:`Refusal`, or None (nobody)."""
    key = bearer_key(headers)
    if key is None or isinstance(key, Refusal):
        return key
    try:
        principal = keys.user_for_key(key)
    except StateError as err:  # a key not seen before, and the users cannot be read: 503, not a 500
        return Refusal(503, f"the key cannot be checked: {err}", unverifiable=True)
    if principal is None:
        return Refusal(403, "the bearer token is not valid", failed_sign_in=True)
    return principal


def estop_caller(who: Principal | Refusal | None) -> Principal | Refusal | None:
    """Who may press the e-stop: anyone who may see the rig, and while the users cannot be read, anyone
    offering a key (stopping is never the dangerous direction; the audit trail says it was unverified)."""
    if isinstance(who, Refusal) and who.unverifiable:
        return Principal(UNVERIFIED_USER, Role.VIEWER)
    return who


def authorize(
    who: Principal | Refusal | None, needed: Role | None, *, public_read: bool, safe_method: bool
) -> Principal | Refusal | None:
    """The caller, if ``who`` may use a route that needs ``needed`` (None: open to all), else a refusal.

    ``api.public_read`` lets nobody-in-particular read (GET) what a viewer may read, never write.
    """
    if isinstance(who, Refusal):
        return who
    if needed is None:
        return who
    if who is None:
        if public_read and safe_method and needed is Role.VIEWER:
            return None
        return Refusal(401, NO_TOKEN)
    if who.role < needed:
        return Refusal(
            403, f"this needs the {needed.label} role; {who.name} is {_article(who.role)} {who.role.label}"
        )
    return who


def _article(role: Role) -> str:
    return "an" if role.label[0] in "aeiou" else "a"
