"""The runtime-assurance (simplex) supervisor: a candidate law drives the rig while a verified fallback
and a certificate of the states it recovers from decide, every tick, whose command is applied.

The certificate is a level set {eᵀPe ≤ c} of the fallback closed loop's Lyapunov function on the rig's
linearisation discretised at the loop's rate (P from the LQR's Riccati equation, which is the discrete
Lyapunov equation A_clᵀPA_cl − P = −(Q + KᵀRK)); c is the largest level inside the state limits and the
fallback's input limits, each shrunk by a margin: c = minᵢ hᵢ² / (aᵢᵀP⁻¹aᵢ) for rows |aᵢᵀe| ≤ hᵢ.

Each tick the candidate's command is applied only if the model's one-step prediction
e⁺ = A_d e + B_d (u − N q_d) stays at eᵀPe ≤ ρc (or does no worse than the fallback's own command); a
raise, a non-finite answer or one beyond the input limits is the fallback's tick at once. Control is
handed back after eᵀPe/c stayed below a lower ratio for a dwell (hysteresis), or never. Mode, reason
and ratio go into the tick record, with the candidate's own answer, so a replay can reproduce every
decision. N q_d is the input that holds the rig at rest at the desired position
(``controllers.linear.holding_gain``: the ball's weight on the beam; none on the carts): the error
dynamics are linear about it, and the fallback's −K e rides on it, so its input rows get only the room
it leaves.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from controllers.base import Controller, Desired
from controllers.observer import discretize
from controllers.plugin import PluginDead, PluginLate
from labd.core.errors import ConfigError, ControllerFault


class Mode(enum.IntEnum):
    """Who drives the rig this tick (``supervisor_mode``)."""

    CANDIDATE = 0
    FALLBACK = 1


class Reason(enum.IntEnum):
    """Why this tick's command is the one applied (``supervisor_reason``)."""

    OK = 0  # the candidate's command, accepted
    CERTIFICATE = 1  # its prediction leaves {eᵀPe ≤ ρc}
    RAISED = 2
    NON_FINITE = 3
    OUT_OF_RANGE = 4  # beyond the input limits
    DWELL = 5  # on the fallback, waiting for the state to settle before handing back
    LATE = 6  # an isolated plugin gave no answer within its deadline
    DEAD = 7  # an isolated plugin's process is gone: the fallback for the rest of the run

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", "-")


def supervisor_fields(inputs: Sequence[str]) -> tuple[str, ...]:
    """The control block's fields the supervisor adds: mode, reason, ratio eᵀPe/c, the candidate's answer."""
    return ("supervisor_mode", "supervisor_reason", "supervisor_ratio", *(f"candidate_{u}" for u in inputs))


@dataclass(frozen=True)
class Limit:
    """One row |aᵀe| ≤ h of the certificate, named for the report."""

    name: str
    a: np.ndarray
    h: float


@dataclass(frozen=True)
class Certificate:
    """{eᵀPe ≤ c} for the fallback u = N q_d − K e on e⁺ = A_d e + B_d (u − N q_d); ``binding`` names the
    row that sets c; ``hold`` is N (None: no holding input)."""

    a_d: np.ndarray
    b_d: np.ndarray
    k: np.ndarray
    p: np.ndarray
    c: float
    binding: str
    rows: tuple[Limit, ...]
    hold: np.ndarray | None = None

    def describe(self) -> dict[str, Any]:
        """Plain data for the log's metadata and ``labd controllers check``."""
        return {
            "c": self.c,
            "binding": self.binding,
            "k": self.k.tolist(),
            "p": self.p.tolist(),
            "limits": [{"name": r.name, "h": r.h} for r in self.rows],
            "closed_loop_spectral_radius": float(max(abs(np.linalg.eigvals(self.a_d - self.b_d @ self.k)))),
            **({"hold": self.hold.tolist()} if self.hold is not None else {}),
        }


