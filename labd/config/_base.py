"""The config schema's shared pieces, re-exported from :mod:`labd.section` (where lower layers take them)."""

from __future__ import annotations

from labd.section import LARGE, MAX_RUN_S, Section, q

__all__ = ["LARGE", "MAX_RUN_S", "Section", "q"]
