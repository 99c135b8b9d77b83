"""A rig's tick-record layout, from its axes, inputs and sensors (the rule every rig's names follow).

For each axis ``a`` with position unit ``u`` (``m`` or ``rad``): ``a_u`` (measured), ``a_hat_u`` and
``da_hat_<vel>`` (observer), ``a_d_u``, ``da_d_<vel>``, ``dda_d_<acc>`` (desired history); then the
fields the run's law declares (``controllers.base.LAW_GROUPS``: the DLA's ``kd<ij>`` (upper triangle of
K_D, (2.20)), ``s<i>`` (2.4), ``u1`` (2.35), ``u2``, ``f1`` (F₁ = F_1m s), ``f2`` (2.22), ``s_norm`` and
the Lemma 2.1 bound; a state feedback's ``<input>_term_<state>``; nothing of a plugin's or the
feed-forward's); then per input ``<input>_law``,
``<input>_antistiction``, ``<input>_cmd``; then what the observer and controller add (their
``extra_fields``, the rig's :attr:`~rigs.base.RigModel.extra_fields`); the loop adds ``<input>_applied``.
The cart's names are therefore the ones users' scripts have read since the first log (x_m, theta_rad,
kd11, volts_applied …). A simulated run appends what only the simulator knows (:func:`sim_fields`): the
rig's auxiliary states and, when ``sim.disturbances`` is set, the disturbance on each scheduled axis.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from controllers.base import DLA_RECORD
from controllers.disturbance_observer import disturbance_estimate_fields
from logs.record import TickSchema, build_schema
from rigs.base import RigModel, vector_fields

BOUND_FIELDS = ("s_norm", "bound_c1", "bound_c2", "bound_c3", "bound_delta", "bound_b")


def law_fields(rig: RigModel, group: str) -> tuple[str, ...]:
    """The names of one record group a law declares (``controllers.base.LAW_GROUPS``), on ``rig``."""
    n, m = rig.n, rig.m
    if group == "kd":
        return tuple(f"kd{i + 1}{j + 1}" for i in range(n) for j in range(i, n))
    if group == "s":
        return tuple(f"s{i + 1}" for i in range(n))
    if group == "u2":
        return vector_fields("u2", n - m) if n > m else ()
    if group == "bound":
        return BOUND_FIELDS
    if group == "terms":  # K_jk·e_k, input by input, states in (q, q̇) order
        states = [a.name for a in rig.axes] + [f"d{a.name}" for a in rig.axes]
        return tuple(f"{u.name}_term_{x}" for u in rig.inputs for x in states)
    return vector_fields(group, m)  # u1, f1, f2


def control_fields(
    rig: RigModel, extra: Sequence[str] = (), record: Sequence[str] = DLA_RECORD
) -> tuple[str, ...]:
    """The control block's names in order (every one a float), with the fields of the law that declares
    ``record`` (the DLA's by default)."""
    out: list[str] = [a.position_field for a in rig.axes]
    for a in rig.axes:
        out += a.estimate_fields
    for a in rig.axes:
        out += a.desired_fields
    for group in record:
        out += law_fields(rig, group)
    for role in ("law", "antistiction", "cmd"):
        out += [f"{u.name}_{role}" for u in rig.inputs]
    out += getattr(rig, "extra_fields", ())  # a duck-typed rig may have none
    out += extra
    return tuple(out)


def observer_fields(rig: RigModel, observer_kind: str) -> tuple[str, ...]:
    """What the configured observer adds to the control block (nothing for the Luenberger observer)."""
    return disturbance_estimate_fields(rig) if observer_kind == "disturbance-kalman" else ()


def disturbance_field(rig: RigModel, axis: str) -> str:
    """The tick field of the disturbance on ``axis``: ``psi_disturbance_nm``, ``x_disturbance_n``."""
    ax = rig.axes[rig.axis_index(axis)]
    return f"{ax.name}_disturbance_{ax.kind.force_unit.replace('·', '').lower()}"


def disturbed_axes(rig: RigModel, axes: Iterable[str]) -> tuple[int, ...]:
    """The indices of the axes a disturbance schedule names, each once, in the rig's axis order."""
    return tuple(sorted({rig.axis_index(a) for a in axes}))


def sim_fields(rig: RigModel, disturbances: Iterable[str] = ()) -> tuple[str, ...]:
    """A simulated run's own fields: the auxiliary states, then the disturbance (generalised force) on
    each axis ``disturbances`` names (the axes of ``sim.disturbances``)."""
    pushed = [disturbance_field(rig, rig.axes[i].name) for i in disturbed_axes(rig, disturbances)]
    return tuple(a.field for a in getattr(rig, "auxiliary", ())) + tuple(pushed)


def tick_schema(
    rig: RigModel, extra: Sequence[str] = (), sim: Sequence[str] = (), record: Sequence[str] = DLA_RECORD
) -> TickSchema:
    """The rig's tick layout under the law that declares ``record``, with ``extra`` float fields appended
    to the control block and a simulated run's ``sim`` fields (:func:`sim_fields`) after the timing block."""
    return build_schema(
        rig=rig.name,
        counts=[s.field for s in rig.sensors],
        control=[(name, "f8") for name in control_fields(rig, extra, record)],
        applied=[f"{u.name}_applied" for u in rig.inputs],
        sim=sim,
    )
