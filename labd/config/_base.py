"""Shared pieces of the config schema: a strict base model and a field helper that records units."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class Section(BaseModel):
    """Base of every config block: unknown keys are errors, values are validated on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


def q(default: Any, unit: str, **constraints: Any) -> Any:
    """A config field with its unit (shown in error messages) and pydantic constraints (ge, gt, …)."""
    return Field(default, description=unit, json_schema_extra={"unit": unit}, **constraints)