def unstabilisable(a_d: np.ndarray, b_d: np.ndarray) -> int | None:
    """The state entry most involved in a mode that no input reaches and that does not decay (the PBH
    test: wᵀ[A_d − λI, B_d] = 0 for an eigenvalue |λ| ≥ 1), or None when (A_d, B_d) is stabilisable."""
    n = a_d.shape[0]
    for lam in np.linalg.eigvals(a_d):
        if abs(lam) < 1.0 - 1e-9:
            continue
        pbh = np.hstack([a_d - lam * np.eye(n), b_d]).T
        _, sv, vh = np.linalg.svd(pbh)
        if sv[-1] <= 1e-9 * max(1.0, sv[0]):
            return int(np.argmax(np.abs(vh[-1])))
    return None


def lqr_certificate(
    a: np.ndarray,
    b: np.ndarray,
    q_diag: Sequence[float],
    r: float,
    period_s: float,
    limits: Sequence[Limit],
    input_limit: float,
    margin: float,
    hold: np.ndarray | None = None,
    held: Sequence[float] = (),
    states: Sequence[str] = (),
) -> Certificate:
    """The LQR fallback's certificate: P from the discrete Riccati equation, c from the shrunk limits.

    ``limits`` hold the state rows unshrunk; the fallback's |Kⱼe| ≤ input_limit − held[j] rows are added
    here (``held``: the largest holding input |N q_d| per input over the run). Raises ConfigError when the
    design fails or no positive level fits (``states`` name the state's entries for that line).
    """
    a_d, b_d = discretize(a, b, period_s)
    stuck = unstabilisable(a_d, b_d)
    if stuck is not None:
        what = states[stuck] if stuck < len(states) else f"state {stuck}"
        raise ConfigError(
            f"supervisor: no certificate: the linearisation at the operating point is not stabilisable "
            f"(no input moves {what} there), so no LQR fallback exists"
        )
    qm = np.diag(np.asarray(q_diag, dtype=float))
    rm = float(r) * np.eye(b.shape[1])
    import scipy.linalg  # when a supervisor is designed, not with the module: a run's start needs none

    try:
        p = scipy.linalg.solve_discrete_are(a_d, b_d, qm, rm)
        k = np.linalg.solve(rm + b_d.T @ p @ b_d, b_d.T @ p @ a_d)
        p_inv = np.linalg.inv(p)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise ConfigError(f"supervisor: no certificate: the LQR fallback's design failed ({err})") from err
    if not np.all(np.isfinite(p)) or float(np.min(np.linalg.eigvalsh((p + p.T) / 2))) <= 0:
        raise ConfigError("supervisor: no certificate: the Riccati solution P is not positive definite")
    rows = [Limit(r_.name, r_.a, (1.0 - margin) * r_.h) for r_ in limits]
    room = [input_limit - (held[j] if j < len(held) else 0.0) for j in range(k.shape[0])]
    rows += [Limit(f"input {j}", k[j], (1.0 - margin) * room[j]) for j in range(k.shape[0])]
    best, binding = math.inf, ""
    for row in rows:
        if not row.h > 0:
            raise ConfigError(f"supervisor: no certificate: the limit {row.name} leaves no room ({row.h:g})")
        level = row.h**2 / float(row.a @ p_inv @ row.a)
        if level < best:
            best, binding = level, row.name
    if not (math.isfinite(best) and best > 0):
        raise ConfigError("supervisor: no certificate: no positive level set fits the limits")
    return Certificate(a_d, b_d, k, p, best, binding, tuple(rows), hold)


