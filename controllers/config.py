"""Controller, observer, anti-stiction and trajectory blocks (owned by ``controllers/``)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import ConfigDict, Field, model_validator

from labd.core.section import LARGE, MAX_RUN_S, Section, q

# list entries carry their own bounds (finite, and far from overflow in the law's arithmetic)
KdfEntry = Annotated[float, Field(ge=-1e6, le=1e6)]
LambdaEntry = Annotated[float, Field(ge=-1e4, le=1e4)]
PoleEntry = Annotated[float, Field(ge=-1e5, le=1e5)]
GainEntry = Annotated[float, Field(ge=-LARGE, le=LARGE)]
WeightEntry = Annotated[float, Field(ge=0, le=LARGE)]
TableEntry = Annotated[float, Field(ge=-MAX_RUN_S, le=MAX_RUN_S)]  # t_s or x_m of a trajectory table

#: rows a trajectory table may have (a 60 s run at 1 kHz is 60 000 ticks; a table is far coarser)
MAX_TABLE_ROWS = 100_000


class DlaParams(Section):
    """Direct Lyapunov Approach tracking law constants (Table 5.2 / appendix)."""

    source: str = q("thesis Table 5.2 and appendix", "text")
    kdf: list[list[KdfEntry]] = q([[40.0, -50.0], [-50.0, 75.0]], "K_Df, symmetric positive definite")
    gamma: float = q(0.5, "1/s: K̄_D = γM (2.25); the appendix calls it alpha", ge=0, le=1e4)
    alpha1: float = q(1.0, "α₁ of (2.23)", ge=0, le=1e4)
    lambda_: list[LambdaEntry] = Field(
        [0.85, 1.7],
        alias="lambda",
        description="1/s: diagonal of Λ (2.3)",
        json_schema_extra={"unit": "1/s"},
    )
    beta: float = q(-100.0, "1/s: β of (2.19), negative", lt=0, ge=-1e6)
    coriolis: Literal["physical", "appendix"] = q(
        "physical", "'physical' (5.26) or 'appendix' (extra C[1,1] = m_p l² θ̇/3, docs/thesis.md)"
    )
    integrator: Literal["euler", "rk4"] = q(
        "euler", "controller-state integrator: 'euler' as the thesis, 'rk4' with the state held per tick"
    )
    variant: Literal["robust", "thesis"] = q(
        "robust",
        "'robust': K_D − K_Df scaled radially into a box plus a det guard (docs/controllers.md);"
        " 'thesis': (2.20) as printed",
    )
    kd_box_ratio: float = q(
        0.1, "fraction of |K_Df| each entry of K_D may deviate (robust variant)", gt=0, le=10
    )
    kd_min_det_ratio: float = q(0.5, "det(K_D) kept ≥ this × det(K_Df) (robust variant guard)", gt=0, lt=1)
    kd_fault_ratio: float = q(
        1.0,
        "fault when an entry of K_D deviates from K_Df by more than this × |K_Df| (thesis variant)",
        gt=0,
        le=100,
    )
    singularity_margin: float = q(
        0.05, "fault when the (2.19) pivot's cancellation ratio falls below this (0…1)", gt=0, lt=1
    )
    bound_theta: float = q(0.9993, "θ of Lemma 2.1 (2.43), Table 3.2", gt=0, le=1)
    integral_gain_per_s: float = q(
        0.0, "1/s: k_I of the integral action on the specified axes (0: off; docs/tuning.md)", ge=0, le=1e3
    )
    integral_clamp_m: float = q(
        0.01,
        "m (rad on an angular axis): the most the integral may shift the reference, |k_I·z_I|",
        gt=0,
        le=10,
    )
    integral_rest_fraction: float = q(
        1.0,
        "z_I integrates at this fraction of k_I while the reference stands still (rate and acceleration"
        " 0): slower at rest, it does not hunt on stiction and the encoders' counts (0…1; docs/tuning.md)",
        ge=0,
        le=1,
    )
    constants: str = q(
        "",
        "a named set of these constants (`labd tune-linear`; 'thesis': Table 5.2) that replaces"
        " lambda, kdf, gamma, alpha1, beta and the integral keys; '' keeps the ones written here",
        max_length=200,
    )
    constants_applied: str = q("", "text: the set applied (filled in by labd)", max_length=400)

    model_config = Section.model_config | {"populate_by_name": True}

    @model_validator(mode="after")
    def _matrices_positive_definite(self) -> DlaParams:
        import numpy as np  # the check needs eigenvalues for any n

        k = self.kdf
        n = len(k)
        if n == 0 or any(len(row) != n for row in k):
            raise ValueError(f"kdf must be a square matrix, got {k}")
        for i in range(n):
            for j in range(i + 1, n):
                if k[i][j] != k[j][i]:
                    raise ValueError(
                        f"kdf must be symmetric: kdf[{i}][{j}] = {k[i][j]} ≠ kdf[{j}][{i}] = {k[j][i]}"
                    )
        eig = np.linalg.eigvalsh(np.asarray(k, dtype=float)) if np.all(np.isfinite(k)) else [np.nan]
        if not float(np.min(eig)) > 0:
            raise ValueError(f"kdf {k} is not positive definite (smallest eigenvalue {float(np.min(eig)):g})")
        if len(self.lambda_) != n or not min(self.lambda_) > 0:
            raise ValueError(
                f"lambda {self.lambda_} must be {n} positive numbers, one per axis (Λ positive definite, 1/s)"
            )
        return self


class LinearParams(Section):
    """The appendix's linear state feedback, volts per unit of state."""

    gains: list[GainEntry] = q(
        [10.5502, 15.7776, -100.3822, -31.3320], "V per (m, m/s, rad, rad/s) of (x, ẋ, θ, θ̇)"
    )


