"""How a rig is presented: its description as plain data (the API, the dashboard, ``labd rigs show``)
and its overview plot's panels.

The panels are found by the rig's name in :data:`PLOTS` (a subclass inherits its parent's); a rig not
listed gets the default derived from its description: each axis against its desired history, and the
inputs. A rig package carries no plot code.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

from rigs.base import RigModel

T = TypeVar("T")


def for_rig(table: Mapping[str, T], rig: RigModel) -> T | None:
    """``rig``'s entry in a presentation table, by its name or its nearest parent class's (None: none;
    the caller's default)."""
    for cls in type(rig).__mro__:
        name = cls.__dict__.get("name")
        if isinstance(name, str) and name in table:
            return table[name]
    return None


@dataclass(frozen=True, slots=True)
class PlotSpec:
    """One panel of a run's overview plot: tick fields drawn against time on one axis."""

    title: str
    fields: tuple[str, ...]
    unit: str
    scale: float = 1.0  # multiply before drawing (e.g. 1000 for mm)


def default_plots(rig: RigModel) -> list[PlotSpec]:
    """Each axis against its desired history, and the inputs."""
    out = [PlotSpec(ax.label, (ax.position_field, ax.desired_fields[0]), ax.unit) for ax in rig.axes]
    out.append(PlotSpec("command", tuple(f"{u.name}_applied" for u in rig.inputs), rig.inputs[0].unit))
    return out


def _cart_plots(rig: RigModel) -> list[PlotSpec]:
    u = rig.inputs[0]
    return [
        PlotSpec("cart position", ("x_m", "x_d_m"), "mm", 1000.0),
        PlotSpec("pendulum angle", ("theta_rad", "theta_d_rad"), "mrad", 1000.0),
        PlotSpec("command", (f"{u.name}_applied", f"{u.name}_antistiction"), u.unit),
        PlotSpec("sliding vector ‖s‖ and the Lemma 2.1 bound", ("s_norm", "bound_b"), "—"),
    ]


def _ball_beam_plots(rig: RigModel) -> list[PlotSpec]:
    """The ball against (3.4), the beam against its generated θ_d, the torque, ‖s‖ against B (2.53)."""
    return [
        PlotSpec("ball position", ("r_m", "r_d_m"), "mm", 1000.0),
        PlotSpec("beam angle and its generated θ_d", ("theta_rad", "theta_d_rad"), "mrad", 1000.0),
        PlotSpec("beam torque", ("torque_nm_applied", "torque_nm_law"), "N·m"),
        PlotSpec("sliding vector ‖s‖ and the Lemma 2.1 bound", ("s_norm", "bound_b"), "—"),
    ]


#: a rig's own overview panels, by rig name (the default: :func:`default_plots`)
PLOTS: dict[str, Callable[[RigModel], list[PlotSpec]]] = {
    "lab-cart": _cart_plots,
    "ball-beam": _ball_beam_plots,
}


def plots(rig: RigModel) -> list[PlotSpec]:
    """``rig``'s overview plot panels (the dashboard's scope)."""
    return (for_rig(PLOTS, rig) or default_plots)(rig)


def describe_rig(rig: RigModel) -> dict[str, Any]:
    """A rig's description as plain data, for the API, the dashboard and ``labd rigs show``."""
    return {
        "name": rig.name,
        "title": rig.title,
        "source": rig.source,
        "n": rig.n,
        "m": rig.m,
        "axes": [
            {
                "name": a.name,
                "kind": a.kind.value,
                "unit": a.kind.unit_text[0],
                "actuated": a.actuated,
                "label": a.label,
            }
            for a in rig.axes
        ],
        "inputs": [{"name": u.name, "unit": u.unit, "axis": u.axis, "label": u.label} for u in rig.inputs],
        "sensors": [{"name": s.name, "axis": s.axis, "kind": s.kind, "label": s.label} for s in rig.sensors],
        "specified": list(rig.specified),
        "desired_mode": rig.desired_mode,
        "trajectories": list(rig.trajectories),
        "parameters": [
            {"name": p.name, "value": p.value, "unit": p.unit, "source": p.source} for p in rig.parameters()
        ],
    }
