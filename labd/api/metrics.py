"""``GET /metrics`` in the Prometheus text exposition format (version 0.0.4), written by hand.

Lateness figures are those of the current run (or the last one, until the next starts): the loop keeps
a bucketed histogram in shared memory and the quantiles are interpolated within its buckets.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from labd.runs import RunState

if TYPE_CHECKING:
    from labd.api.daemon import Daemon

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


def _label(value: str) -> str:
    return value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")


def _num(value: float | int | None) -> str:
    if value is None:
        return "NaN"
    v = float(value)
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    return repr(v) if not v.is_integer() else str(int(v))


class _Writer:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def metric(self, name: str, kind: str, help_text: str, samples: list[tuple[dict[str, str], Any]]) -> None:
        self.lines.append(f"# HELP {name} {help_text}")
        self.lines.append(f"# TYPE {name} {kind}")
        for labels, value in samples:
            self.sample(name, labels, value)

    def sample(self, name: str, labels: dict[str, str], value: Any) -> None:
        text = ",".join(f'{k}="{_label(v)}"' for k, v in labels.items())
        self.lines.append(f"{name}{{{text}}} {_num(value)}" if text else f"{name} {_num(value)}")

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


def render_metrics(daemon: Daemon) -> str:
    """All of labd's metrics as Prometheus text."""
    from labd.loopproc import histogram_quantile

    out = _Writer()
    rig = daemon.rig
    status = rig.status()
    hist = status.lateness.get("histogram_us") or []
    out.metric("labd_up", "gauge", "1 while the loop process is alive", [({}, int(status.alive))])
    out.metric("labd_uptime_seconds", "gauge", "seconds since the daemon started", [({}, daemon.uptime_s)])
    out.metric(
        "labd_armed",
        "gauge",
        "1 while the backend is armed (a run drives the rig)",
        [({}, int(status.armed))],
    )
    out.metric(
        "labd_fault_latched",
        "gauge",
        "1 while a fault is latched (POST /reset clears it)",
        [({}, int(bool(daemon.fault_dicts())))],
    )
    out.metric("labd_run_active", "gauge", "1 while a run is active", [({}, int(status.run_id is not None))])

    quantiles = [(q, histogram_quantile(hist, q)) for q in (0.5, 0.9, 0.99, 0.999)] if hist else []
    count = sum(c for _, c in hist)
    out.metric(
        "labd_loop_lateness_seconds",
        "summary",
        "tick wake-up lateness of the current (or last) run: quantiles interpolated in the loop's histogram",
        [({"quantile": f"{q:g}"}, None if v is None else v * 1e-6) for q, v in quantiles],
    )
    out.sample("labd_loop_lateness_seconds_count", {}, count)
    out.metric(
        "labd_loop_lateness_max_seconds",
        "gauge",
        "largest lateness of the current (or last) run",
        [({}, float(status.lateness.get("max_us", 0.0)) * 1e-6)],
    )
    buckets: list[tuple[dict[str, str], Any]] = []
    cumulative = 0
    for bound_us, c in hist:
        cumulative += c
        le = "+Inf" if math.isinf(bound_us) else _num(bound_us * 1e-6)
        buckets.append(({"le": le}, cumulative))
    out.metric(
        "labd_loop_lateness_bucket_ticks",
        "gauge",
        "ticks of the current (or last) run with lateness <= le seconds (cumulative)",
        buckets,
    )
    out.metric(
        "labd_loop_late_ticks",
        "gauge",
        "late ticks (> half a period) in the current (or last) run",
        [({}, int(status.lateness.get("late_ticks", 0)))],
    )
    out.metric("labd_loop_ticks", "gauge", "ticks done in the current (or last) run", [({}, status.ticks)])

    finished_late = sum(int(r.summary.get("late_ticks") or 0) for r in daemon.runs() if r.state.finished)
    current_late = int(status.lateness.get("late_ticks", 0)) if status.run_id is not None else 0
    out.metric(
        "labd_loop_late_ticks_total",
        "counter",
        "late ticks over every run this daemon ran",
        [({}, finished_late + current_late)],
    )

    by_state = daemon.runs_by_state()
    out.metric(
        "labd_runs",
        "gauge",
        "runs in the daemon's history by state",
        [({"state": s.value}, by_state.get(s.value, 0)) for s in RunState if s is not RunState.IDLE],
    )
    faults = daemon.fault_counts()
    out.metric(
        "labd_faults_total",
        "counter",
        "latched faults since the daemon started, by name",
        [({"name": name}, n) for name, n in sorted(faults.items())],
    )
    out.metric("labd_loop_deaths_total", "counter", "times the loop process died", [({}, daemon.loop_deaths)])
    return out.text()