class LqrParams(Section):
    """LQR designed on the model linearised about upright; state order (x, θ, ẋ, θ̇)."""

    q_diag: list[WeightEntry] = q([2500.0, 100.0, 0.0, 0.0], "weights on (x, θ, ẋ, θ̇)")
    r: float = q(1.0, "weight on volts²", gt=0, le=LARGE)


class ControllerConfig(Section):
    """Which law runs, and the constants of each; a plugin's parameters are a table of its own
    (``[controller.<name>]``), validated by the plugin's model (``labd.config``)."""

    model_config = ConfigDict(extra="allow")

    kind: str = q(
        "dla",
        "control law: a built-in (dla, linear, lqr, feedforward where the rig has it) or an installed "
        "plugin's name (`labd controllers`)",
        min_length=1,
        max_length=400,
    )
    runaway_factor: float = q(
        2.0,
        "fault when |law command| exceeds this × safety.max_volts for runaway_s (runaway detection)",
        gt=1,
        le=100,
    )
    runaway_s: float = q(0.02, "seconds the law command may stay beyond the runaway limit", ge=0, le=10)
    dla: DlaParams = DlaParams()
    linear: LinearParams = LinearParams()
    lqr: LqrParams = LqrParams()


NoiseEntry = Annotated[float, Field(gt=0, le=LARGE)]
ScheduleEntry = Annotated[float, Field(ge=-1e4, le=1e4)]
RateEntry = Annotated[float, Field(ge=-1e4, le=1e4, allow_inf_nan=False)]


class ScheduledObserverParams(Section):
    """A Luenberger gain rescheduled on one axis (controllers/observer_scheduled.py)."""

    axis: str | None = q(None, "the axis it is scheduled on (default: the rig's first unactuated axis)")
    grid: list[ScheduleEntry] | None = q(
        None, "axis units: increasing design points (default: 9 across the axis's position limit)"
    )
    mid_count: bool = q(False, "bool: measure from the middle of the count (a reading is its last edge)")


class ExtendedObserverParams(Section):
    """An extended Kalman filter on the rig's nonlinear model (controllers/observer_extended.py)."""

    process_noise: list[NoiseEntry] | None = q(
        None, "per axis: acceleration noise density, axis units/s² per √Hz (default 1 each)"
    )
    measurement_noise: list[NoiseEntry] | None = q(
        None, "per sensor: standard deviation, axis units (default: one count / √12, the quantisation)"
    )
    substeps: int = q(1, "RK4 steps of the prediction per tick", ge=1, le=100)
    mid_count: bool = q(True, "bool: measure from the middle of the count (a reading is its last edge)")
    compiled: bool = q(
        True, "bool: the compiled tick where the rig has model kernels (false: the readable numpy one)"
    )


