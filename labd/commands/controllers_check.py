"""The handlers of ``labd controllers`` and ``labd controllers check NAME`` (the parsers are in
:mod:`labd.commands.controllers_cmd`): numpy, rich and the controllers load when one of them runs."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from controllers import registry
from controllers.laws import LAWS
from controllers.simplex import Reason
from labd.cli_common import config_from_args
from labd.core.errors import ConfigError


def _parameters(name: str) -> str:
    if registry.is_builtin(name):
        return f"\\[controller.{name}] (`labd config show`)" if name in LAWS else "–"
    try:
        cls = registry.plugin_class(name)
    except ConfigError:
        return "–"
    if cls.Params is None:
        return "none"
    out = []
    for key, f in cls.Params.model_fields.items():
        out.append(f"{key} = {f.default!r} ({f.description or 'no unit given'})")
    return "; ".join(out)


def list_controllers(args: argparse.Namespace) -> int:
    table = Table(title="controllers")
    for col in ("name", "from", "parameters", "what it is"):
        table.add_column(col)
    for e in registry.entries():
        table.add_row(e.name, e.origin, _parameters(e.name), e.title)
    Console().print(table)
    return 0


def check_controller(config: Any, name: str, duration_s: float) -> dict[str, Any]:
    """Run ``name`` under the supervisor on the simulator; the report's figures (plain data)."""
    from labd.simulate import simulate

    registry.check_kind(name, "name")
    calls: list[int] = []
    holder: dict[str, Any] = {}

    def prepare(pipe: Any) -> None:
        sup = pipe.supervisor
        holder["supervisor"] = sup
        law = sup.candidate if sup is not None else pipe.law
        inner = getattr(law, "_command", None)
        if inner is None:
            return
        perf = time.perf_counter_ns

        def timed(*a: Any) -> Any:
            t0 = perf()
            try:
                return inner(*a)
            finally:
                calls.append(perf() - t0)

        law._command = timed

    res = simulate(
        config,
        duration_s=duration_s,
        controller=name,
        # in this process, so the plugin's own compute is what is timed
        overrides=["supervisor.enabled=true", 'supervisor.isolation="none"'],
        prepare=prepare,
    )
    sup = holder["supervisor"]
    reasons = res.field("supervisor_reason").astype(int) if len(res.t_s) else np.zeros(0, int)
    per_call = np.asarray(calls, dtype=float) / 1000.0
    period_us = 1e6 / res.rate_hz
    return {
        "controller": name,
        "rig": config.rig.model,
        "ticks": len(res.t_s),
        "ended": "fault" if res.fault else "done",
        "fault": res.fault,
        "budget_us": period_us,
        "call_p50_us": float(np.percentile(per_call, 50)) if per_call.size else None,
        "call_p99_us": float(np.percentile(per_call, 99)) if per_call.size else None,
        "raised_ticks": int(np.sum(reasons == Reason.RAISED)),
        "non_finite_ticks": int(np.sum(reasons == Reason.NON_FINITE)),
        "out_of_range_ticks": int(np.sum(reasons == Reason.OUT_OF_RANGE)),
        "certificate_ticks": int(np.sum(reasons == Reason.CERTIFICATE)),
        **sup.summary(),
        "certificate": {
            k: v
            for k, v in sup.certificate.describe().items()
            if k in ("c", "binding", "limits", "closed_loop_spectral_radius")
        },
    }


def check(args: argparse.Namespace) -> int:
    if args.duration is None or not 0 < args.duration <= 600:
        raise ConfigError(f"--duration: {args.duration!r} is not in (0, 600] (s)")
    config = config_from_args(args)
    report = check_controller(config, args.name, args.duration)
    if args.json:
        print(json.dumps(report, default=str))
        return 0
    table = Table(title=f"controller {args.name} on {report['rig']} ({report['ticks']} ticks, simulated)")
    table.add_column("figure", style="bold")
    table.add_column("value")
    cert = report["certificate"]
    rows = [
        ("ended", f"{report['ended']}" + (f": {report['fault']}" if report["fault"] else "")),
        (
            "compute per call p50 / p99 (µs)",
            f"{_f(report['call_p50_us'])} / {_f(report['call_p99_us'])}"
            f" of a {report['budget_us']:.0f} µs tick",
        ),
        ("ticks it raised", str(report["raised_ticks"])),
        ("ticks non-finite", str(report["non_finite_ticks"])),
        ("ticks beyond the input limits", str(report["out_of_range_ticks"])),
        ("ticks refused by the certificate", str(report["certificate_ticks"])),
        ("share of ticks on the fallback", f"{report['supervisor_fallback_share']:.1%}"),
        ("switches", str(report["supervisor_switches"])),
        (
            "first take-over",
            f"{_f(report['supervisor_first_t_s'])} s ({report['supervisor_first_reason']})"
            if report["supervisor_first_t_s"] is not None
            else "none",
        ),
        ("certificate level c", f"{cert['c']:.6g} (bound by {cert['binding']})"),
        ("certificate limits h", ", ".join(f"{x['name']}: {x['h']:.4g}" for x in cert["limits"])),
        ("fallback closed loop ρ(A_cl)", f"{cert['closed_loop_spectral_radius']:.6f}"),
    ]
    for k, v in rows:
        table.add_row(k, v)
    Console().print(table)
    return 0


def _f(v: Any) -> str:
    return "–" if v is None else f"{v:.3g}"
