"""The interface a controller written outside labd implements (a plugin), and its adapter to the loop.

A plugin is told the rig's description (:class:`RigInfo`: axes, inputs and their limits, the tick
period, the linearisation about the operating point) and its own validated parameters once; each tick
it gets the time, the estimated state and the specified axes' desired (position, rate, acceleration)
and returns one command per input in input units. :meth:`ControllerPlugin.reset` puts its state back
before a run. It never sees the hardware, the clock or the log: the loop, the supervisor
(:mod:`controllers.supervisor`) and the safety layer stand between it and the rig.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel

from controllers.base import Controller, Desired
from labd.core.errors import ControllerFault


class PluginLate(ControllerFault):
    """An isolated plugin gave no answer within its deadline (this tick is the fallback's)."""


class PluginDead(ControllerFault):
    """An isolated plugin's process is gone (the fallback drives for the rest of the run)."""


@dataclass(frozen=True)
class AxisInfo:
    """One generalised coordinate: its name, unit, whether an input drives it, its safety limit."""

    name: str
    unit: str
    actuated: bool
    limit: float | None  # |q| bound the safety layer enforces (None: none)


@dataclass(frozen=True)
class InputInfo:
    """One input: its name, unit and the clamp the loop applies (± limit)."""

    name: str
    unit: str
    limit: float


@dataclass(frozen=True)
class RigInfo:
    """What a plugin is told about the rig (state order: positions q, then rates q̇)."""

    name: str
    axes: tuple[AxisInfo, ...]
    inputs: tuple[InputInfo, ...]
    specified: tuple[int, ...]  # axis indices whose desired history the trajectory gives
    period_s: float
    a: np.ndarray  # ẋ = A x + B u about the operating point (2n × 2n)
    b: np.ndarray  # (2n × m)

    @property
    def n(self) -> int:
        return len(self.axes)

    @property
    def m(self) -> int:
        return len(self.inputs)


class ControllerPlugin(ABC):
    """Subclass this, set :attr:`name` (and :attr:`Params` for parameters), implement :meth:`command`."""

    #: the registry name (``controller.kind``); its parameters live in ``[controller.<name>]``
    name: ClassVar[str] = ""
    #: one line for ``labd controllers``
    title: ClassVar[str] = ""
    #: a pydantic model of the parameters (fields with a ``description`` naming the unit); None: none
    Params: ClassVar[type[BaseModel] | None] = None
    #: rig names it is written for (empty: any rig)
    rigs: ClassVar[tuple[str, ...]] = ()

    def __init__(self, rig: RigInfo, params: Any) -> None:
        self.rig = rig
        self.params = params

    def reset(self) -> None:  # noqa: B027 — most laws keep no state
        """State back to its initial value (called before each run)."""

    @abstractmethod
    def command(
        self, t_s: float, q: Sequence[float], dq: Sequence[float], desired: Desired
    ) -> Sequence[float]:
        """One command per input (input units) for the estimated state at time ``t_s``.

        ``desired`` is (positions, rates, accelerations) of the specified axes (``rig.specified``).
        """


class PluginLaw(Controller):
    """A plugin behind the loop's :class:`~controllers.base.Controller` interface (records no DLA fields)."""

    def __init__(self, plugin: ControllerPlugin) -> None:
        self.plugin = plugin
        self.name = plugin.name
        self.t_s = 0.0
        self._command = plugin.command
        self._m = plugin.rig.m

    def set_time(self, t_s: float) -> None:
        self.t_s = t_s

    def reset(self) -> None:
        self.t_s = 0.0
        self.plugin.reset()

    def update(
        self, q: Sequence[float], dq: Sequence[float], desired: Desired, period_s: float, record: list[float]
    ) -> list[float]:
        """The plugin's commands as floats; anything it raises, or a wrong count, is a ControllerFault."""
        try:
            out = [float(v) for v in self._command(self.t_s, q, dq, desired)]
        except Exception as err:  # a plugin's bug must reach the loop as a controller fault, nothing else
            raise ControllerFault(f"{self.name}: raised {type(err).__name__}: {err}") from err
        if len(out) != self._m:
            raise ControllerFault(f"{self.name}: returned {len(out)} commands, the rig has {self._m} inputs")
        return out