class KalmanObserverParams(Section):
    """The disturbance-estimating observer (``observer.kind = "disturbance-kalman"``, docs/observers.md).

    Process noise in the input's own units (V on the lab cart, N on the ideal cart, N·m elsewhere),
    the same for every input channel; the measurement noise is the sensors' quantisation.
    """

    source: str = q(
        "chosen in simulation (docs/observers.md): friction reversals and model error on the lab cart",
        "text",
    )
    input_noise: float = q(
        0.05, "input units·√s: white noise entering with the input (model error)", gt=0, le=LARGE
    )
    acceleration_noise: float = q(
        0.03,
        "axis units/s²·√s (m or rad): white noise on each unactuated axis's acceleration (model error)",
        gt=0,
        le=LARGE,
    )
    disturbance_walk: float = q(
        2.0, "input units/√s: random-walk intensity of the lumped input disturbance", gt=0, le=LARGE
    )
    compensate: bool = q(True, "bool: subtract the estimate from the command (false: estimate and log only)")
    max_compensation: float = q(
        2.0, "input units: the subtracted estimate is clamped to ± this", gt=0, le=LARGE
    )


class ObserverConfig(Section):
    """The state observer: Luenberger on the model linearised about the operating point, the
    disturbance-estimating Kalman filter (docs/observers.md), or one of the observers for a rig that
    moves far from one operating point (docs/rigs.md)."""

    kind: Literal["luenberger", "disturbance-kalman", "scheduled", "extended"] = q(
        "luenberger",
        "luenberger (linearised once), disturbance-kalman (a bias state per input, steady-state Kalman "
        "gain), scheduled (gain on a grid of one axis), extended (EKF)",
    )
    kalman: KalmanObserverParams = KalmanObserverParams()
    poles: list[PoleEntry] = q([-10.0, -11.0, -12.0, -13.0], "1/s, continuous-time, all < 0")
    scheduled: ScheduledObserverParams = ScheduledObserverParams()
    extended: ExtendedObserverParams = ExtendedObserverParams()
    use_estimated_positions: bool = q(
        False, "bool: feed the law the observer's x̂, θ̂ instead of the measured x, θ"
    )
    initial_rates: list[RateEntry] | None = q(
        None,
        "per axis, m/s or rad/s: the rates the observer starts from (default: the trajectory's at t = 0, "
        "and the law's initial desired rate on the axes it does not specify)",
    )

    @model_validator(mode="after")
    def _poles_stable(self) -> ObserverConfig:
        bad = [p for p in self.poles if not p < 0]
        if bad:
            raise ValueError(f"observer poles {bad} are not stable: every pole must be < 0 (1/s)")
        if len(set(self.poles)) != len(self.poles):
            raise ValueError(f"observer poles {self.poles} must be distinct")
        return self


class AntistictionConfig(Section):
    """Friction feed-forward keyed on the observer's velocity estimate (docs/thesis.md)."""

    source: str = q("assumed (docs/thesis.md) until a friction test runs", "text")
    enabled: bool = q(True, "bool")
    coulomb_pos_n: float = q(2.5, "newtons", ge=0, le=1e4)
    coulomb_neg_n: float = q(3.0, "newtons", ge=0, le=1e4)
    static_pos_n: float = q(4.0, "newtons", ge=0, le=1e4)
    static_neg_n: float = q(4.5, "newtons", ge=0, le=1e4)
    stribeck_velocity_mps: float = q(0.01, "m/s", gt=0, le=10)
    deadband_mps: float = q(
        0.0005, "m/s: no feed-forward while |v̂| ≤ this (0.5 mm/s; 3 mm/s hunted twice as far)", ge=0, le=10
    )
    standstill_knee_v: float = q(
        0.0,
        "input units: within the dead band the feed-forward is the breakaway force in the direction of"
        " the command, scaled by |command|/this up to all of it (0: none at standstill; docs/tuning.md)",
        ge=0,
        le=1e3,
    )


