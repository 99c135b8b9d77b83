"""How a rig is presented: its description as plain data (the API, the dashboard, ``labd rigs show``)."""

from __future__ import annotations

from typing import Any

from rigs.base import RigModel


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
