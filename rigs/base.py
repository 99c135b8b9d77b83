"""A rig model: one underactuated mechanical system, described once, in the form (2.1).

    M(q) q̈ + C(q, q̇) q̇ + C_D q̇ + G(q) = B u            (2.1)

A rig says what the rest of labd must know about the system and nothing about runs, processes or the
API: its axes (names, linear or angular, actuated or not), its inputs and the input map B, the matrices
of (2.1), which axes a trajectory specifies and how the others get their desired history, the u₂
stabiliser of the lower rows of (2.2), the trajectories it accepts, its sensors (counts → q), its
limits, its tick-record fields, and the energy that physics tests check. How its runs are shown (plot
panels, the summary's maxima and figures) is the application's (``labd/rigview.py``,
``labd/runfigures.py``), derived from this description.

Conventions every rig keeps (checked by :func:`check_rig`):

- the actuated axes come first, so B = [b·I; 0] with b > 0 the input gain (A4 for a DAQ-volt input,
  1 for a force or torque input): the DLA law is formulated on (2.1) divided by b, as the appendix code
  does, and its commands come out in input units;
- C is *any* factorisation whose product C q̇ is the velocity term: nothing here assumes Ṁ − 2C is
  skew-symmetric (the rolling wheel's is not);
- units are SI; angular axes are in radians.
"""

from __future__ import annotations

import enum
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import create_model

from controllers.laws import LAWS, LawBuilder, ObserverBuilder
from labd.core.errors import ConfigError
from labd.core.section import Section, q
from rigs.sensors import SensorScale

FloatArray = NDArray[np.float64]


class AxisKind(enum.Enum):
    """Linear axes are in metres, angular ones in radians; the field-name units follow."""

    LINEAR = "linear"
    ANGULAR = "angular"

    @property
    def units(self) -> tuple[str, str, str]:
        """(position, velocity, acceleration) unit suffixes used in tick-record field names."""
        return ("m", "mps", "mps2") if self is AxisKind.LINEAR else ("rad", "radps", "radps2")

    @property
    def unit_text(self) -> tuple[str, str, str]:
        return ("m", "m/s", "m/s²") if self is AxisKind.LINEAR else ("rad", "rad/s", "rad/s²")

    @property
    def force_unit(self) -> str:
        """The unit of a generalised force on this axis."""
        return "N" if self is AxisKind.LINEAR else "N·m"


@dataclass(frozen=True, slots=True)
class Axis:
    """One generalised coordinate q_i."""

    name: str  # short, lower case, a valid identifier: "x", "theta", "r", "psi"
    kind: AxisKind
    actuated: bool
    label: str  # in the lab's words: "cart position", "pendulum angle from upright"

    @property
    def unit(self) -> str:
        return self.kind.units[0]

    # the tick record's names (the cart's are today's: x_m, dx_hat_mps, ddtheta_d_radps2 …)
    @property
    def position_field(self) -> str:
        return f"{self.name}_{self.kind.units[0]}"

    @property
    def estimate_fields(self) -> tuple[str, str]:
        u = self.kind.units
        return f"{self.name}_hat_{u[0]}", f"d{self.name}_hat_{u[1]}"

    @property
    def desired_fields(self) -> tuple[str, str, str]:
        u = self.kind.units
        return f"{self.name}_d_{u[0]}", f"d{self.name}_d_{u[1]}", f"dd{self.name}_d_{u[2]}"


@dataclass(frozen=True, slots=True)
class Input:
    """One actuator input u_j, in the units the backend writes (DAQ volts, newtons, newton-metres)."""

    name: str  # the field stem, unit included: "volts" → volts_cmd, volts_applied; "torque_nm" …
    unit: str  # "V", "N", "N·m"
    axis: str  # the actuated axis it drives
    label: str


@dataclass(frozen=True, slots=True)
class Sensor:
    """One raw channel the backend reads as an integer count."""

    name: str  # the field stem: "cart" → cart_counts
    axis: str  # the axis it measures
    kind: Literal["encoder", "analog"]
    label: str

    @property
    def field(self) -> str:
        return f"{self.name}_counts"


