"""Loop, safety and log blocks (owned by ``labd/loop`` and ``logs/``)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from labd.core.section import MAX_RUN_S, Section, q

CpuNumber = Annotated[int, Field(ge=0, le=4095)]


class LoopConfig(Section):
    """The fixed-rate loop."""

    rate_hz: float = q(400.0, "Hz", gt=0, le=20000)
    duration_s: float = q(60.0, "s (at most a week)", gt=0, le=MAX_RUN_S)
    pacing: Literal["auto", "host", "daq", "simulated"] = q("auto", "'auto' follows the backend's clock")
    overrun_policy: Literal["warn", "fault"] = q("warn", "what repeated late ticks do")
    max_consecutive_late: int = q(10, "ticks (fault policy)", ge=1)
    # Measured on a 2-core VM: waking from a sleep costs 100 µs-scale stalls, spinning the last
    # millisecond gave 0 late ticks at 400 Hz and 1 kHz (docs/loop.md). It costs up to one core, in runs only.
    spin_us: float = q(1000.0, "µs spun before each deadline instead of sleeping", ge=0, le=1e6)
    # A lab PC's real-time settings by default (docs/loop.md): the viewers and the API process cannot
    # preempt a loop on a CPU of its own; the systemd unit grants CAP_SYS_NICE for SCHED_FIFO.
    cpu: CpuNumber | Literal["auto", "none"] = q(
        "auto",
        "CPU the loop process pins itself to in runs paced by a clock: a number, 'auto' (the last CPU it"
        " may use, when it may use two or more) or 'none'",
    )
    sched_fifo: bool | Literal["auto"] = q(
        "auto",
        "SCHED_FIFO for the loop process in runs paced by a clock, where permitted: true, false or 'auto'"
        " (when it is pinned to a CPU)",
    )
    sched_priority: int = q(50, "SCHED_FIFO priority (1..99) when sched_fifo is on", ge=1, le=99)
    timer_slack_ns: int = q(1, "ns: prctl PR_SET_TIMERSLACK for the loop process (Linux)", ge=1, le=10**9)
    ring_seconds: float = q(4.0, "s of ticks the log hand-off ring holds", gt=0, le=60)


class SafetyConfig(Section):
    """Latched safety limits (docs/loop.md, Safety)."""

    max_volts: float = q(10.0, "volts (DAQ range clamp; newtons for a force-input plant)", gt=0, le=1e4)
    slew_v_per_s: float = q(4000.0, "V/s", gt=0, le=1e9)
    travel_limit_m: float = q(0.45, "m either side of centre, including braking distance", gt=0, le=10)
    braking_decel_mps2: float = q(3.0, "m/s^2 assumed for the braking distance", gt=0, le=1000)
    pendulum_limit_rad: float = q(0.6, "rad from upright (balancing runs)", gt=0, le=100)
    stale_samples_allowed: int = q(0, "consecutive stale samples tolerated before a fault", ge=0, le=10**6)
    max_sample_gap: int = q(0, "samples a sequence number may skip before a fault", ge=0, le=10**6)
    stop_ramp_s: float = q(0.2, "s: a stop request ramps the command to 0 V over this time", ge=0, le=60)
    rest_velocity_mps: float = q(0.005, "m/s: the cart counts as at rest below this (reset)", gt=0, le=10)
    limits: dict[str, float] = q(
        {}, "axis name → |q| limit in the axis's units, for rigs other than the carts (e.g. {r = 0.35})"
    )


class LogConfig(Section):
    """MCAP logging."""

    dir: str = q("runs", "directory for run logs")
    chunk_size_bytes: int = q(262144, "bytes (zstd chunks)", ge=4096, le=262144)
