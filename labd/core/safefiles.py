"""Opening files safely: regular files inside a folder, no link followed, never blocking.

The daemon's folders (``log.dir`` and what it makes below it) hold what anyone with write access to
them put there, so a name found there is opened component by component from a directory descriptor
(``openat``) with ``O_NOFOLLOW``: a symbolic link anywhere below the folder is refused, not followed,
and ``..`` cannot be named. The last component is opened ``O_NONBLOCK`` (a FIFO or a device answers
at once instead of hanging the open) and must then be a regular file (``fstat``); where a file is
parsed its size is capped. A check on the opened descriptor's own path confirms it is still inside.

For a path a user names on the command line the folder is that path's parent: the user chose it, and
the file itself must still be a regular file, not a link, FIFO or device.

Folders the daemon writes into are its own: made by it (``0o755`` at most), or found as a real
directory, not a link, owned by the user it runs as (:func:`own_dir`).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import stat
import threading
from collections.abc import Iterator
from pathlib import Path, PurePath

from labd.core.errors import UnsafeFileError

_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_DIR = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | _CLOEXEC
_READ = os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW | _CLOEXEC
_WRITE = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NONBLOCK | os.O_NOFOLLOW | _CLOEXEC


def _parts(relative: str | PurePath) -> tuple[str, ...]:
    parts = PurePath(relative).parts
    if not parts or PurePath(relative).is_absolute() or any(p in ("", ".", "..") for p in parts):
        raise UnsafeFileError(f"{str(relative)[:60]!r} is not a name inside the folder")
    return parts


def _refusal(name: str, err: OSError, dir_fd: int | None = None, part: str = "") -> UnsafeFileError:
    """The refusal naming what ``name`` is (a link, FIFO …), from the entry itself when it can."""
    why = err.strerror or str(err)
    if err.errno == errno.ENOENT:
        why = "no such file"
    elif err.errno in (errno.ELOOP, errno.ENOTDIR):
        why = "a symbolic link (links are not followed)" if err.errno == errno.ELOOP else "not a folder"
        if dir_fd is not None:
            with contextlib.suppress(OSError):
                mode = os.stat(part, dir_fd=dir_fd, follow_symlinks=False).st_mode
                why = "a symbolic link (links are not followed)" if stat.S_ISLNK(mode) else _kind(mode)
    refused = UnsafeFileError(f"{name[:60]}: {why}")
    refused.errno = err.errno
    return refused


def _walk(
    folder: str | os.PathLike[str], parts: tuple[str, ...], *, create: bool = False, owner: int | None = None
) -> int:
    """A descriptor of ``folder/parts…`` (each component opened O_NOFOLLOW from the one before; made
    when missing if ``create``; owned by the user ``owner`` when given)."""
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY | _CLOEXEC)
    except OSError as err:
        raise _refusal(os.fspath(folder), err) from None
    try:
        for part in parts:
            if create:
                with contextlib.suppress(FileExistsError):
                    os.mkdir(part, 0o755, dir_fd=fd)
            try:
                nxt = os.open(part, _DIR, dir_fd=fd)
            except OSError as err:
                raise _refusal(part, err, fd, part) from None
            os.close(fd)
            fd = nxt
            uid = os.fstat(fd).st_uid
            if owner is not None and uid != owner:
                raise UnsafeFileError(f"{part[:60]}: a folder of another user (uid {uid}), not this daemon's")
    except BaseException:
        os.close(fd)
        raise
    return fd


def _check_inside(fd: int, folder: str | os.PathLike[str], name: str) -> None:
    """The opened descriptor's own path is below ``folder`` (Linux names it in /proc/self/fd)."""
    try:
        actual = os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        return  # no /proc: the component-wise O_NOFOLLOW walk is the guarantee
    root = os.path.realpath(folder)
    if os.path.commonpath([root, actual]) != root:
        raise UnsafeFileError(f"{name[:60]}: resolves outside its folder")


def open_inside(
    folder: str | os.PathLike[str], relative: str | PurePath, *, max_bytes: int | None = None
) -> int:
    """A read-only descriptor of the regular file ``folder/relative`` (blocking reads restored).

    Raises :class:`UnsafeFileError` (an ``OSError``, with ``errno``) for a link on any component, a
    FIFO, device or folder, a file larger than ``max_bytes``, or a missing one.
    """
    parts = _parts(relative)
    name = "/".join(parts)
    dfd = _walk(folder, parts[:-1])
    try:
        try:
            fd = os.open(parts[-1], _READ, dir_fd=dfd)
        except OSError as err:
            raise _refusal(name, err, dfd, parts[-1]) from None
    finally:
        os.close(dfd)
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise UnsafeFileError(f"{name[:60]}: not a regular file ({_kind(info.st_mode)})")
        if max_bytes is not None and info.st_size > max_bytes:
            raise UnsafeFileError(f"{name[:60]}: {info.st_size} bytes is more than the {max_bytes} allowed")
        _check_inside(fd, folder, name)
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~os.O_NONBLOCK)
    except BaseException:
        os.close(fd)
        raise
    return fd