class SimplexSupervisor(Controller):
    """The candidate law with the fallback beside it; fills its record fields at ``slots``."""

    def __init__(
        self,
        candidate: Controller,
        fallback: Controller,
        certificate: Certificate,
        *,
        specified: Sequence[int],
        input_limit: float,
        rho: float,
        handback: bool,
        handback_ratio: float,
        dwell_ticks: int,
        slots: Sequence[int],
    ) -> None:
        self.candidate = candidate
        #: the candidate's own events (an isolated plugin's priority changes), moved into :attr:`events`
        self._candidate_notes: list[tuple[str, dict[str, Any]]] = getattr(candidate, "notes", [])
        self.fallback = fallback
        self.certificate = certificate
        self.name = candidate.name
        self.record = candidate.record  # the candidate's record: the fallback writes none of its own
        self.specified = tuple(specified)
        self.input_limit = input_limit
        self.rho = rho
        self.handback = self._handback = handback
        self.handback_ratio = handback_ratio
        self.dwell_ticks = dwell_ticks
        cert = certificate
        self.n = cert.a_d.shape[0] // 2
        self.m = cert.b_d.shape[1]
        c = cert.c
        # V(e)/c and the one-step V(A e + B u)/c = eᵀMe + 2uᵀGe + uᵀHu, all over c: plain floats
        p_c = cert.p / c
        m_c = cert.a_d.T @ cert.p @ cert.a_d / c
        # both forms are symmetric: one pass over the upper triangle gives eᵀPe/c and eᵀMe/c
        self._tri = tuple(
            (
                i,
                j,
                float(p_c[i, j] + p_c[j, i]) if i != j else float(p_c[i, i]),
                float(m_c[i, j] + m_c[j, i]) if i != j else float(m_c[i, i]),
            )
            for i in range(2 * self.n)
            for j in range(i, 2 * self.n)
        )
        self._g = _rows(cert.b_d.T @ cert.p @ cert.a_d / c)
        self._h = _rows(cert.b_d.T @ cert.p @ cert.b_d / c)
        self._hold = _rows(cert.hold) if cert.hold is not None else None
        self._slots = tuple(slots)
        self.t_s = 0.0
        self._set_time = getattr(candidate, "set_time", None)
        self.events: list[tuple[str, dict[str, Any]]] = []
        self.reset()

    def set_time(self, t_s: float) -> None:
        self.t_s = t_s
        if self._set_time is not None:
            self._set_time(t_s)

    def reset(self) -> None:
        self.handback = self._handback
        self.candidate.reset()
        self.fallback.reset()
        self.mode = Mode.CANDIDATE
        self._calm = 0
        self.ticks = 0
        self.fallback_ticks = 0
        self.switches = 0
        self.first: dict[str, Any] | None = None
        self.events = []

    def start(self) -> None:
        """Start an isolated candidate's process (before the rig is armed)."""
        start = getattr(self.candidate, "start", None)
        if start is not None:
            start()

    def follow_loop(self) -> None:
        """The loop's process is tuned for a real-time run: an isolated candidate's process follows it."""
        follow = getattr(self.candidate, "follow_loop", None)
        if follow is not None:
            follow()

    def simulated_clock(self) -> None:
        """Tell an isolated candidate the run's clock is simulated (its deadline need not be real-time)."""
        relax = getattr(self.candidate, "simulated_clock", None)
        if relax is not None:
            relax()

    def close(self) -> None:
        """Stop an isolated candidate's process (nothing for an in-process one)."""
        close = getattr(self.candidate, "close", None)
        if close is not None:
            close()

    def pop_events(self) -> list[tuple[str, dict[str, Any]]]:
        out, self.events = self.events, []
        return out

    def _error(self, q: Sequence[float], dq: Sequence[float], desired: Desired) -> list[float]:
        e = [*q, *dq]
        pos, vel, _ = desired
        n = self.n
        for j, i in enumerate(self.specified):
            e[i] -= pos[j]
            e[n + i] -= vel[j]
        return e

    def _predicted(self, eme: float, ge: Sequence[float], u: Sequence[float]) -> float:
        v = eme
        h = self._h
        for j, uj in enumerate(u):
            v += 2.0 * uj * ge[j]
            hj = h[j]
            for i, ui in enumerate(u):
                v += uj * hj[i] * ui
        return v

    def update(
        self, q: Sequence[float], dq: Sequence[float], desired: Desired, period_s: float, record: list[float]
    ) -> list[float]:
        e = self._error(q, dq, desired)
        ratio = eme = 0.0
        for i, j, pij, mij in self._tri:
            x = e[i] * e[j]
            ratio += pij * x
            eme += mij * x
        u_f = self.fallback.update(q, dq, desired, period_s, record)
        reason = Reason.OK
        try:
            u_c = self.candidate.update(q, dq, desired, period_s, record)
        except ControllerFault as err:
            u_c = [math.nan] * self.m
            if isinstance(err, PluginDead):
                reason = Reason.DEAD
                self.handback = False  # a dead plugin never comes back in this run
            else:
                reason = Reason.LATE if isinstance(err, PluginLate) else Reason.RAISED
        if self._candidate_notes:
            self.events.extend(self._candidate_notes)
            self._candidate_notes.clear()
        if reason is Reason.OK:
            lim = self.input_limit
            for v in u_c:
                if not math.isfinite(v):
                    reason = Reason.NON_FINITE
                    break
                if v > lim or v < -lim:
                    reason = Reason.OUT_OF_RANGE
            if reason is Reason.OK:
                ge = [_dot(row, e) for row in self._g]
                if self._hold is None:
                    v_c, v_f = self._predicted(eme, ge, u_c), self._predicted(eme, ge, u_f)
                else:  # the error dynamics are linear about the holding input
                    u_eq = [_dot(row, desired[0]) for row in self._hold]
                    v_c = self._predicted(eme, ge, [u - h for u, h in zip(u_c, u_eq, strict=True)])
                    v_f = self._predicted(eme, ge, [u - h for u, h in zip(u_f, u_eq, strict=True)])
                if v_c > self.rho and v_c > v_f:
                    reason = Reason.CERTIFICATE
        mode = self.mode
        if mode is Mode.CANDIDATE:
            if reason is not Reason.OK:
                self._switch(Mode.FALLBACK, reason, ratio, e)
        elif reason is Reason.OK:
            self._calm = self._calm + 1 if ratio <= self.handback_ratio else 0
            if self.handback and self._calm > self.dwell_ticks:
                self._switch(Mode.CANDIDATE, reason, ratio, e)
            else:
                reason = Reason.DWELL
        else:
            self._calm = 0
        self.ticks += 1
        s = self._slots
        record[s[0]] = float(self.mode)
        record[s[1]] = float(reason)
        record[s[2]] = ratio
        for j in range(self.m):
            record[s[3 + j]] = u_c[j]
        if self.mode is Mode.CANDIDATE:
            return u_c
        self.fallback_ticks += 1
        return u_f

    def _switch(self, mode: Mode, reason: Reason, ratio: float, e: Sequence[float]) -> None:
        self.mode = mode
        self._calm = 0
        self.switches += 1
        payload = {
            "t_s": self.t_s,
            "to": mode.name.lower(),
            "reason": reason.label,
            "ratio": ratio,
            "error": [float(v) for v in e],
        }
        if self.first is None and mode is Mode.FALLBACK:
            self.first = {"t_s": self.t_s, "reason": reason.label}
        self.events.append(("supervisor", payload))

    def summary(self) -> dict[str, Any]:
        """The run summary's supervisor figures."""
        first = self.first or {}
        return {
            "supervisor_fallback_share": self.fallback_ticks / self.ticks if self.ticks else 0.0,
            "supervisor_switches": self.switches,
            "supervisor_first_t_s": first.get("t_s"),
            "supervisor_first_reason": first.get("reason"),
            "supervisor_c": self.certificate.c,
        }


