"""``labd rigs`` (the rig models labd can run) and ``labd rigs show NAME`` (axes, inputs, parameters)."""

from __future__ import annotations

import argparse
from typing import Any

from labd.core.errors import ConfigError


def register(sub: Any) -> None:
    rigs = sub.add_parser("rigs", help="list the rig models, or show one")
    rigs_sub = rigs.add_subparsers(dest="rigs_command", metavar="ACTION")
    show = rigs_sub.add_parser("show", help="axes, inputs, sensors and parameters (units, sources) of a rig")
    show.add_argument("name", help="rig name (see `labd rigs`)")
    show.set_defaults(func=_show)
    rigs.set_defaults(func=_list)


def _default_model(cls: Any) -> Any:
    """The rig with its default parameters (its config block's defaults)."""
    return cls(cls.plant_model())


def _list(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from rigs.registry import available_rigs, rig_class

    table = Table(title="rig models")
    for col in ("name", "axes (actuated*)", "inputs", "trajectories", "what it is"):
        table.add_column(col)
    for name in available_rigs():
        try:
            cls = rig_class(name)
        except ConfigError as err:
            table.add_row(name, "", "", "", f"cannot be loaded: {err}")
            continue
        axes = ", ".join(f"{a.name}{'*' if a.actuated else ''}" for a in cls.axes)
        inputs = ", ".join(f"{u.name} ({u.unit})" for u in cls.inputs)
        table.add_row(name, axes, inputs, ", ".join(cls.trajectories), cls.title)
    Console().print(table)
    return 0


def _show(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from labd.rigview import describe_rig
    from rigs.registry import rig_class

    cls = rig_class(args.name)
    d = describe_rig(_default_model(cls))
    con = Console()
    con.print(f"[bold]{d['name']}[/bold]: {d['title']}\nsource: {d['source']}")
    con.print(
        f"n = {d['n']} axes, m = {d['m']} inputs; a trajectory specifies {', '.join(d['specified'])}; "
        f"the others' desired history: {d['desired_mode']}"
    )
    axes = Table(title="axes")
    for col in ("name", "kind", "unit", "actuated", "what"):
        axes.add_column(col)
    for a in d["axes"]:
        axes.add_row(a["name"], a["kind"], a["unit"], "yes" if a["actuated"] else "no", a["label"])
    con.print(axes)
    io = Table(title="inputs and sensors")
    for col in ("name", "kind", "axis", "unit", "what"):
        io.add_column(col)
    for u in d["inputs"]:
        io.add_row(u["name"], "input", u["axis"], u["unit"], u["label"])
    for s in d["sensors"]:
        io.add_row(s["name"], s["kind"], s["axis"], "counts", s["label"])
    con.print(io)
    params = Table(title="parameters (the defaults of rig.plant)")
    for col in ("name", "value", "unit", "source"):
        params.add_column(col)
    for p in d["parameters"]:
        params.add_row(
            p["name"],
            f"{p['value']:g}" if isinstance(p["value"], float) else str(p["value"]),
            p["unit"],
            p["source"],
        )
    con.print(params)
    con.print(f"trajectories: {', '.join(d['trajectories'])}")
    return 0
