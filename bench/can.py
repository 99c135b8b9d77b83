"""CAN link figures over ``udp_multicast`` with the DAQ emulator in its own process.

- the highest loop rate the link sustains with < 0.1 % late ticks. A tick is late when the DAQ has
  no fresh command for the previous sample by the time it ticks again (the firmware's own count,
  read from DAQ_STATUS); the host runs the real observer + DLA law between read and write;
- host → DAQ → host round trip of a HOST_PING / DAQ_PONG pair while samples stream at 400 Hz.

``python -m bench can`` runs only this module.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import Row
from hw.can.backend import CanBackend
from hw.can.harness import EmulatorProcess, private_udp_link, runs_with_shipped_defaults, set_args
from labd.config import LabConfig, backend_setup, load_config

RATES_HZ = (400.0, 600.0, 800.0, 1000.0, 1500.0, 2000.0, 3000.0, 4000.0, 5000.0)
SECONDS_PER_RATE = 3.0
LATE_LIMIT = 0.001
N_PINGS = 400
#: consecutive runs with the shipped real-time settings (nothing widened), and their length
DEFAULTS_RUNS, DEFAULTS_RUN_S = 20, 15.0
# FD at 1/5 Mbit/s so that the bus physics (6.4 kHz at 70 %) is not what limits the rates tried;
# a wide watchdog and a receive-timeout floor, so that a stall of this shared host shows up as late
# ticks (the figure) rather than ending the run
LINK_SETTINGS = [
    "can.fd=true",
    "can.data_bitrate=5000000",
    "can.receive_timeout_min_s=0.1",
    "can.watchdog_ticks=50",
]


def _late_count(backend: CanBackend) -> int:
    assert backend.daq_status is not None
    return backend.daq_status.late_command_count


def _wait_status(backend: CanBackend, seconds: float) -> None:
    """Read (and so take in heartbeats) for a while with the output disarmed."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        backend.read()


def _run_rate(backend: CanBackend, config: LabConfig, rate_hz: float) -> tuple[int, int]:
    """(ticks, late ticks) of a DAQ-paced closed loop at ``rate_hz``."""
    from labd.assembly import build_pipeline

    pipeline = build_pipeline(config)
    max_v = config.safety.max_volts
    backend.configure(period_s=1.0 / rate_hz)
    _wait_status(backend, 0.25)
    late0 = _late_count(backend)
    n = int(SECONDS_PER_RATE * rate_hz)
    backend.arm()
    applied = 0.0
    try:
        for k in range(n):
            s = backend.read()
            pipeline.observe((s.counts[0], s.counts[1]), (applied,))
            (volts,) = pipeline.control(k / rate_hz)
            applied = min(max(volts, -max_v), max_v)
            backend.write(applied)
    finally:
        backend.disarm()
    _wait_status(backend, 0.25)
    return n, (_late_count(backend) - late0) & 0xFFFF


def _shipped_defaults_rows() -> list[Row]:
    """20 × 15 s ``labd run trajectory --backend can`` at 400 Hz with the shipped settings."""
    with tempfile.TemporaryDirectory(prefix="labd-bench-can-") as tmp:
        runs, stats = runs_with_shipped_defaults(DEFAULTS_RUNS, DEFAULTS_RUN_S, Path(tmp))
    faulted = [r for r in runs if r.status != "done" or r.faults]
    worst = max(r.late_share for r in runs)
    tuning = runs[0].tuning
    trips = stats["watchdog_trips"]
    how = f"loop cpu {tuning.get('cpu')}, FIFO {tuning.get('sched_fifo')}"
    return [
        Row("can", f"{DEFAULTS_RUNS} × {DEFAULTS_RUN_S:g} s runs, shipped defaults: faults",
            str(len(faulted)), "0", f"400 Hz, udp_multicast, {how}; DAQ watchdog trips {trips}"),
        Row("can", "… worst late-tick share of one run", f"{100 * worst:.2f} %", "< 1 %"),
    ]  # fmt: skip


def run() -> list[Row]:
    rows = _shipped_defaults_rows()
    link = private_udp_link()
    overrides = [*link, *LINK_SETTINGS]
    with EmulatorProcess(set_args(overrides)) as emulator:
        config = load_config(None, overrides)
        backend = CanBackend.from_setup(backend_setup(config))
        try:
            # round trip while samples stream
            backend.configure(period_s=1 / 400)
            _wait_status(backend, 0.2)
            rtt = np.array([backend.ping() for _ in range(N_PINGS)]) * 1e3
            rows.append(Row("can", "round trip host→DAQ→host p50", f"{np.percentile(rtt, 50):.3f} ms",
                            "", f"udp_multicast, {N_PINGS} pings at 400 Hz streaming"))  # fmt: skip
            rows.append(Row("can", "round trip host→DAQ→host p99", f"{np.percentile(rtt, 99):.3f} ms"))
            results: list[tuple[float, int, int]] = []
            for rate in RATES_HZ:
                if rate > backend.max_rate_hz:
                    break
                try:
                    ticks, late = _run_rate(backend, config, rate)
                except Exception as err:  # a fault at this rate ends the search, and says why
                    results.append((rate, 0, -1))
                    rows.append(Row("can", f"loop at {rate:.0f} Hz", "failed", "", str(err)[:80]))
                    break
                results.append((rate, ticks, late))
                if late / ticks >= 10 * LATE_LIMIT:
                    break
        finally:
            backend.close()
        stats = emulator.stop()
    ok = [r for r, t, late in results if t and late / t < LATE_LIMIT]
    detail = ", ".join(f"{r:.0f} Hz {100 * late / t:.2f} %" for r, t, late in results if t)
    rows.append(Row("can", "max loop rate, < 0.1 % late ticks", f"{max(ok):.0f} Hz" if ok else "< 400 Hz",
                    "≥ 400 Hz", f"udp_multicast, DLA loop; late: {detail}"))  # fmt: skip
    rows.append(Row("can", "emulator missed deadlines", str(stats["missed_deadlines"]), "",
                    f"of {stats['ticks']} ticks (its own scheduling on this host)"))  # fmt: skip
    return rows
