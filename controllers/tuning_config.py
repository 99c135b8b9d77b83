"""``[tune_linear]``: the constraints and search box of ``labd tune-linear`` (controllers.linear_tuning)."""

from __future__ import annotations

from labd.core.errors import ConfigError
from labd.core.section import Section, q


class TuneLinearConfig(Section):
    """``[tune_linear]``: the constraints and the search box of ``labd tune-linear`` (docs/tuning.md)."""

    min_damping: float = q(0.6, "ζ every linearised pole must have (0…1)", ge=0, lt=1)
    max_gains: list[float] = q(
        [400.0, 400.0, 80.0, 80.0],
        "|∂u/∂(q, q̇)| bounds, input units per state unit, positions then rates"
        " (the cart: V/m, V/rad, V/(m/s), V/(rad/s))",
    )
    min_pivot_ratio: float = q(
        0.05,
        "the (2.19) pivot ratio K_Df must keep at the operating point (0…1; the thesis's: 0.38; the law"
        " faults below controller.dla.singularity_margin): how far from the singularity the law starts",
        ge=0,
        lt=1,
    )
    lambda_range_per_s: list[float] = q([0.2, 20.0], "1/s: the search box of each Λ entry (low, high)")
    gamma_range_per_s: list[float] = q([0.0, 20.0], "1/s: the search box of γ (low, high)")
    alpha1_range: list[float] = q([0.0, 50.0], "the search box of α₁ (low, high)")
    integral_range_per_s: list[float] = q(
        [], "1/s: the search box of k_I (low, high); empty: k_I stays the config's (0: off)"
    )
    kdf_factor: float = q(
        10.0, "K_Df's Cholesky entries are searched within this factor of the starting set's", gt=1, le=1e4
    )
    iterations: int = q(60, "differential-evolution generations", ge=1, le=10_000)
    population: int = q(12, "differential-evolution population per searched value", ge=4, le=1000)
    seed: int = q(1, "integer seed of the search (0 … 2³² − 1)", ge=0, le=2**32 - 1)

    def check(self, n_states: int) -> None:
        problems = []
        if len(self.max_gains) != n_states or not all(g > 0 for g in self.max_gains):
            problems.append(
                f"tune_linear.max_gains: {self.max_gains} needs {n_states} positive bounds (one per state)"
            )
        keys = ["lambda_range_per_s", "gamma_range_per_s", "alpha1_range"]
        keys += ["integral_range_per_s"] if self.integral_range_per_s else []
        for key in keys:
            lo_hi = getattr(self, key)
            floor = 1e-9 if key in ("lambda_range_per_s", "integral_range_per_s") else 0.0
            if len(lo_hi) != 2 or not floor <= lo_hi[0] < lo_hi[1]:
                problems.append(f"tune_linear.{key}: {lo_hi} must be (low, high) with {floor:g} ≤ low < high")
        if problems:
            raise ConfigError("; ".join(problems))
