"""On-blocks measurements as arrays, from an MCAP run log or straight from a backend, cut into steps."""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from controllers.config import AntistictionConfig
from hw.base import StatusFlags
from hw.sim_config import SimConfig
from labd.core.errors import ConfigError, FitError, LabError
from rigs.config import RigConfig
from sysid.config import ParamsConfig, SysidConfig

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class _Loop(Protocol):
    @property
    def rate_hz(self) -> float: ...


class RunConfig(Protocol):
    """What the fits read of the config a run ran with (the application's whole config is one)."""

    @property
    def backend(self) -> str: ...
    @property
    def rig(self) -> RigConfig: ...  # rig.plant: A4 and the model's constants; rig.encoders: the scale
    @property
    def sim(self) -> SimConfig: ...  # the simulated amplifier's supply limit
    @property
    def antistiction(self) -> AntistictionConfig: ...  # the breakaway levels a step fit carries over
    @property
    def sysid(self) -> SysidConfig: ...
    @property
    def params(self) -> ParamsConfig: ...  # which parameter sets the run ran with (provenance)
    @property
    def loop(self) -> _Loop: ...

    def to_toml_dict(self) -> dict[str, Any]: ...  # the whole config as data (provenance)


class ConfigReader(Protocol):
    """Validates a run's config as read back from its log (``labd.config.validate_config``)."""

    def __call__(self, raw: Mapping[str, Any], *, where: str = ...) -> RunConfig: ...


#: run kinds whose logs hold on-blocks identification data
STEP_KIND = "sysid_step"
FRICTION_KIND = "friction_ramp"


@dataclass(frozen=True)
class OnBlocksData:
    """One on-blocks run: sample times, cart positions, the volts held after each sample, saturation."""

    t_s: FloatArray  # sample times, s since the run started
    x_m: FloatArray  # cart position from the encoder counts (quantised, as measured)
    volts: FloatArray  # DAQ volts written after sample k, held until sample k+1
    saturated: BoolArray  # the command or the amplifier was clipped at this tick
    counts_per_m: float
    config: RunConfig  # the config the run ran with (A4 comes from its rig.plant)
    run_id: str = ""
    log_path: str = ""
    kind: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return self.log_path or self.run_id or "<direct acquisition>"

    @property
    def a4_n_per_v(self) -> float:
        return self.config.rig.plant.a4_n_per_v

    @cached_property
    def noise_counts(self) -> float:
        """Encoder noise (counts, standard deviation) while the cart rests before the first command."""
        moving = np.flatnonzero(self.volts != 0.0)
        end = int(moving[0]) if len(moving) else len(self.volts)
        if end < 5:
            return 0.0
        return float(np.std(self.x_m[:end]) * self.counts_per_m)

    @classmethod
    def from_ticks(
        cls,
        ticks: np.ndarray,
        config: RunConfig,
        *,
        run_id: str = "",
        log_path: str = "",
        kind: str = "",
        metadata: Mapping[str, Any] | None = None,
    ) -> OnBlocksData:
        """From tick records (:data:`logs.record.TICK_DTYPE` fields t_ns, cart_counts, volts_applied …)."""
        names = ticks.dtype.names or ()
        missing = [n for n in ("t_ns", "cart_counts", "volts_applied") if n not in names]
        if missing:
            raise FitError(
                f"{log_path or run_id}: tick records lack {', '.join(missing)}: not a labd run log"
            )
        if len(ticks) < 3:
            raise FitError(f"{log_path or run_id}: only {len(ticks)} ticks logged: nothing to fit")
        enc = config.rig.encoders
        t_ns = np.asarray(ticks["t_ns"], dtype=np.int64)
        sat = np.zeros(len(ticks), dtype=bool)
        if "saturated" in names:
            sat |= np.asarray(ticks["saturated"]) != 0
        if "status" in names:
            sat |= (np.asarray(ticks["status"], dtype=np.int64) & int(StatusFlags.SATURATED)) != 0
        return cls(
            t_s=(t_ns - t_ns[0]).astype(np.float64) * 1e-9,
            x_m=(np.asarray(ticks["cart_counts"], dtype=np.float64) - enc.cart_zero_counts)
            / enc.cart_counts_per_m,
            volts=np.asarray(ticks["volts_applied"], dtype=np.float64),
            saturated=sat,
            counts_per_m=enc.cart_counts_per_m,
            config=config,
            run_id=run_id,
            log_path=log_path,
            kind=kind,
            metadata=dict(metadata or {}),
        )

    @classmethod
    def from_log(cls, path: str | Path, read_config: ConfigReader) -> OnBlocksData:
        """Read a run's MCAP log (through :func:`logs.reader.open_log`); ``read_config`` validates the
        config the log records (the application's ``validate_config``).
        """
        from logs.reader import open_log

        try:
            log = open_log(path)
            ticks = log.ticks()
            metadata: dict[str, Any] = dict(log.run_metadata)  # run_id, kind, backend … (strings)
            raw_config = log.config
        except LabError as err:
            raise FitError(f"{path}: cannot read the log: {err}") from err
        if not raw_config:
            raise FitError(f"{path}: the log records no config: not a labd run log")
        try:
            config = read_config(raw_config, where=f"{path} (the run's config)")
        except ConfigError as err:
            raise FitError(f"{path}: the run's config cannot be read back: {err}") from err
        return cls.from_ticks(
            ticks,
            config,
            run_id=str(_find(metadata, "run_id") or Path(path).stem),
            log_path=str(path),
            kind=str(_find(metadata, "kind") or ""),
            metadata=metadata,
        )


