"""The one interface every control law implements, and the layout of the control record it writes into.

A law is pure computation: given the state the loop believes (measured positions, observer velocities),
the specified axes' desired trajectory sample and the tick period, :meth:`Controller.update` returns one
command per input in input units (DAQ volts, newtons, N·m) and writes its internals, the fields it
declares in :attr:`Controller.record`, into the per-tick control record (:class:`ControlLayout` order).
Its own state is explicit and reset by :meth:`Controller.reset`; there are no clocks, no I/O and no
globals, so the same inputs always give bit-identical outputs.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

#: (positions, velocities, accelerations) of the specified axes, one entry per specified axis
Desired = tuple[Sequence[float], Sequence[float], Sequence[float]]


#: the groups of per-tick quantities a law may declare it writes (its record fields), in record order:
#: K_D's upper triangle (2.20), s (2.4), u₁ (2.35), u₂, F₁, F₂ (2.22), ‖s‖ and the Lemma 2.1 bound (2.53),
#: and a state feedback's gain terms (K_jk·e_k, one per input and state, in input units)
LAW_GROUPS = ("kd", "s", "u1", "u2", "f1", "f2", "bound", "terms")
#: what the DLA declares (every log before laws declared their fields had these, whatever the law)
DLA_RECORD: tuple[str, ...] = ("kd", "s", "u1", "u2", "f1", "f2", "bound")
#: what a state feedback (linear, LQR) declares
GAIN_TERMS: tuple[str, ...] = ("terms",)


def group_size(group: str, n: int, m: int) -> int:
    """How many fields ``group`` has on an n-axis, m-input rig."""
    sizes = {"kd": n * (n + 1) // 2, "s": n, "u1": m, "u2": n - m, "f1": m, "f2": m, "bound": 6}
    return sizes[group] if group in sizes else 2 * n * m


def check_record(record: Sequence[str], where: str) -> tuple[str, ...]:
    """``record`` as a tuple, refused (ValueError, one line) unless its groups are known and in order."""
    groups = tuple(record)
    if any(g not in LAW_GROUPS for g in groups) or list(groups) != sorted(groups, key=LAW_GROUPS.index):
        raise ValueError(
            f"{where}: record fields {list(groups)} must be groups of {list(LAW_GROUPS)}, in order"
        )
    return groups


@dataclass(frozen=True)
class ControlLayout:
    """Where each quantity sits in the control record of an n-axis, m-input rig (``rigs.schema`` order).

    positions (n) · per axis (estimate, its rate) · per axis (desired, rate, acceleration) · the fields
    the law declares (``record``: groups of :data:`LAW_GROUPS`; the DLA's by default) · per input law,
    anti-stiction, command · ``n_extra`` fields the observer and controller add. A group the law does
    not declare has no fields (its index tuple is empty).
    """

    n: int
    m: int
    n_extra: int = 0
    record: tuple[str, ...] = DLA_RECORD

    def __post_init__(self) -> None:
        object.__setattr__(self, "record", check_record(self.record, "ControlLayout"))

    def _at(self, start: int, k: int) -> tuple[int, ...]:
        return tuple(range(start, start + k))

    @cached_property
    def groups(self) -> dict[str, tuple[int, ...]]:
        """Each of :data:`LAW_GROUPS` → its indices (empty when the law does not declare it)."""
        out: dict[str, tuple[int, ...]] = {}
        at = 6 * self.n
        for g in LAW_GROUPS:
            k = group_size(g, self.n, self.m) if g in self.record else 0
            out[g] = self._at(at, k)
            at += k
        return out

    @cached_property
    def position(self) -> tuple[int, ...]:
        return self._at(0, self.n)

    @cached_property
    def estimate(self) -> tuple[int, ...]:
        return tuple(self.n + 2 * i for i in range(self.n))

    @cached_property
    def rate_estimate(self) -> tuple[int, ...]:
        return tuple(self.n + 2 * i + 1 for i in range(self.n))

    @cached_property
    def desired(self) -> tuple[int, ...]:
        return tuple(3 * self.n + 3 * i for i in range(self.n))

    @cached_property
    def desired_rate(self) -> tuple[int, ...]:
        return tuple(3 * self.n + 3 * i + 1 for i in range(self.n))

    @cached_property
    def desired_acceleration(self) -> tuple[int, ...]:
        return tuple(3 * self.n + 3 * i + 2 for i in range(self.n))

    @property
    def kd(self) -> tuple[int, ...]:
        """K_D's upper triangle, row by row (kd11, kd12, …, kd22, …)."""
        return self.groups["kd"]

    @property
    def s(self) -> tuple[int, ...]:
        return self.groups["s"]

    @property
    def u1(self) -> tuple[int, ...]:
        return self.groups["u1"]

    @property
    def u2(self) -> tuple[int, ...]:
        return self.groups["u2"]

    @property
    def f1(self) -> tuple[int, ...]:
        return self.groups["f1"]

    @property
    def f2(self) -> tuple[int, ...]:
        return self.groups["f2"]

    @property
    def bound(self) -> tuple[int, ...]:
        """‖s‖, c1, c2, c3, δ, B."""
        return self.groups["bound"]

    @property
    def terms(self) -> tuple[int, ...]:
        """A state feedback's K_jk·e_k, input by input, states in (q, q̇) order."""
        return self.groups["terms"]

    @cached_property
    def law(self) -> tuple[int, ...]:
        return self._at(6 * self.n + sum(len(v) for v in self.groups.values()), self.m)

    @cached_property
    def feedforward(self) -> tuple[int, ...]:
        return self._at(self.law[-1] + 1, self.m)

    @cached_property
    def command(self) -> tuple[int, ...]:
        return self._at(self.feedforward[-1] + 1, self.m)

    @cached_property
    def extra(self) -> tuple[int, ...]:
        return self._at(self.command[-1] + 1, self.n_extra)

    @property
    def size(self) -> int:
        return self.command[-1] + 1 + self.n_extra


class Controller(ABC):
    """A control law behind one interface (DLA, linear state feedback, LQR, feed-forward).

    :attr:`record` declares the fields it writes (groups of :data:`LAW_GROUPS`, at the indices
    ``ControlLayout(n, m, record=...)`` gives them); the run's control record is laid out from it.
    """

    name: str
    #: the record fields this law writes (a wrapper declares its inner law's)
    record: tuple[str, ...] = ()

    def unrecorded(self) -> Controller:
        """This law writing nothing into the record: a fallback beside a candidate whose record it is.

        A law that writes its declared fields on every tick refuses (TypeError); the state feedbacks
        (the supervisor's LQR fallback) and the wrappers around them do not."""
        if self.record:
            raise TypeError(f"{self.name}: writes its record fields {list(self.record)} on every tick")
        return self

    @abstractmethod
    def reset(self) -> None:
        """Controller state back to its initial value (K_D = K_Df, desired history at its start)."""

    @abstractmethod
    def update(
        self,
        q: Sequence[float],
        dq: Sequence[float],
        desired: Desired,
        period_s: float,
        record: list[float],
    ) -> list[float]:
        """The commands (input units) for this tick; fills its part of ``record``; advances own state.

        Raises :class:`labd.core.errors.ControllerFault` on a singularity, a non-finite value or a runaway.
        """


class CartController(Controller):
    """A law written for the cart in plain floats (the fast path); :meth:`update` unpacks to it."""

    @abstractmethod
    def command(
        self,
        cart_position_m: float,
        pendulum_angle_rad: float,
        cart_velocity_mps: float,
        pendulum_rate_radps: float,
        x_d_m: float,
        dx_d_mps: float,
        ddx_d_mps2: float,
        period_s: float,
        record: list[float],
    ) -> float:
        """The command for this tick (input units)."""

    def update(
        self,
        q: Sequence[float],
        dq: Sequence[float],
        desired: Desired,
        period_s: float,
        record: list[float],
    ) -> list[float]:
        pos, vel, acc = desired
        return [self.command(q[0], q[1], dq[0], dq[1], pos[0], vel[0], acc[0], period_s, record)]


#: the cart's layout (n = 2, m = 1): its indices are the ones logs have always had
CART = ControlLayout(2, 1)
I_X, I_THETA = CART.position
I_X_HAT, I_THETA_HAT = CART.estimate
I_DX_HAT, I_DTHETA_HAT = CART.rate_estimate
I_X_D, I_THETA_D = CART.desired
I_DX_D, I_DTHETA_D = CART.desired_rate
I_DDX_D, I_DDTHETA_D = CART.desired_acceleration
I_KD11, I_KD12, I_KD22 = CART.kd
I_S1, I_S2 = CART.s
(I_U1,) = CART.u1
(I_U2,) = CART.u2
(I_F1,) = CART.f1
(I_F2,) = CART.f2
I_S_NORM, I_C1, I_C2, I_C3, I_DELTA, I_BOUND = CART.bound
(I_VOLTS_LAW,) = CART.law
(I_VOLTS_FF,) = CART.feedforward
(I_VOLTS_CMD,) = CART.command
