"""What a control law or an observer needs of a rig's physics: (2.1) as a protocol.

A rig's model (rigs/) implements :class:`MechanicalModel`; the laws and observers here take any such
model, never a particular rig's.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@runtime_checkable
class MechanicalModel(Protocol):
    """An n-DOF, m-input mechanical system in the form of (2.1): M q̈ + C q̇ + C_D q̇ + G = B u."""

    n: int
    m: int

    def mass_matrix(self, q: FloatArray) -> FloatArray: ...
    def coriolis_matrix(self, q: FloatArray, dq: FloatArray) -> FloatArray: ...
    def damping_matrix(self) -> FloatArray: ...
    def gravity_vector(self, q: FloatArray) -> FloatArray: ...
    def input_matrix(self) -> FloatArray: ...
