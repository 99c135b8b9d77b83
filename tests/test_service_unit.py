"""The systemd unit, `labd install-service` and the token file (no daemon needed)."""

from __future__ import annotations

import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from labd.api.auth import new_token, read_token, token_matches
from labd.cli import main as cli_main
from labd.commands.serve_cmd import UNIT_FILE, unit_text
from labd.core.errors import ConfigError


def _unit_settings(text: str) -> dict[str, list[str]]:
    """Key → values of a unit file (systemd allows a key more than once)."""
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith(("#", "[")):
            continue
        key, _, value = line.partition("=")
        out.setdefault(key, []).append(value)
    return out


def test_unit_is_a_hardened_notify_service_with_a_watchdog() -> None:
    s = _unit_settings(UNIT_FILE.read_text())
    assert s["Type"] == ["notify"]
    assert float(s["WatchdogSec"][0]) > 0
    assert s["Restart"] == ["on-failure"]
    assert s["User"] == ["labd"] and s["NoNewPrivileges"] == ["yes"]
    assert s["ProtectSystem"] == ["strict"] and s["ProtectHome"] == ["yes"] and s["PrivateTmp"] == ["yes"]
    assert s["KillMode"] == ["mixed"]  # SIGTERM to the daemon only: it stops the loop itself
    exec_start = s["ExecStart"][0]
    assert " serve " in exec_start
    # the log directory the daemon is told to use is one it may write under ProtectSystem=strict
    log_dir = exec_start.split("log.dir=", 1)[1].split()[0]
    writable = s["ReadWritePaths"][0].split()
    assert any(log_dir == w or log_dir.startswith(w.rstrip("/") + "/") for w in writable)
    token = exec_start.split("api.token_file=", 1)[1].split()[0]
    assert any(token.startswith(w.rstrip("/") + "/") for w in writable)


def _installed_labd() -> str:
    """The ``labd`` script installed with the interpreter running the tests (beside it in a venv)."""
    beside = Path(sys.executable).with_name("labd")
    found = str(beside) if beside.is_file() else shutil.which("labd")
    if found is None:
        pytest.skip(f"no labd script beside {sys.executable} or on PATH: labd is not installed")
    return found


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed here")
def test_systemd_analyze_verify_accepts_the_installed_unit(tmp_path: Path) -> None:
    labd = _installed_labd()
    unit = tmp_path / "labd.service"
    unit.write_text(unit_text(labd))
    out = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "labd.service" not in out.stderr, out.stderr  # no warning about our unit


def test_install_service_writes_the_unit_with_this_labd(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli_main(["install-service", "--unit-dir", str(tmp_path)]) == 0
    text = (tmp_path / "labd.service").read_text()
    exec_start = _unit_settings(text)["ExecStart"][0]
    assert Path(exec_start.split()[0]).name == "labd" and Path(exec_start.split()[0]).exists()
    assert "systemctl daemon-reload" in capsys.readouterr().out
    assert cli_main(["install-service", "--dry-run"]) == 0
    assert "Type=notify" in capsys.readouterr().out


def test_token_new_is_owner_only_and_never_overwritten_silently(tmp_path: Path) -> None:
    path = tmp_path / "fresh" / "token"
    new_token(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    first = read_token(path)
    assert len(first) >= 40  # 32 random bytes, URL-safe base64
    with pytest.raises(ConfigError, match="already exists"):
        new_token(path)
    assert read_token(path) == first
    new_token(path, force=True)
    second = read_token(path)
    assert second != first and token_matches(second, second) and not token_matches(second, first)
    assert not token_matches(second, second[:-1]) and not token_matches(second, "")
    path.chmod(0o640)
    with pytest.raises(ConfigError, match="chmod 600"):
        read_token(path)


def test_token_new_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "t"
    assert cli_main(["token", "new", "--file", str(target), "--print"]) == 0
    out = capsys.readouterr().out
    assert read_token(target) in out
    assert cli_main(["token", "new", "--file", str(target)]) == 2
    assert "already exists" in capsys.readouterr().err