def _find(meta: Mapping[str, Any], key: str) -> Any:
    """A key at the top of the metadata or one level down (e.g. inside a ``spec`` table)."""
    if key in meta:
        return meta[key]
    for value in meta.values():
        if isinstance(value, Mapping) and key in value:
            return value[key]
    return None


@dataclass(frozen=True)
class StepWindow:
    """One step inside a run: ticks [i_on, i_off) carry the step volts; the rest runs to i_end."""

    number: int  # 1-based, in the order the steps ran
    volts: float  # the volts held during the step (DAQ volts, signed)
    i_on: int
    i_off: int
    i_end: int
    i_start: int  # first tick of the fit window (the end of the rest before the step)
    run_label: str = ""

    @property
    def name(self) -> str:
        where = f" of {self.run_label}" if self.run_label else ""
        return f"step {self.number} ({self.volts:+.3g} V{where})"


def find_steps(data: OnBlocksData, *, pre_s: float = 0.2, first_number: int = 1) -> list[StepWindow]:
    """Cut a step run into its steps: each maximal run of ticks at one constant non-zero voltage.

    Raises FitError when the run is not a step test (wrong kind, a ramp, or no steps at all).
    """
    if data.kind and data.kind != STEP_KIND:
        raise FitError(f"{data.label}: run kind {data.kind!r} is not a step test ({STEP_KIND!r})")
    v = data.volts
    nonzero = v != 0.0
    if not nonzero.any():
        raise FitError(f"{data.label}: the command is 0 V throughout: not a step test")
    edges = np.flatnonzero(np.diff(nonzero.astype(np.int8))) + 1
    bounds = np.concatenate(([0], edges, [len(v)]))
    pulses = [(int(a), int(b)) for a, b in itertools.pairwise(bounds) if nonzero[a]]
    period = float(np.median(np.diff(data.t_s)))
    n_pre = max(2, round(pre_s / period))
    steps: list[StepWindow] = []
    for k, (a, b) in enumerate(pulses):
        held = v[a:b]
        level = float(np.median(held))
        # a step is flat apart from a slew-limited edge; a ramp changes all the way through
        flat = np.abs(held - level) <= 1e-6 * max(1.0, abs(level))
        if flat.mean() < 0.8:
            raise FitError(
                f"{data.label}: the command changes during pulse {k + first_number} "
                f"({held[0]:+.3g} … {held[-1]:+.3g} V): a ramp, not a step test"
            )
        end = pulses[k + 1][0] if k + 1 < len(pulses) else len(v)
        prev_end = pulses[k - 1][1] if k > 0 else 0
        steps.append(
            StepWindow(
                number=k + first_number,
                volts=level,
                i_on=a,
                i_off=b,
                i_end=end,
                i_start=max(prev_end, a - n_pre),
                run_label=data.run_id or data.log_path,
            )
        )
    return steps


@dataclass(frozen=True)
class RampWindow:
    """One triangular ramp 0 → peak → 0 inside a friction run: ticks [i_on, i_off), rest to i_end."""

    number: int
    peak_volts: float
    i_on: int
    i_off: int
    i_end: int
    run_label: str = ""

    @property
    def direction(self) -> str:
        return "forward" if self.peak_volts > 0 else "backward"

    @property
    def name(self) -> str:
        where = f" of {self.run_label}" if self.run_label else ""
        return f"ramp {self.number} ({self.direction}, peak {self.peak_volts:+.3g} V{where})"


def find_ramps(data: OnBlocksData) -> list[RampWindow]:
    """Cut a friction run into its ramps (maximal runs of ticks with non-zero command)."""
    if data.kind and data.kind != FRICTION_KIND:
        raise FitError(f"{data.label}: run kind {data.kind!r} is not a friction test ({FRICTION_KIND!r})")
    v = data.volts
    nonzero = v != 0.0
    if not nonzero.any():
        raise FitError(f"{data.label}: the command is 0 V throughout: not a friction test")
    edges = np.flatnonzero(np.diff(nonzero.astype(np.int8))) + 1
    bounds = np.concatenate(([0], edges, [len(v)]))
    pulses = [(int(a), int(b)) for a, b in itertools.pairwise(bounds) if nonzero[a]]
    ramps: list[RampWindow] = []
    for k, (a, b) in enumerate(pulses):
        held = v[a:b]
        peak = float(held[np.argmax(np.abs(held))])
        if np.ptp(held) < 0.5 * abs(peak):
            raise FitError(
                f"{data.label}: pulse {k + 1} holds {peak:+.3g} V: a step, not a slow ramp (friction test)"
            )
        end = pulses[k + 1][0] if k + 1 < len(pulses) else len(v)
        ramps.append(RampWindow(k + 1, peak, a, b, end, data.run_id or data.log_path))
    return ramps