@dataclass(frozen=True, slots=True)
class AuxiliaryState:
    """A state the simulator integrates beside (q, q̇) and logs per tick, e.g. the rolling wheel's
    contact point (4.2)–(4.3): it follows from q, q̇ and feeds nothing back into (2.1)."""

    field: str  # the tick field, unit included: "contact_x_m"
    unit: str  # "m"
    label: str


@dataclass(frozen=True, slots=True)
class Parameter:
    """A named constant with its unit and where it comes from (for ``labd rigs show``)."""

    name: str
    value: Any
    unit: str
    source: str = ""


@dataclass(frozen=True, slots=True)
class AxisLimit:
    """What a run may ask of one axis (None: unbounded)."""

    position: float | None = None  # |q| bound, axis units
    velocity: float | None = None
    acceleration: float | None = None


@dataclass(frozen=True, slots=True)
class AxisSafety:
    """A limit the loop's safety monitor checks on one axis every tick."""

    axis: str
    limit: float  # |q| bound, axis units
    kind: Literal["travel", "pendulum", "axis"] = "axis"  # travel: plus the braking distance
    braking_decel: float | None = None


@dataclass(frozen=True)
class RigLimits:
    """The limits a trajectory and the safety monitor check, per axis and per input."""

    axes: dict[str, AxisLimit] = field(default_factory=dict)
    inputs: dict[str, float] = field(default_factory=dict)  # |u| bound per input name, input units


class NoLimits(Section):
    """``[rig.limits]`` of a rig whose limits live in its plant block: nothing to set here."""


