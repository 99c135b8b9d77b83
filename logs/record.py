"""The tick record: one row per loop tick, the contract between the loop, the controllers and the log.

Field order is fixed; :data:`TICK_DTYPE` is the numpy layout of the shared-memory hand-off ring and
of bulk reads. Fields a controller does not have are 0. Units are in the names (``_m``, ``_rad``,
``_mps``, ``_ns`` …); ``kd*``, ``s*``, ``u*``, ``f*`` and ``bound_*`` are the DLA quantities of thesis
Chapter 2 ((2.4), (2.20), (2.22), (2.35), Lemma 2.1) in SI units.
"""

from __future__ import annotations

import numpy as np

#: (name, numpy type) in record order
TICK_FIELDS: tuple[tuple[str, str], ...] = (
    # --- filled by the loop: the sample -----------------------------------------------------------
    ("t_ns", "i8"),  # tick time on the backend's clock, ns since the run started
    ("seq", "i8"),  # sample sequence number
    ("cart_counts", "i8"),
    ("pendulum_counts", "i8"),
    ("status", "i8"),  # hw.base.StatusFlags of the sample
    # --- filled by controllers.pipeline.ControlPipeline (CONTROL_FIELDS) --------------------------
    ("x_m", "f8"),  # measured cart position
    ("theta_rad", "f8"),  # measured pendulum angle from upright
    ("x_hat_m", "f8"),  # observer estimates
    ("dx_hat_mps", "f8"),
    ("theta_hat_rad", "f8"),
    ("dtheta_hat_radps", "f8"),
    ("x_d_m", "f8"),  # desired trajectory
    ("dx_d_mps", "f8"),
    ("ddx_d_mps2", "f8"),
    ("theta_d_rad", "f8"),  # the law's desired pendulum trajectory (integrated from (2.2))
    ("dtheta_d_radps", "f8"),
    ("ddtheta_d_radps2", "f8"),
    ("kd11", "f8"),  # K_D (2.20)
    ("kd12", "f8"),
    ("kd22", "f8"),
    ("s1", "f8"),  # sliding vector s (2.4)
    ("s2", "f8"),
    ("u1", "f8"),  # (2.35)
    ("u2", "f8"),  # (5.32)
    ("f1", "f8"),  # F_1 = F_1m s (2.17)
    ("f2", "f8"),  # F_2 = F_2m s (2.22)
    ("s_norm", "f8"),  # ‖s‖
    ("bound_c1", "f8"),  # Lemma 2.1: λ_min(K_D)
    ("bound_c2", "f8"),  # ‖K_D‖ (= c4)
    ("bound_c3", "f8"),  # λ_min(K_v)
    ("bound_delta", "f8"),  # δ = ‖M⁻¹[u1; u2]‖
    ("bound_b", "f8"),  # ultimate bound B (2.53)
    ("volts_law", "f8"),  # the control law's command
    ("volts_antistiction", "f8"),  # friction feed-forward
    ("volts_cmd", "f8"),  # law + feed-forward, before the safety clamp
    # --- filled by the loop: safety and timing ---------------------------------------------------
    ("volts_applied", "f8"),  # after clamp and slew limit: what was written
    ("saturated", "i8"),  # 1 when the clamp or slew limit changed the command
    ("fault", "i8"),  # labd fault code, 0 = none
    ("lateness_ns", "i8"),  # wake-up time minus deadline
    ("read_ns", "i8"),
    ("observe_ns", "i8"),
    ("control_ns", "i8"),
    ("write_ns", "i8"),
    ("log_ns", "i8"),  # hand-off of the previous tick's record
)

TICK_FIELD_NAMES: tuple[str, ...] = tuple(name for name, _ in TICK_FIELDS)
TICK_DTYPE = np.dtype(list(TICK_FIELDS))

#: the contiguous slice of fields a ControlPipeline fills, in order
CONTROL_FIELDS: tuple[str, ...] = TICK_FIELD_NAMES[
    TICK_FIELD_NAMES.index("x_m") : TICK_FIELD_NAMES.index("volts_cmd") + 1
]
CONTROL_SLICE = slice(TICK_FIELD_NAMES.index("x_m"), TICK_FIELD_NAMES.index("volts_cmd") + 1)
