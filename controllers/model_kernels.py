"""A rig's model (2.1) as compiled functions: what the compiled law, observer and simulator call per tick.

A rig that can write its M, C, G, q̈ and u₂ in nopython numba (plain float arrays in and out, constants in
one parameter array) returns a :class:`ModelKernels` from ``RigModel.model_kernels()``; the generic
kernel templates (:mod:`controllers.dla_kernel`) are bound to these functions by
:func:`controllers.kernel_build.bind`, so one law's source serves every rig. Each function must be a
module-level ``@njit(cache=True)`` function (the generated copy imports it by module and name). A rig
without them runs the readable reference implementation (the numpy methods), which the kernels are
tested equal to.

Signatures (``p`` the parameter array, every other argument a float64 array of the axes' length):

- ``mass(q, p) -> (n, n)``, ``coriolis(q, dq, p) -> (n, n)``, ``gravity(q, p) -> (n,)``;
- ``accelerations(q, dq, force, p) -> (n,)``: q̈ of (2.1) under generalised forces ``force``;
- ``auxiliary_rates(q, dq, p) -> (k,)``: the rig's auxiliary states' rates (k may be 0);
- ``u2(q, dq, q_d, dq_d, ddq_d, lam, gamma, p) -> (n − m,)``: the rig's u₂ (generalised-force units).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from controllers.model import FloatArray


@dataclass(frozen=True)
class ModelKernels:
    """The compiled functions of one rig's model and its parameter array (see the module docstring)."""

    params: FloatArray
    damping: FloatArray  # C_D, constant
    mass: Any
    coriolis: Any
    gravity: Any
    accelerations: Any
    auxiliary_rates: Any
    u2: Any


@njit(cache=True)
def no_auxiliary_rates(q: FloatArray, dq: FloatArray, p: FloatArray) -> FloatArray:
    """A rig without auxiliary states."""
    return np.zeros(0)


#: the methods a rig's kernels stand for: a subclass that overrides one of them without overriding
#: ``model_kernels`` too runs the reference path (its kernels would compute its parent's model)
MODEL_METHODS = ("mass_matrix", "coriolis_matrix", "damping_matrix", "gravity_vector", "accelerations", "u2")


def _owner(cls: type, name: str) -> type | None:
    return next((c for c in cls.__mro__ if name in c.__dict__), None)


def own_hook(rig: Any, hook: str, methods: tuple[str, ...]) -> Any:
    """``rig.<hook>()`` where the class that defines ``hook`` also defines (or inherits) each of
    ``methods`` it stands for, else None: a subclass that overrides one of them runs the reference."""
    cls = type(rig)
    owner = _owner(cls, hook)
    if owner is None:
        return None
    for name in methods:
        defined = _owner(cls, name)
        if defined is not None and not issubclass(owner, defined):
            return None
    return getattr(rig, hook)()


def kernels_for(rig: Any, methods: tuple[str, ...] = MODEL_METHODS) -> ModelKernels | None:
    """``rig.model_kernels()`` where it has them and they are its own model's, else None."""
    kernels: ModelKernels | None = own_hook(rig, "model_kernels", methods)
    return kernels