class RigModel(ABC):
    """An n-DOF, m-input underactuated mechanical system (2.1) with everything labd needs to run it.

    Subclasses set the class attributes and implement the matrices; one instance holds one parameter
    set (``plant``, a validated :attr:`plant_model`).
    """

    #: registry name, e.g. "lab-cart"
    name: ClassVar[str]
    #: one line for ``labd rigs``
    title: ClassVar[str]
    #: where the model comes from in the thesis, e.g. "Chapter 5, (5.26)"
    source: ClassVar[str]
    axes: ClassVar[tuple[Axis, ...]]
    inputs: ClassVar[tuple[Input, ...]]
    sensors: ClassVar[tuple[Sensor, ...]]
    #: the axes a trajectory specifies (actuated ones for a cart, unactuated for the ball and beam,
    #: all of them for the rolling wheel); the law generates the others' desired history
    specified: ClassVar[tuple[str, ...]]
    #: how the unspecified axes get their desired history: integrating the lower rows of (2.2) at
    #: acceleration level, at velocity level with a backward difference (Chapter 4's second scheme),
    #: or not at all (every axis specified)
    desired_mode: ClassVar[Literal["acceleration", "velocity", "none"]] = "acceleration"
    #: trajectory kinds (``trajectory.kind``) this rig accepts
    trajectories: ClassVar[tuple[str, ...]]
    #: control laws (``controller.kind``) this rig runs
    controllers: ClassVar[tuple[str, ...]] = tuple(k for k, law in LAWS.items() if law.build is not None)
    #: the rig's own builders, by kind, in place of controllers.laws' generic ones (labd.assembly asks
    #: here first): a faster closed form of the same law, or a law only this rig has
    laws: ClassVar[Mapping[str, LawBuilder]] = {}
    observers: ClassVar[Mapping[str, ObserverBuilder]] = {}
    #: pydantic models of its config blocks: ``[rig.plant]`` (also ``[sim.plant]``, the true plant),
    #: the sensors block ``[rig.<sensors_key>]``, ``[rig.limits]``; ``[sim.initial]`` and ``[sim.encoders]``
    #: (grid offsets, noise) are generated from the axes and sensors unless the rig gives its own
    plant_model: ClassVar[type[Section]]
    sensors_model: ClassVar[type[Section]]
    limits_model: ClassVar[type[Section]] = NoLimits
    sensors_key: ClassVar[str] = "sensors"
    initial_model: ClassVar[type[Section] | None] = None
    sim_sensors_model: ClassVar[type[Section] | None] = None
    #: states the simulator integrates beside (q, q̇) by :meth:`auxiliary_rates` and logs per tick (their
    #: initial values are ``[sim.initial]`` keys after the rates)
    auxiliary: ClassVar[tuple[AuxiliaryState, ...]] = ()
    #: float fields the rig's law adds to the control block (after the commands), in this order
    extra_fields: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def config_sections(cls) -> dict[str, type[Section]]:
        """Config path → the model that validates it, for every block this rig owns."""
        return {
            "rig.plant": cls.plant_model,
            f"rig.{cls.sensors_key}": cls.sensors_model,
            "rig.limits": cls.limits_model,
            "sim.plant": cls.plant_model,
            "sim.encoders": cls.sim_sensors_model or _generated_sim_sensors(cls),
            "sim.initial": cls.initial_model or _generated_initial(cls),
        }

    def __init__(self, plant: Section) -> None:
        self.plant = plant

    # --- dimensions and names ----------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.axes)

    @property
    def m(self) -> int:
        return len(self.inputs)

    def axis_index(self, name: str) -> int:
        for i, ax in enumerate(self.axes):
            if ax.name == name:
                return i
        raise ConfigError(
            f"rig {self.name}: no axis {name!r}; its axes are {', '.join(a.name for a in self.axes)}"
        )

    @property
    def specified_indices(self) -> tuple[int, ...]:
        return tuple(self.axis_index(a) for a in self.specified)

    @property
    def unspecified_indices(self) -> tuple[int, ...]:
        spec = set(self.specified_indices)
        return tuple(i for i in range(self.n) if i not in spec)

    # --- (2.1) -------------------------------------------------------------------------------------
    @abstractmethod
    def mass_matrix(self, q: FloatArray) -> FloatArray:
        """M(q), n × n, symmetric positive definite."""

    @abstractmethod
    def coriolis_matrix(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        """C(q, q̇), n × n: any factorisation whose C q̇ is the velocity term."""

    @abstractmethod
    def damping_matrix(self) -> FloatArray:
        """C_D, n × n (viscous damping, e.g. A3 on the cart, C_d on the ball)."""

    @abstractmethod
    def gravity_vector(self, q: FloatArray) -> FloatArray:
        """G(q), n entries."""

    @property
    @abstractmethod
    def input_gain(self) -> float:
        """b of B = [b·I; 0]: generalised force per input unit (A4 N/V, or 1)."""

    def input_matrix(self) -> FloatArray:
        """B of (2.1), n × m: [b·I; 0]."""
        b = np.zeros((self.n, self.m))
        b[: self.m, : self.m] = self.input_gain * np.eye(self.m)
        return b

    def accelerations(self, q: FloatArray, dq: FloatArray, force: FloatArray) -> FloatArray:
        """q̈ of (2.1) for generalised forces ``force`` (n entries: B u plus any disturbance)."""
        rhs = force - (self.coriolis_matrix(q, dq) + self.damping_matrix()) @ dq - self.gravity_vector(q)
        return np.asarray(np.linalg.solve(self.mass_matrix(q), rhs), dtype=np.float64)

    def dynamics(self, t: float, x: FloatArray, u: FloatArray) -> FloatArray:
        """dx/dt of the state x = (q, q̇) under inputs u (input units), no friction; for solve_ivp."""
        n = self.n
        ddq = self.accelerations(x[:n], x[n:], self.input_matrix() @ np.atleast_1d(u))
        return np.concatenate([x[n:], ddq])

    @abstractmethod
    def energy_j(self, q: FloatArray, dq: FloatArray) -> float:
        """Kinetic plus potential energy (J); conserved without damping, inputs and friction."""

    def auxiliary_rates(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        """d/dt of the :attr:`auxiliary` states at (q, q̇) (none by default)."""
        return np.zeros(0)

    # --- operating point and linearisation ---------------------------------------------------------
    def operating_point(self) -> tuple[FloatArray, FloatArray]:
        """(q₀, u₀) the observer is linearised about (default: q = 0, u = 0)."""
        return np.zeros(self.n), np.zeros(self.m)

    def linearized(
        self, q0: FloatArray | None = None, u0: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """(A, B) of ẋ = A x + B u about (q₀, q̇ = 0, u₀), by central differences of :meth:`dynamics`."""
        if q0 is None or u0 is None:
            q_op, u_op = self.operating_point()
            q0 = q_op if q0 is None else q0
            u0 = u_op if u0 is None else u0
        n, m = self.n, self.m
        x0 = np.concatenate([np.asarray(q0, float), np.zeros(n)])
        u0 = np.asarray(u0, float)
        a = np.zeros((2 * n, 2 * n))
        b = np.zeros((2 * n, m))
        for j in range(2 * n):
            h = 1e-6 * max(1.0, abs(x0[j]))
            dx = np.zeros(2 * n)
            dx[j] = h
            a[:, j] = (self.dynamics(0.0, x0 + dx, u0) - self.dynamics(0.0, x0 - dx, u0)) / (2 * h)
        for j in range(m):
            h = 1e-6 * max(1.0, abs(u0[j]))
            du = np.zeros(m)
            du[j] = h
            b[:, j] = (self.dynamics(0.0, x0, u0 + du) - self.dynamics(0.0, x0, u0 - du)) / (2 * h)
        return a, b

    # --- the law's rig-specific part (the DLA's; a rig that does not offer the DLA leaves it) ---------
    def u2(
        self,
        q: FloatArray,
        dq: FloatArray,
        q_d: FloatArray,
        dq_d: FloatArray,
        ddq_d: FloatArray,
        lam: FloatArray,
        gamma: float,
    ) -> FloatArray:
        """u₂ that stabilises the lower n − m rows of (2.2), generalised-force units (before 1/b).

        ``lam`` is the diagonal of Λ; ``ddq_d`` holds the specified axes' desired accelerations (the
        others' entries are whatever the law has so far: do not rely on them).
        """
        raise ConfigError(f"rig {self.name}: the DLA needs the rig's u₂ stabiliser, and this rig has none")

    # --- sensors, limits and the parts of a run (the cart overrides these with its fast path) ----------
    @abstractmethod
    def sensor_scales(self, sensors: Section) -> list[SensorScale]:
        """One linear scale per sensor, in :attr:`sensors` order, from the sensors block."""

    def measurement(self, sensors: Section) -> Callable[[Sequence[int]], list[float]]:
        """counts → the measured coordinates (one per sensor, in sensor order)."""
        scales = self.sensor_scales(sensors)

        def positions(counts: Sequence[int]) -> list[float]:
            return [s.value(c) for s, c in zip(scales, counts, strict=True)]

        return positions

    @property
    def measured_axes(self) -> tuple[int, ...]:
        """The axis each sensor measures."""
        return tuple(self.axis_index(s.axis) for s in self.sensors)

    def measurement_matrix(self) -> FloatArray:
        """C of y = C (q, q̇): the sensors measure positions."""
        c = np.zeros((len(self.sensors), 2 * self.n))
        for row, i in enumerate(self.measured_axes):
            c[row, i] = 1.0
        return c

    def safety_limits(self, safety: Any, balancing: bool) -> list[AxisSafety]:
        """The per-tick axis limits: ``safety.limits`` (axis name → |q| bound) by default."""
        for name in safety.limits:
            self.axis_index(name)  # a limit on an axis the rig does not have is an error
        return [AxisSafety(name, float(lim)) for name, lim in safety.limits.items()]

    def limits(self, limits: Any = None, max_input: float | None = None) -> RigLimits:
        """The per-axis and per-input limits (from ``[rig.limits]``, or the plant block, and the clamp)."""
        return RigLimits()

    @abstractmethod
    def trajectory(
        self, cfg: Any, limits: Section, max_input: float, base_dir: Any = None, duration_s: float = 60.0
    ) -> Any:
        """The configured desired history of the specified axes (a ``controllers.pipeline.AxesTrajectory``),
        refused with a TrajectoryError naming the limit when the rig cannot follow it."""

    def initial_desired(self, trajectory: Any) -> tuple[list[float] | None, list[float] | None]:
        """(q_d, q̇_d) of the unspecified axes at t = 0 (default: 0, at rest)."""
        return None, None

    def start_rates(self, trajectory: Any) -> list[float]:
        """q̇ the observer starts from (n entries): a run starts on its trajectory, so the specified axes
        at the trajectory's rates at t = 0, the others at :meth:`initial_desired`'s (default 0)."""
        rates = [0.0] * self.n
        if trajectory is None:
            return rates
        _, dq_d0 = self.initial_desired(trajectory)
        for i, v in zip(self.unspecified_indices, dq_d0 or (), strict=False):
            rates[i] = float(v)
        _, vel, _ = trajectory.sample(0.0)
        for i, v in zip(self.specified_indices, vel, strict=True):
            rates[i] = float(v)
        return rates

    # --- description -------------------------------------------------------------------------------
    @abstractmethod
    def parameters(self) -> list[Parameter]:
        """The plant constants with units and sources, for ``labd rigs show``."""

    @property
    def tracking_axes(self) -> tuple[str, ...]:
        """The axes whose error is the run summary's tracking error (default: the specified ones)."""
        return self.specified


def check_rig(rig: RigModel) -> None:
    """Refuse a rig whose description is inconsistent, with one line naming the rig and what is wrong."""
    where = f"rig {getattr(rig, 'name', type(rig).__name__)}"
    names = [a.name for a in rig.axes]
    if len(set(names)) != len(names) or not names:
        raise ConfigError(f"{where}: axis names {names} must be distinct and non-empty")
    for a in names:
        if not a.isidentifier() or a.lower() != a:
            raise ConfigError(f"{where}: axis name {a!r} must be a lower-case identifier")
    n, m = rig.n, rig.m
    if not 1 <= m <= n:
        raise ConfigError(f"{where}: needs 1 ≤ m ≤ n inputs, has m = {m} for n = {n} axes")
    actuated = [a.actuated for a in rig.axes]
    if actuated != [True] * m + [False] * (n - m):
        raise ConfigError(
            f"{where}: the {m} actuated axes must come first (B = [b·I; 0]); actuated flags are {actuated}"
        )
    for j, u in enumerate(rig.inputs):
        if u.axis != names[j]:
            raise ConfigError(f"{where}: input {u.name!r} must drive axis {names[j]!r}, not {u.axis!r}")
    for s in rig.sensors:
        if s.axis not in names:
            raise ConfigError(
                f"{where}: sensor {s.name!r} measures axis {s.axis!r}, which the rig does not have"
            )
    for a in rig.specified:
        if a not in names:
            raise ConfigError(
                f"{where}: trajectory specifies axis {a!r}, which the rig does not have ({names})"
            )
    if not rig.specified:
        raise ConfigError(f"{where}: a trajectory must specify at least one axis")
    if rig.desired_mode == "none" and len(rig.specified) != n:
        raise ConfigError(
            f"{where}: desired_mode 'none' needs every axis specified, not {list(rig.specified)}"
        )
    unknown = [k for k in rig.controllers if k not in LAWS]
    if unknown:
        raise ConfigError(
            f"{where}: runs controllers {unknown} that are not built-in kinds ({', '.join(LAWS)})"
        )
    if "dla" in rig.controllers and type(rig).u2 is RigModel.u2:
        raise ConfigError(f"{where}: offers the DLA (controllers) but writes no u₂ stabiliser (RigModel.u2)")
    if not (rig.input_gain > 0 and math.isfinite(rig.input_gain)):
        raise ConfigError(f"{where}: input gain b = {rig.input_gain!r} must be finite and > 0")
    q0, u0 = rig.operating_point()
    shapes = {
        "M(q)": (np.shape(rig.mass_matrix(q0)), (n, n)),
        "C(q, q̇)": (np.shape(rig.coriolis_matrix(q0, np.zeros(n))), (n, n)),
        "C_D": (np.shape(rig.damping_matrix()), (n, n)),
        "G(q)": (np.shape(rig.gravity_vector(q0)), (n,)),
        "B": (np.shape(rig.input_matrix()), (n, m)),
        "u₀": (np.shape(u0), (m,)),
    }
    for what, (got, want) in shapes.items():
        if tuple(got) != want:
            raise ConfigError(f"{where}: {what} has shape {tuple(got)}, expected {want} (n = {n}, m = {m})")
    mass = rig.mass_matrix(q0)
    if not np.allclose(mass, mass.T) or np.min(np.linalg.eigvalsh(0.5 * (mass + mass.T))) <= 0:
        raise ConfigError(f"{where}: M(q₀) = {mass.tolist()} is not symmetric positive definite")


def vector_fields(stem: str, k: int) -> tuple[str, ...]:
    """Names of a k-vector's fields: ``u1`` for one entry, ``u1_1, u1_2 …`` for more."""
    return (stem,) if k == 1 else tuple(f"{stem}_{i}" for i in range(1, k + 1))


_GENERATED: dict[tuple[type[RigModel], str], type[Section]] = {}


def _publish(cls: type[RigModel], kind: str, model: type[Section]) -> type[Section]:
    """Name a generated model ``rigs.generated.<rig>__<kind>`` so that configs pickle (spawned processes)."""
    model.__module__ = "rigs.generated"
    model.__qualname__ = model.__name__ = f"{cls.name.replace('-', '_')}__{kind}"
    _GENERATED[(cls, kind)] = model
    return model


def generated_model(attr: str) -> type[Section]:
    """The generated model ``attr`` names (``<rig>__initial`` or ``<rig>__sensors``), made if needed."""
    from rigs.registry import rig_class

    rig, _, kind = attr.rpartition("__")
    cls = rig_class(rig.replace("_", "-"))
    return _generated_initial(cls) if kind == "initial" else _generated_sim_sensors(cls)


def _generated_initial(cls: type[RigModel]) -> type[Section]:
    """``[sim.initial]`` for a rig: each axis's position and velocity, named like its tick fields."""

    key = (cls, "initial")
    if key not in _GENERATED:
        fields: dict[str, Any] = {}
        for a in cls.axes:  # positions first, then rates: the order of the state (q, q̇)
            fields[a.position_field] = (float, q(0.0, a.kind.unit_text[0], allow_inf_nan=False))
        for a in cls.axes:
            u, ut = a.kind.units, a.kind.unit_text
            fields[f"d{a.name}_{u[1]}"] = (float, q(0.0, ut[1], allow_inf_nan=False))
        for aux in cls.auxiliary:  # then the auxiliary states, in their order
            fields[aux.field] = (float, q(0.0, f"{aux.unit}: {aux.label}", allow_inf_nan=False))
        _publish(cls, "initial", create_model(f"{cls.__name__}Initial", __base__=Section, **fields))
    return _GENERATED[key]


def _generated_sim_sensors(cls: type[RigModel]) -> type[Section]:
    """``[sim.encoders]`` for a rig: each sensor's quantisation-grid offset, plus noise and its seed."""

    key = (cls, "sensors")
    if key not in _GENERATED:
        fields: dict[str, Any] = {
            f"{s.name}_offset_counts": (
                float,
                q(0.0, "counts (fractional offset of the grid)", allow_inf_nan=False),
            )
            for s in cls.sensors
        }
        fields["noise_counts_std"] = (float, q(0.0, "counts, standard deviation of added sensor noise", ge=0))
        fields["seed"] = (int, q(0, "integer seed for the noise", ge=0))
        _publish(cls, "sensors", create_model(f"{cls.__name__}SimSensors", __base__=Section, **fields))
    return _GENERATED[key]
