"""What a study varies: config keys, their values (grids, zipped lists, seeded random draws) and the
``--set`` overrides that one point of the space becomes.

Keys are the config's dotted keys (``controller.dla.gamma``). A list-valued key may name one element,
``controller.dla.lambda[1]`` or ``controller.dla.kdf[0][1]``; the other elements keep the base config's
values. Every key is checked against the config schema before a trial starts.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from labd.config.elements import lookup, set_element, split_key
from labd.core.errors import ConfigError

#: the distribution names a random draw or a search dimension may use
DISTRIBUTIONS = ("uniform", "log_uniform", "int", "choice", "scale")


class Strict(BaseModel):
    """Spec blocks: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class Distribution(Strict):
    """One random dimension; exactly one field is set.

    ``scale = [lo, hi]`` multiplies the base config's value (a number, a list such as the observer poles,
    or the K_Df matrix) by a factor drawn log-uniformly from [lo, hi]: the shape is kept.
    """

    uniform: tuple[float, float] | None = None
    log_uniform: tuple[float, float] | None = None
    int: tuple[int, int] | None = None
    choice: list[Any] | None = None
    scale: tuple[float, float] | None = None

    @model_validator(mode="after")
    def _one(self) -> Distribution:
        set_ = [n for n in DISTRIBUTIONS if getattr(self, n) is not None]
        if len(set_) != 1:
            raise ValueError(
                f"give exactly one of {', '.join(DISTRIBUTIONS)} (got {', '.join(set_) or 'none'})"
            )
        kind = set_[0]
        if kind == "choice":
            if not self.choice:
                raise ValueError("choice: empty list: nothing to choose from")
            return self
        lo, hi = getattr(self, kind)
        if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
            raise ValueError(f"{kind}: [{lo}, {hi}] is not a range with low < high")
        if kind in ("log_uniform", "scale") and lo <= 0:
            raise ValueError(f"{kind}: [{lo}, {hi}] must be > 0 (drawn on a log scale)")
        return self

    @property
    def kind(self) -> str:
        return next(n for n in DISTRIBUTIONS if getattr(self, n) is not None)

    def draw(self, rng: np.random.Generator) -> Any:
        """One value (for ``scale``: the factor)."""
        kind = self.kind
        if kind == "choice":
            assert self.choice is not None
            return self.choice[int(rng.integers(len(self.choice)))]
        lo, hi = getattr(self, kind)
        if kind == "uniform":
            return float(rng.uniform(lo, hi))
        if kind == "int":
            return int(rng.integers(lo, hi + 1))
        return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


class RandomBlock(Strict):
    """``samples`` seeded draws of every key in ``draw`` (one point per sample)."""

    samples: int = Field(ge=1)
    seed: int = 0
    draw: dict[str, Distribution] = Field(default_factory=dict)


class Space(Strict):
    """Points of a study: the product of the grid, the zipped lists and the random draws.

    ``fixed`` keys hold for every point. ``grid`` keys are crossed with each other; ``zip`` keys vary
    together (the i-th point takes the i-th value of each); ``random`` adds ``samples`` draws.
    """

    fixed: dict[str, Any] = Field(default_factory=dict)
    grid: dict[str, list[Any]] = Field(default_factory=dict)
    zip: dict[str, list[Any]] = Field(default_factory=dict)
    random: RandomBlock | None = None

    @model_validator(mode="after")
    def _lists(self) -> Space:
        for block in ("grid", "zip"):
            for key, values in getattr(self, block).items():
                if not values:
                    raise ValueError(f"{block}.{key}: empty list: nothing to vary")
        lengths = {len(v) for v in self.zip.values()}
        if len(lengths) > 1:
            raise ValueError(f"zip: lists of different lengths ({', '.join(map(str, sorted(lengths)))})")
        if self.random is not None and not self.random.draw:
            raise ValueError("random.draw: no keys to draw")
        return self

    @property
    def varied(self) -> list[str]:
        """The varied keys, in the order of their columns."""
        keys = [*self.grid, *self.zip]
        if self.random is not None:
            keys += list(self.random.draw)
        return keys

    def all_keys(self) -> list[str]:
        return [*self.fixed, *self.varied]

    def points(self) -> list[dict[str, Any]]:
        """Every point as {key: value} of the varied keys (random ``scale`` keys carry the factor)."""
        grid_axes = [[(k, v) for v in vals] for k, vals in self.grid.items()]
        grid_pts = [dict(c) for c in itertools.product(*grid_axes)] if grid_axes else [{}]
        n_zip = len(next(iter(self.zip.values()))) if self.zip else 0
        zip_pts = [{k: v[i] for k, v in self.zip.items()} for i in range(n_zip)] or [{}]
        rand_pts: list[dict[str, Any]] = [{}]
        if self.random is not None:
            rng = np.random.default_rng(self.random.seed)
            rand_pts = [
                {k: d.draw(rng) for k, d in self.random.draw.items()} for _ in range(self.random.samples)
            ]
        return [{**g, **z, **r} for g in grid_pts for z in zip_pts for r in rand_pts]

    def scale_keys(self) -> set[str]:
        if self.random is None:
            return set()
        return {k for k, d in self.random.draw.items() if d.kind == "scale"}


