"""The laws and observers labd ships, built for any rig: two registries of design functions over a model.

:data:`LAWS` is the one list of the controller kinds labd ships: each with its line for the user, the
record fields it declares (``controllers.base.LAW_GROUPS``: a run's control record is laid out from
them) and its generic builder (none for a kind only some rigs build, the rolling wheel's feed-forward).
The config, the API, the CLI and the studies read it through :mod:`controllers.registry`.

Each builder is a function of the rig's description (its model (2.1), its specified axes, its sensors)
and its own config block, like python-control's ``lqr(sys, Q, R)``: nothing here knows a particular
rig. A rig package may put its own faster builder under the same name (the cart's closed-form DLA and
unrolled observer, tested equal to these); :mod:`labd.assembly` resolves the name in one place, the
rig's table first, then these.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from controllers.base import DLA_RECORD, GAIN_TERMS, ControlLayout, Controller, check_record
from controllers.disturbance_observer import DisturbanceKalmanObserver, disturbance_estimate_fields
from controllers.dla import DlaLaw, LawModel
from controllers.dla_controller import DlaController
from controllers.linear import LqrStateFeedback, StateFeedback
from controllers.model import FloatArray
from controllers.observer import LinearObserver
from controllers.observer_extended import ExtendedObserver
from controllers.observer_scheduled import ScheduledObserver
from controllers.pipeline import Observer


class ControlledRig(LawModel, Protocol):
    """What a builder reads of a rig's description (``rigs.base.RigModel`` provides it)."""

    name: str

    @property
    def specified_indices(self) -> tuple[int, ...]: ...
    def linearized(self) -> tuple[FloatArray, FloatArray]: ...
    def measurement_matrix(self) -> FloatArray: ...
    def initial_desired(self, trajectory: Any) -> tuple[list[float] | None, list[float] | None]: ...


#: (rig, the ``[controller]`` block, tick period s, trajectory or None) → the law
LawBuilder = Callable[[Any, Any, float, Any], Controller]
#: (rig, the ``[observer]`` block, its sensor scales (``counts_per_unit`` each), tick period s) → observer
ObserverBuilder = Callable[[Any, Any, Sequence[Any], float], Observer]


def dla_law(rig: ControlledRig, controller: Any, period_s: float, trajectory: Any = None) -> DlaController:
    """The generic DLA law (controllers.dla) with the eigenvalue-band K_D guard; the desired history of
    the unspecified axes starts where the rig says (``initial_desired``)."""
    d = controller.dla
    q0, dq0 = rig.initial_desired(trajectory)
    law = DlaLaw(
        rig,
        kdf=d.kdf,
        lam=d.lambda_,
        gamma=d.gamma,
        alpha1=d.alpha1,
        beta=d.beta,
        integrator=d.integrator,
        variant=d.variant,
        kd_guard="band",
        kd_fault_ratio=d.kd_fault_ratio,
        singularity_margin=d.singularity_margin,
        bound_theta=d.bound_theta,
        initial_q_d=q0,
        initial_dq_d=dq0,
    )
    return DlaController(law, ControlLayout(rig.n, rig.m))


def linear_law(rig: ControlledRig, controller: Any, period_s: float, trajectory: Any = None) -> Controller:
    """Linear state feedback with the configured gains (``controller.linear.gains``)."""
    return StateFeedback(np.asarray([controller.linear.gains]), rig.specified_indices)


def lqr_law(rig: ControlledRig, controller: Any, period_s: float, trajectory: Any = None) -> Controller:
    """The discrete LQR on the rig linearised about its operating point (``controller.lqr``)."""
    a, b = rig.linearized()
    lq = controller.lqr
    return LqrStateFeedback(a, b, lq.q_diag, lq.r, period_s, rig.specified_indices)


@dataclass(frozen=True)
class LawKind:
    """One built-in controller kind: what it is, the record fields it writes, its generic builder."""

    title: str
    record: tuple[str, ...]
    build: LawBuilder | None = None  # None: only a rig's own builder (``rig.laws``) makes it

    def __post_init__(self) -> None:
        check_record(self.record, self.title)


#: the built-in laws by ``controller.kind``; a rig runs those with a builder here, and any of its own
LAWS: Mapping[str, LawKind] = {
    "dla": LawKind("Direct Lyapunov Approach tracking law (thesis Chapter 2)", DLA_RECORD, dla_law),
    "linear": LawKind(
        "linear state feedback on the tracking error (the appendix's gains on the lab cart)",
        GAIN_TERMS,
        linear_law,
    ),
    "lqr": LawKind("discrete LQR on the rig linearised about its operating point", GAIN_TERMS, lqr_law),
    "feedforward": LawKind("inverse-dynamics torques without feedback (where the rig has them)", ()),
}


def law_record(kind: str) -> tuple[str, ...]:
    """The record fields the law ``kind`` declares (a plugin's: none; its commands are the law fields)."""
    found = LAWS.get(kind)
    return found.record if found is not None else ()


def luenberger_observer(
    rig: ControlledRig, settings: Any, scales: Sequence[Any], period_s: float
) -> Observer:
    """Luenberger on the rig's linearisation, poles ``observer.poles``."""
    a, b = rig.linearized()
    return LinearObserver(a, b, rig.measurement_matrix(), settings.poles, period_s)


def disturbance_observer(rig: Any, settings: Any, scales: Sequence[Any], period_s: float) -> Observer:
    """A bias per input besides the state (controllers.disturbance_observer), the Kalman gain from the
    sensors' count sizes and ``[observer.kalman]``."""
    a, b = rig.linearized()
    kalman = settings.kalman
    names = [ax.estimate_fields[0] for ax in rig.axes] + [ax.estimate_fields[1] for ax in rig.axes]
    return DisturbanceKalmanObserver(
        a,
        b,
        rig.measurement_matrix(),
        [1.0 / abs(s.counts_per_unit) for s in scales],
        input_noise=kalman.input_noise,
        acceleration_noise=kalman.acceleration_noise,
        disturbance_walk=kalman.disturbance_walk,
        period_s=period_s,
        state_names=[*names, *disturbance_estimate_fields(rig)],
    )


def scheduled_observer(rig: Any, settings: Any, scales: Sequence[Any], period_s: float) -> Observer:
    """Luenberger with its gain rescheduled along one axis (``[observer.scheduled]``)."""
    return ScheduledObserver.for_rig(rig, settings.poles, period_s, settings.scheduled, scales)


def extended_observer(rig: Any, settings: Any, scales: Sequence[Any], period_s: float) -> Observer:
    """An extended Kalman filter on the nonlinear model (``[observer.extended]``)."""
    return ExtendedObserver.for_rig(rig, scales, period_s, settings.extended)


#: the observers every rig has, by ``observer.kind``
OBSERVERS: Mapping[str, ObserverBuilder] = {
    "luenberger": luenberger_observer,
    "disturbance-kalman": disturbance_observer,
    "scheduled": scheduled_observer,
    "extended": extended_observer,
}
