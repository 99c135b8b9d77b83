"""The DAQ emulator as a child process, for tests and the bench: started, ready, stopped, counted.

:class:`EmulatorProcess` runs ``labd daq-emulator`` and reads its
JSON lines; :func:`private_udp_link` gives each test a udp_multicast link of its own.
"""

from __future__ import annotations

import itertools
import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from labd.core.errors import HardwareError, LabError, LabTimeoutError
from logs.reader import open_log


class EmulatorProcess:
    """``labd daq-emulator`` in a child process (tests, the bench): started, ready, stopped, counted.

    Use as a context manager; :meth:`stop` sends SIGTERM and returns the emulator's counters.
    """

    def __init__(self, args: list[str], *, ready_timeout_s: float = 60.0) -> None:
        # lives as long as the child; closed by stop() / kill()
        self._stderr = tempfile.TemporaryFile(mode="w+", encoding="utf-8")  # noqa: SIM115
        self._log_text = ""
        # the product's command, real-time priority included (docs/can.md)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "labd.cli", "daq-emulator", *args],
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            stdin=subprocess.DEVNULL,
            text=True,
        )
        self.stats: dict[str, Any] | None = None
        try:
            self.ready = self._read_json(ready_timeout_s)
        except BaseException:
            self.kill()
            raise
        if self.ready.get("event") != "ready":
            self.kill()
            raise HardwareError(f"daq-emulator did not start: {self.ready} {self.log()}")
        self.channel: str = self.ready["channel"]

    def _read_json(self, timeout_s: float) -> dict[str, Any]:
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        if not ready:
            raise LabTimeoutError(f"daq-emulator said nothing within {timeout_s} s: {self.log()}")
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait(5)
            raise HardwareError(f"daq-emulator exited ({self.proc.returncode}): {self.log()}")
        result: dict[str, Any] = json.loads(line)
        return result

    def log(self) -> str:
        """What the emulator wrote on stderr so far."""
        if self._stderr.closed:
            return self._log_text
        self._stderr.flush()
        self._stderr.seek(0)
        self._log_text = self._stderr.read()
        return self._log_text

    def stop(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """SIGTERM, wait, and the counters the emulator printed on its way out."""
        if self.stats is not None:
            return self.stats
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)
        except BaseException:
            self.kill()
            raise
        lines = [json.loads(x) for x in out.splitlines() if x.strip()]
        stopped = [x for x in lines if x.get("event") == "stopped"]
        if not stopped:
            code = self.proc.returncode
            raise HardwareError(f"daq-emulator ended without its counters ({code}): {self.log()}")
        self.stats = stopped[-1]
        self.log()
        self._stderr.close()
        return self.stats

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self.log()
        self._stderr.close()

    def __enter__(self) -> EmulatorProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.stats is None:
            try:
                self.stop()
            except (LabError, OSError, ValueError):
                self.kill()


_link_counter = itertools.count()


def private_udp_link() -> list[str]:
    """``--set`` overrides for a udp_multicast link no other process is on (a fresh group and port).

    For tests and the bench: sockets bound to one port hear every group joined on it, so the port is
    a free one the kernel hands out, and the group is unique to this process and call as well.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        port = s.getsockname()[1]
    n = next(_link_counter)
    group = f"239.74.{os.getpid() % 250 + 1}.{n % 250 + 1}"
    return ["can.interface=udp_multicast", f'can.channel="{group}"', f"can.options.port={port}"]


def set_args(overrides: list[str]) -> list[str]:
    """Overrides as ``--set`` command-line arguments."""
    return [arg for item in overrides for arg in ("--set", item)]


@dataclass(frozen=True)
class DefaultsRun:
    """One ``labd run trajectory --backend can`` with the shipped real-time settings, as it ended."""

    status: str
    ticks: int
    late_ticks: int
    faults: list[str]
    tuning: dict[str, Any]

    @property
    def late_share(self) -> float:
        return self.late_ticks / self.ticks if self.ticks else 1.0


def runs_with_shipped_defaults(
    n_runs: int, duration_s: float, out_dir: Path, *, rate_hz: float = 400.0
) -> tuple[list[DefaultsRun], dict[str, Any]]:
    """``n_runs`` trajectory runs over a private udp_multicast link against one ``labd daq-emulator``,
    each with the shipped loop, watchdog and receive-timeout settings (nothing widened); the runs and
    the emulator's counters."""
    link = private_udp_link()
    runs: list[DefaultsRun] = []
    with EmulatorProcess(set_args(link)) as emulator:
        for i in range(n_runs):
            out = out_dir / f"defaults-{i}.mcap"
            proc = subprocess.run(
                [sys.executable, "-m", "labd.cli", "run", "trajectory", "--backend", "can",
                 "--duration", str(duration_s), "--rate", str(rate_hz), "--json", "--out", str(out),
                 *set_args(link)],
                capture_output=True, text=True, timeout=120 + 2 * duration_s, stdin=subprocess.DEVNULL,
            )  # fmt: skip
            lines = proc.stdout.strip().splitlines()
            if not lines:
                why = proc.stderr[-400:]
                raise HardwareError(f"labd run gave no summary (exit {proc.returncode}): {why}")
            summary = json.loads(lines[-1])
            start = next((e for e in open_log(out).events() if e.kind == "run_start"), None)
            tuning = dict(start.payload.get("tuning", {})) if start is not None else {}
            runs.append(
                DefaultsRun(
                    status=str(summary["status"]),
                    ticks=int(summary["ticks"]),
                    late_ticks=int(summary.get("late_ticks", 0)),
                    faults=[str(f) for f in summary.get("faults", [])],
                    tuning=tuning,
                )
            )
        stats = emulator.stop()
    return runs, stats