def flatten(raw: Mapping[str, Any], *, leaf: Any = None, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` → ``{"a.b": 1}`` (TOML lets a study write keys quoted or as tables).

    ``leaf(value)`` says whether a mapping is a value (a distribution) rather than a deeper table.
    """
    out: dict[str, Any] = {}
    for k, v in raw.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping) and not (leaf is not None and leaf(v)):
            out.update(flatten(v, leaf=leaf, prefix=key))
        else:
            out[key] = v
    return out


def is_distribution(v: Mapping[str, Any]) -> bool:
    return bool(v) and all(k in DISTRIBUTIONS for k in v)


# --- keys against the config schema ------------------------------------------------------------------


def check_key(key: str, where: str, rig: str = "lab-cart") -> None:
    """Raise a one-line ConfigError unless ``key`` names a value of the config schema (the blocks the
    rig owns, ``rig.plant``, ``sim.encoders`` …, by the rig's own models)."""
    from labd.config import LabConfig
    from rigs.registry import rig_class

    owned = rig_class(rig).config_sections()
    base, index = split_key(key)
    model: Any = LabConfig
    parts = base.split(".")
    for i, part in enumerate(parts):
        if ".".join(parts[:i]) in owned:
            model = owned[".".join(parts[:i])]
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            raise ConfigError(f"{where}: {key}: {'.'.join(parts[:i])} is a value, not a section")
        field = model.model_fields.get(part)
        if field is None:
            field = next((f for f in model.model_fields.values() if f.alias == part), None)
        if field is None or part.endswith("_applied"):
            known = ", ".join(sorted(f.alias or n for n, f in model.model_fields.items()))
            at = ".".join(parts[:i]) or "the top level"
            raise ConfigError(f"{where}: {key}: no such key in the config ({at} has: {known})")
        model = field.annotation
    if isinstance(model, type) and issubclass(model, BaseModel):
        raise ConfigError(f"{where}: {key}: is a section, not a value")
    if index and "list" not in str(model):
        raise ConfigError(f"{where}: {key}: {base} is not a list, it takes no [index]")


# --- a point of the space as overrides --------------------------------------------------------------


def toml_value(v: Any) -> str:
    """A value as TOML text for a ``section.key=value`` override."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"{v!r} is not a finite number")
    if isinstance(v, (int, float, str, list)):
        return json.dumps(v)
    if hasattr(v, "item"):
        return toml_value(v.item())
    raise ConfigError(f"{v!r} cannot be written as a config value")


def overrides_for(
    values: Mapping[str, Any],
    base: Mapping[str, Any],
    scale_keys: set[str] = frozenset(),  # type: ignore[assignment]
) -> tuple[list[str], dict[str, Any]]:
    """The ``--set`` items for one point, and the values as applied (scaled / element-set lists whole).

    ``base`` is the base config as plain data (:meth:`LabConfig.to_toml_dict`): elements of a list and
    ``scale`` factors start from it.
    """
    whole: dict[str, Any] = {}
    for key, value in values.items():
        name, index = split_key(key)
        if key in scale_keys:
            value = _scaled(lookup(base, name, key) if name not in whole else whole[name], float(value))
        if index:
            current = whole[name] if name in whole else lookup(base, name, key)
            whole[name] = set_element(current, index, value, key)
        else:
            whole[name] = value
    return [f"{k}={toml_value(v)}" for k, v in whole.items()], whole


def _scaled(value: Any, factor: float) -> Any:
    if isinstance(value, list):
        return [_scaled(v, factor) for v in value]
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value) * factor
    raise ConfigError(f"scale: {value!r} is not a number or a list of numbers")


def column_value(v: Any) -> Any:
    """A value as one cell of the results table (lists as JSON text)."""
    return json.dumps(v) if isinstance(v, list) else v


ObjectiveAggregate = Literal["mean", "max"]