def open_file(
    path: str | os.PathLike[str], *, root: str | os.PathLike[str] | None = None, max_bytes: int | None = None
) -> int:
    """:func:`open_inside` for ``path``: below ``root`` when given, else in the folder ``path`` names."""
    p = Path(path)
    if root is None:
        return open_inside(p.parent, p.name, max_bytes=max_bytes)
    try:
        relative = p.relative_to(root)
    except ValueError:
        raise UnsafeFileError(f"{str(p)[-60:]}: not inside its folder") from None
    return open_inside(root, relative, max_bytes=max_bytes)


def read_file(
    path: str | os.PathLike[str], *, max_bytes: int, root: str | os.PathLike[str] | None = None
) -> bytes:
    """The bytes of the regular file ``path`` (at most ``max_bytes``; more is an UnsafeFileError)."""
    fd = open_file(path, root=root, max_bytes=max_bytes)
    with os.fdopen(fd, "rb") as f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:  # it grew after the fstat
        raise UnsafeFileError(f"{Path(path).name[:60]}: more than the {max_bytes} bytes allowed")
    return data


def regular_files(folder: str | os.PathLike[str], suffix: str) -> tuple[list[Path], list[str]]:
    """The regular files ``*suffix`` directly in ``folder`` (oldest first), and what was skipped, why.

    Nothing is opened (a FIFO cannot block); links, FIFOs, devices and folders are skipped.
    """
    found: list[tuple[float, Path]] = []
    skipped: list[str] = []
    with os.scandir(folder) as entries:
        for entry in entries:
            if not entry.name.endswith(suffix):
                continue
            try:
                info = entry.stat(follow_symlinks=False)
            except OSError:
                continue
            if stat.S_ISREG(info.st_mode):
                found.append((info.st_mtime, Path(entry.path)))
            else:
                skipped.append(f"{entry.name[:60]} ({_kind(info.st_mode)})")
    found.sort(key=lambda item: item[0])
    return [p for _, p in found], skipped


def is_regular(path: str | os.PathLike[str]) -> bool:
    """``path`` itself (not a link to one) is a regular file."""
    try:
        return stat.S_ISREG(os.lstat(path).st_mode)
    except OSError:
        return False


def own_dir(root: str | os.PathLike[str], relative: str | PurePath) -> int:
    """A descriptor of the folder ``root/relative``, each missing component made here; refused unless
    every component below ``root`` is a real folder (not a link) of this process's user."""
    parts = _parts(relative)
    fd = _walk(root, parts, create=True, owner=os.geteuid())
    try:
        _check_inside(fd, root, "/".join(parts))
    except BaseException:
        os.close(fd)
        raise
    return fd


def open_dir(root: str | os.PathLike[str], relative: str | PurePath) -> int:
    """A descriptor of the existing folder ``root/relative``, no link followed below ``root``."""
    return _walk(root, _parts(relative))


def create_in(dir_fd: int, name: str) -> int:
    """A write descriptor of the new or truncated regular file ``name`` in the folder ``dir_fd``."""
    (part,) = _parts(name)
    try:
        fd = os.open(part, _WRITE, 0o644, dir_fd=dir_fd)
    except OSError as err:
        raise _refusal(part, err, dir_fd, part) from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise UnsafeFileError(f"{part[:60]}: not a regular file")
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~os.O_NONBLOCK)
    except BaseException:
        os.close(fd)
        raise
    return fd


def names_in(dir_fd: int) -> list[str]:
    """The regular files (not links) directly in the folder ``dir_fd``, sorted."""
    out = []
    for name in os.listdir(dir_fd):
        with contextlib.suppress(OSError):
            if stat.S_ISREG(os.stat(name, dir_fd=dir_fd, follow_symlinks=False).st_mode):
                out.append(name)
    return sorted(out)


class FileChunks:
    """The first ``limit`` bytes of the file behind ``fd``, ``size`` at a time, for a streamed response.

    Owns ``fd``: closed once the last byte is read, or by :meth:`close` (idempotent; the response's
    background task calls it, so a client that went away early leaves no descriptor behind).
    """

    def __init__(self, fd: int, *, limit: int, size: int = 1 << 16) -> None:
        self._fd = fd
        self._limit = limit
        self._size = size
        self._lock = threading.Lock()  # iterated in a worker thread, closed from the event loop

    def __iter__(self) -> Iterator[bytes]:
        offset = 0
        while offset < self._limit:
            with self._lock:
                if self._fd < 0:
                    return
                block = os.pread(self._fd, min(self._size, self._limit - offset), offset)
            if not block:
                break
            offset += len(block)
            yield block
        self.close()

    def close(self) -> None:
        with self._lock:
            fd, self._fd = self._fd, -1
        if fd >= 0:
            os.close(fd)


def _kind(mode: int) -> str:
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"