def _rows(a: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.atleast_2d(a)]


def _dot(a: Sequence[float], b: Sequence[float]) -> float:
    v = 0.0
    for x, y in zip(a, b, strict=True):
        v += x * y
    return v


class ReplayedCandidate(Controller):
    """The candidate's logged answers, tick by tick (``labd replay --rerun``): what it answered, or that
    it raised, was late or was gone, so the supervisor's decisions recompute bit-exactly without the
    plugin's code (and with another margin or fallback, answer "what if")."""

    def __init__(self, name: str, answers: Sequence[Sequence[float]], reasons: Sequence[float]) -> None:
        self.name = name
        self.answers = [list(map(float, a)) for a in answers]
        self.reasons = [int(r) for r in reasons]
        self.k = 0  # the tick replayed next (the replay sets it)

    def reset(self) -> None:
        self.k = 0

    def update(
        self, q: Sequence[float], dq: Sequence[float], desired: Desired, period_s: float, record: list[float]
    ) -> list[float]:
        reason = self.reasons[self.k]
        if reason == Reason.RAISED:
            raise ControllerFault(f"{self.name}: raised (logged)")
        if reason == Reason.LATE:
            raise PluginLate(f"{self.name}: no answer in time (logged)")
        if reason == Reason.DEAD:
            raise PluginDead(f"{self.name}: its process was gone (logged)")
        return self.answers[self.k]
