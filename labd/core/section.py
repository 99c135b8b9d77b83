"""Shared pieces of the config schema: a strict base model and a field helper that records units.

A neutral module: every package declares its own config sections on this base without importing the
application (:mod:`labd.config` composes them into the whole configuration).
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class Section(BaseModel):
    """Base of every config block: unknown keys are errors, values are validated on assignment.

    Strict and finite: a bool is not a number, a string is not a bool or a number, and NaN or ±inf is
    never a physical value (a NaN gain or limit would silently switch a check off).
    """

    model_config = ConfigDict(
        extra="forbid", validate_assignment=True, frozen=False, strict=True, allow_inf_nan=False
    )


def q(default: Any, unit: str, **constraints: Any) -> Any:
    """A config field with its unit (shown in error messages) and pydantic constraints (ge, gt, …)."""
    return Field(default, description=unit, json_schema_extra={"unit": unit}, **constraints)


#: ±this bounds quantities that have no natural limit but must stay far from overflow (gains, weights)
LARGE = 1e9

#: the longest run a config may ask for (s): a week
MAX_RUN_S = 7 * 24 * 3600.0
