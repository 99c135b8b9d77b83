"""`labd serve` as a subprocess on loopback (optionally with the Foxglove stream), and headless Chromium."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from labd.api.auth import new_token

#: Debian's chromium (the Makefile's `browser` target installs it); Playwright's own download is not used
CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser")
CHROMIUM_ARGS = [
    "--no-sandbox", "--headless", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip


def chromium_path() -> str | None:
    for path in CHROMIUM_CANDIDATES:
        if Path(path).is_file():
            return path
    return shutil.which("chromium")


def require_chromium() -> str:
    """Chromium's path, or the calling test module is skipped, saying how to get it."""
    path = chromium_path()
    if path is None:
        pytest.skip(
            "no Chromium here: `make browser` installs Debian's chromium (it needs root and apt-get)",
            allow_module_level=True,
        )
    return path


@contextmanager
def chromium_page(profile: Path, timeout_ms: int, **options: Any) -> Iterator[tuple[Any, list[str]]]:
    """A headless Chromium page on a fresh profile, and the uncaught JavaScript errors it raises (for the
    caller to check once the page is closed). Call :func:`require_chromium` at the module's top first."""
    from playwright.sync_api import sync_playwright  # imported only where a browser test runs

    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(profile), executable_path=require_chromium(), args=CHROMIUM_ARGS, headless=True, **options
        )
        context.set_default_timeout(timeout_ms)
        page = context.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        try:
            yield page, errors
        finally:
            context.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@dataclass
class Served:
    proc: subprocess.Popen[bytes]
    url: str
    token: str
    runs_dir: Path
    foxglove_port: int | None

    def client(self, *, token: bool = True) -> httpx.Client:
        headers = {"Authorization": f"Bearer {self.token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=30)

    def wait_idle(self, timeout_s: float = 60.0) -> dict[str, Any]:
        """Until no run is active; the rig."""
        deadline = time.monotonic() + timeout_s
        with self.client() as c:
            while True:
                rig: dict[str, Any] = c.get("/rig").json()
                if rig["active_run"] is None or rig["run_state"] in ("done", "failed", "aborted", "idle"):
                    return rig
                if time.monotonic() > deadline:
                    raise TimeoutError(f"run {rig['active_run']} still {rig['run_state']}")
                time.sleep(0.05)


@contextmanager
def labd_serve(
    tmp: Path, *extra: str, foxglove: bool = False, prefix: Sequence[str] = ()
) -> Iterator[Served]:
    """`labd serve` on a free loopback port with logs and the token under ``tmp``; killed on exit.
    ``prefix`` runs it under another command (``setpriv …``, to drop root's file permission bypass)."""
    new_token(tmp / "token")
    port = free_port()
    fox = free_port() if foxglove else None
    cmd = [
        *prefix, sys.executable, "-m", "labd.cli", "serve",
        "--set", f"log.dir={json.dumps(str(tmp / 'runs'))}",
        "--set", f"api.token_file={json.dumps(str(tmp / 'token'))}",
        "--set", f"state.dir={json.dumps(str(tmp / 'state'))}",
        "--set", f"params.dir={json.dumps(str(tmp / 'params'))}",
        "--port", str(port), *(["--foxglove", str(fox)] if fox else []), *extra,
    ]  # fmt: skip
    log = (tmp / "serve.log").open("wb")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    served = Served(proc, f"http://127.0.0.1:{port}", (tmp / "token").read_text().strip(), tmp / "runs", fox)
    try:
        deadline = time.monotonic() + 120
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"labd serve exited {proc.returncode}: {(tmp / 'serve.log').read_text()}")
            try:
                if httpx.get(f"{served.url}/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError("labd serve did not answer in 120 s")
            time.sleep(0.1)
        yield served
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        log.close()
