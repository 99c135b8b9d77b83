"""What the live scope shows, and the rig as the Rig page describes it.

:func:`live_scope` is the one place that says which tick fields the dashboard plots live; ``GET /rig``
serves it as ``scope`` and ``GET /live`` sends exactly its fields. It follows from the rig model: each
axis against its desired history, the commands, and ‖s‖ (2.4) beside the ultimate bound B (2.53).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from pydantic import BaseModel, Field

from controllers.laws import law_record
from labd.assembly import supervised
from labd.config import LabConfig
from labd.rigview import describe_rig, plots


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


def live_scope(config: LabConfig) -> list[ScopePanel]:
    """The live scope's panels, from the rig: each axis against its desired history, the commands,
    and ‖s‖ (2.4) beside the ultimate bound B (2.53) on a log axis."""
    rig = rig_model_of(config)
    panels = [
        ScopePanel(ax.label, ax.kind.unit_text[0], (ax.position_field, ax.desired_fields[0]))
        for ax in rig.axes
    ]
    for u in rig.inputs:
        panels.append(ScopePanel(u.label, u.unit, (f"{u.name}_applied", f"{u.name}_law")))
    if "bound" in law_record(config.controller.kind):  # the DLA's fields: another law declares none
        panels.append(
            ScopePanel(
                "sliding vector ‖s‖ (2.4) and its ultimate bound B (2.53)",
                "SI",
                ("s_norm", "bound_b"),
                log=True,
            )
        )
    return panels


#: what a supervised run's ``/live`` samples add: the page shows who drives, why, and eᵀPe/c
SUPERVISOR_LIVE = ("supervisor_mode", "supervisor_reason", "supervisor_ratio")


def live_fields(config: LabConfig, controller: str | None = None) -> tuple[str, ...]:
    """``t_s`` and every field the scope plots, in panel order: the payload of a ``/live`` sample; with
    the supervisor's fields when ``controller`` runs under it (``supervisor.enabled``)."""
    out = ["t_s"]
    for panel in live_scope(config):
        out += [f for f in panel.fields if f not in out]
    if controller is not None and supervised(config, controller):
        out += SUPERVISOR_LIVE
    return tuple(out)


def rig_model_of(config: LabConfig) -> Any:
    from labd.assembly import rig_model

    return rig_model(config)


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


def scope_info(config: LabConfig) -> ScopeInfo:
    """``GET /rig``'s ``scope``: the panels, the live field names and their legend labels."""
    fields = live_fields(config)
    return ScopeInfo(
        panels=[ScopePanelInfo(**{**asdict(p), "fields": list(p.fields)}) for p in live_scope(config)],
        fields=list(fields),
        labels={f: FIELD_LABELS[f] for f in fields if f in FIELD_LABELS},
    )


def rig_model(config: LabConfig, live: tuple[str, ...] = ()) -> dict[str, Any]:
    """``GET /rig``'s ``model``: the rig (``labd rigs show``), its parameter sets and what it streams."""
    rig = rig_model_of(config)
    out = describe_rig(rig)
    out.update(
        {
            "config": config.name,
            "input": ", ".join(f"{u.name} ({u.unit})" for u in rig.inputs),
            "plant_source": getattr(config.rig.plant, "source", ""),
            "parameter_set": config.params.rig_applied or "none",
            "sim_parameter_set": config.params.sim_applied or "none",
            "travel_m": getattr(config.rig.limits, "travel_m", None),
            "live_fields": list(live),
            "plots": [
                {"title": p.title, "fields": list(p.fields), "unit": p.unit, "scale": p.scale}
                for p in plots(rig)
            ],
        }
    )
    return out
