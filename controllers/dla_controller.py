"""The generic DLA law (:class:`controllers.dla.DlaLaw`) behind the controller interface, for any rig.

:meth:`DlaController.update` takes one step of the law and writes what it computed into the control
record in the rig's layout: the desired history of every axis (the specified ones from the trajectory,
the others from the law), K_D's upper triangle (2.20), s (2.4), u₁ (2.35), u₂, F₁, F₂ (2.22) in
generalised-force units, ‖s‖ and the Lemma 2.1 bound (2.53). The cart runs its closed-form
specialisation instead (``rigs.cart.dla``), which tests hold equal to this one. A compiled law
(a rig with model kernels) hands back that stretch of the record as one block, written in one slice.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from controllers.base import DLA_RECORD, ControlLayout, Controller, Desired
from controllers.dla import DlaLaw


class DlaController(Controller):
    """One rig's DLA law with its record layout."""

    name = "dla"
    record = DLA_RECORD

    def __init__(self, law: DlaLaw, layout: ControlLayout) -> None:
        self.law = law
        self.layout = layout
        self.last_residual = 0.0  # of the minimum-norm (2.19) solve, where m ≥ 2

    def reset(self) -> None:
        self.law.reset()
        self.last_residual = 0.0

    def update(
        self, q: Sequence[float], dq: Sequence[float], desired: Desired, period_s: float, record: list[float]
    ) -> list[float]:
        pos, vel, acc = desired
        law = self.law
        if law.compiled:
            command, block, self.last_residual = law.compiled_tick_values(q, dq, pos, vel, acc, period_s)
            start = self.layout.desired[0]
            record[start : start + len(block)] = block.tolist()
            return command.tolist()
        st = self.law.step(
            np.asarray(q, dtype=float),
            np.asarray(dq, dtype=float),
            np.asarray(pos, dtype=float),
            np.asarray(vel, dtype=float),
            np.asarray(acc, dtype=float),
            period_s,
        )
        lay, b, n = self.layout, self.law.b, self.layout.n
        qd, dqd, ddqd = st.q_d.tolist(), st.dq_d.tolist(), st.ddq_d.tolist()
        for i in range(n):
            record[lay.desired[i]] = qd[i]
            record[lay.desired_rate[i]] = dqd[i]
            record[lay.desired_acceleration[i]] = ddqd[i]
        kd = st.kd
        k = 0
        for i in range(n):
            for j in range(i, n):
                record[lay.kd[k]] = float(kd[i, j])
                k += 1
        s = st.s.tolist()
        for i in range(n):
            record[lay.s[i]] = s[i]
        # the record holds generalised forces (SI), as the cart's always has: b × the law's input units
        for slots, values in ((lay.u1, st.u1), (lay.u2, st.u2), (lay.f1, st.f1), (lay.f2, st.f2)):
            for slot, v in zip(slots, values.tolist(), strict=True):
                record[slot] = v * b
        i_s, i_c1, i_c2, i_c3, i_delta, i_b = lay.bound
        record[i_s] = math.sqrt(sum(v * v for v in s))
        record[i_c1], record[i_c2], record[i_c3] = st.c1, st.c2, st.c3
        record[i_delta], record[i_b] = st.delta, st.bound
        self.last_residual = float(st.residual)
        return [float(v) for v in st.command]