class TrajectoryConfig(Section):
    """The desired cart trajectory."""

    kind: str = q("cosine", "trajectory shape: one the rig takes (`labd rigs show NAME`)", max_length=64)
    amplitude_m: float = q(0.2, "m: a of x_d = a(1 - cos ωt)", ge=-10, le=10)
    omega_radps: float = q(0.25, "rad/s: ω of x_d = a(1 - cos ωt)", gt=0, le=1000)
    offset_m: float = q(
        0.0, "m added to a cosine path (the ball's r_d = a(1 - cos ωt) + offset, (3.4))", ge=-10, le=10
    )
    radius_m: float = q(
        10.0, "m: r of a figure-eight path x_d = r sin ωt, y_d = r sin ωt cos ωt (4.6)–(4.7)", gt=0, le=1000
    )
    start_m: float = q(0.0, "m (smooth_step, min_jerk)", ge=-10, le=10)
    target_m: float = q(0.1, "m (smooth_step, min_jerk)", ge=-10, le=10)
    move_s: float = q(2.0, "s (smooth_step, min_jerk)", gt=0, le=MAX_RUN_S)
    delay_s: float = q(0.0, "s before a move starts", ge=0, le=MAX_RUN_S)
    csv_path: str | None = q(
        None, "path of a CSV with columns t_s,x_m (csv; a local file, never settable over the API)"
    )
    points: list[list[TableEntry]] | None = q(
        None, f"rows of (t_s, x_m) for kind 'csv' given as data (at most {MAX_TABLE_ROWS}; before csv_path)"
    )

    @model_validator(mode="after")
    def _table_rows(self) -> TrajectoryConfig:
        rows = self.points
        if rows is None:
            return self
        if self.kind != "csv":  # else the table would be dropped without a word
            raise ValueError(
                f"points given with kind = {self.kind[:60]!r}: a table (trajectory.points) is followed "
                "only with kind = 'csv'"
            )
        if not 2 <= len(rows) <= MAX_TABLE_ROWS:
            raise ValueError(
                f"trajectory.points needs 2 … {MAX_TABLE_ROWS} rows of (t_s, x_m), got {len(rows)}"
            )
        for i, row in enumerate(rows):
            if len(row) != 2:
                raise ValueError(f"trajectory.points row {i}: needs two numbers (t_s, x_m), got {len(row)}")
            if i and not row[0] > rows[i - 1][0]:
                raise ValueError(f"trajectory.points row {i}: t_s = {row[0]:g} s does not increase")
        return self


class SupervisorConfig(Section):
    """The runtime-assurance supervisor between a controller and the safety layer (controllers/simplex.py):
    a verified fallback, a certificate {eᵀPe ≤ c} it recovers from, and a decision every tick."""

    enabled: Literal["auto"] | bool = q(
        "auto", "auto (on for every plugin controller, off for the built-ins), true or false"
    )
    fallback: Literal["lqr", "dla"] = q(
        "lqr",
        "the fallback law: the LQR of [controller.lqr] on the rig's linearisation (dla: refused, no "
        "certificate for it yet)",
    )
    margin: float = q(
        0.5,
        "fraction the state and input limits are shrunk by before the certificate's level c is computed "
        "(model error, friction; 0.5: the set lies within half of every limit)",
        ge=0,
        lt=1,
    )
    rho: float = q(
        0.8, "accept a command when the predicted eᵀPe stays ≤ rho·c (the margin for model error)", gt=0, le=1
    )
    handback: bool = q(
        True, "bool: hand control back to the candidate after a dwell (false: never in that run)"
    )
    handback_ratio: float = q(
        0.3, "hand back once eᵀPe/c stayed ≤ this for dwell_s (hysteresis below rho)", gt=0, le=1
    )
    dwell_s: float = q(0.5, "s the state must stay well inside before the hand-back", ge=0, le=MAX_RUN_S)
    isolation: Literal["process", "none"] = q(
        "process",
        "a plugin runs in a process of its own, answered through shared memory within the deadline "
        "(none: in the loop's process, for speed; the built-ins always run there)",
    )
    deadline_fraction: float = q(
        0.4,
        "fraction of the tick period an isolated plugin has to answer (a missed answer: fallback)",
        gt=0,
        le=0.8,
    )
    spin_us: float = q(
        50.0,
        "µs an isolated plugin's process watches for the next request on either side of when it is due "
        "in a real-time run, instead of waiting to be woken (a faster answer for a share of a CPU: about "
        "spin_us × rate_hz / 1e6; 0: it always waits to be woken)",
        ge=0,
        le=10_000,
    )
    memory_limit_mb: float = q(
        256.0,
        "MB of address space an isolated plugin may add once built (RLIMIT_AS on its process); at the "
        "limit its process ends and the fallback drives for the rest of the run",
        gt=0,
        le=65536,
    )

    @model_validator(mode="after")
    def _hysteresis(self) -> SupervisorConfig:
        if not self.handback_ratio < self.rho:
            raise ValueError(
                f"supervisor.handback_ratio {self.handback_ratio:g} must be below "
                f"supervisor.rho {self.rho:g} (hysteresis)"
            )
        return self
