"""What the live scope shows, and the rig as the Rig page describes it.

:func:`live_scope` is the one place that says which tick fields the dashboard plots live; ``GET /rig``
serves it as ``scope`` and ``GET /live`` sends exactly its fields. Today it is the cart's: x against
x_d, θ against θ_d, the volts, and ‖s‖ (2.4) beside the ultimate bound B (2.53) of Lemma 2.1.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from pydantic import BaseModel, Field

from labd.config import LabConfig


@dataclass(frozen=True, slots=True)
class ScopePanel:
    """One strip of the live scope: tick fields sharing a unit."""

    title: str
    unit: str  # SI unit of the fields ("m", "rad", "V", …); the page may show m as mm, rad as deg
    fields: tuple[str, ...]
    log: bool = False  # a logarithmic axis (quantities spanning decades, such as ‖s‖ against B)


#: short names the page puts in the legend (the tick field name is used where none is given)
FIELD_LABELS: dict[str, str] = {
    "x_m": "x",
    "x_d_m": "x_d",
    "theta_rad": "θ",
    "theta_d_rad": "θ_d",
    "volts_applied": "applied",
    "volts_law": "law",
    "s_norm": "‖s‖",
    "bound_b": "bound B",
}


def live_scope() -> list[ScopePanel]:
    """The live scope's panels (the cart's today; the rig model's ``plots()`` can take this over)."""
    return [
        ScopePanel("cart position", "m", ("x_m", "x_d_m")),
        ScopePanel("pendulum angle from upright", "rad", ("theta_rad", "theta_d_rad")),
        ScopePanel("motor voltage", "V", ("volts_applied", "volts_law")),
        ScopePanel(
            "sliding vector ‖s‖ (2.4) and its ultimate bound B (2.53)", "SI", ("s_norm", "bound_b"), log=True
        ),
    ]


def live_fields() -> tuple[str, ...]:
    """``t_s`` and every field the scope plots, in panel order: the payload of a ``/live`` sample."""
    out = ["t_s"]
    for panel in live_scope():
        out += [f for f in panel.fields if f not in out]
    return tuple(out)


class ScopePanelInfo(BaseModel):
    title: str
    unit: str = Field(description="SI unit of the fields")
    fields: list[str] = Field(description="tick field names, as GET /live sends them")
    log: bool = Field(False, description="plot on a logarithmic axis")


class ScopeInfo(BaseModel):
    """What the dashboard's live scope plots: ``GET /live`` sends exactly ``fields``."""

    panels: list[ScopePanelInfo]
    fields: list[str] = Field(description="t_s and every field of the panels")
    labels: dict[str, str] = Field(description="legend labels by field name")


def scope_info() -> ScopeInfo:
    """``GET /rig``'s ``scope``: the panels, the live field names and their legend labels."""
    fields = live_fields()
    return ScopeInfo(
        panels=[ScopePanelInfo(**{**asdict(p), "fields": list(p.fields)}) for p in live_scope()],
        fields=list(fields),
        labels={f: FIELD_LABELS[f] for f in fields if f in FIELD_LABELS},
    )


def rig_model(config: LabConfig) -> dict[str, Any]:
    """``GET /rig``'s ``model``: the rig's name, what it is, its plant constants and their parameter set."""
    plant = config.rig.plant
    constants = plant.model_dump(exclude={"source", "input", "pendulum_inertia_kgm2"})
    return {
        "name": config.name,
        "title": "inverted pendulum cart, motor-chain drive (thesis Chapter 5, model (5.26))",
        "input": plant.input,
        "plant_source": plant.source,
        "parameter_set": config.params.rig_applied or "none",
        "sim_parameter_set": config.params.sim_applied or "none",
        "parameters": [{"name": k, "value": v} for k, v in constants.items()],
        "travel_m": config.rig.limits.travel_m,
    }
