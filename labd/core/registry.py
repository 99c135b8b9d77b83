"""Classes by name: the ones labd ships plus third parties' from an entry-point group.

One registry serves the rigs (``rigs.registry``, group ``labd.rigs``) and the backends
(``hw.registry``, group ``labd.backends``). Modules are imported on first use, so a broken plugin or a
missing vendor library fails with a clear error only when its name is asked for (as python-can does
for its interfaces), and listings still show the others.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from importlib.metadata import entry_points
from typing import Any, Generic, TypeVar

from labd.core.errors import ConfigError, LabError

T = TypeVar("T")


def _resolve(target: str) -> Any:
    module_name, _, attr = target.partition(":")
    return getattr(importlib.import_module(module_name), attr)


class Registry(Generic[T]):
    """``what`` classes by name: ``builtins`` (name → "module:Class") and the entry-point ``group``;
    each is checked to be a subclass of ``base`` ("module:Class", imported when first needed)."""

    def __init__(
        self,
        what: str,
        group: str,
        builtins: Mapping[str, str],
        base: str,
        *,
        key: str = "",
        missing: type[LabError] = ConfigError,
    ) -> None:
        self.what, self.group, self.base = what, group, base
        self.builtins = builtins  # the table itself, not a copy: what is added to it later is found too
        self._prefix = f"{key}: " if key else ""  # the config key a wrong name came from
        self._missing = missing

    def _installed(self) -> dict[str, str]:
        return {ep.name: ep.value for ep in entry_points(group=self.group)}

    def names(self) -> list[str]:
        """Every name :meth:`get` accepts."""
        return sorted({**self._installed(), **self.builtins})

    def get(self, name: str) -> type[T]:
        """The class registered under ``name`` (the built-in first)."""
        target = self.builtins.get(name) or self._installed().get(name)
        if target is None:
            raise self._missing(
                f"{self._prefix}unknown {self.what} {name!r}; available: {', '.join(self.names())}"
            )
        try:
            cls = _resolve(target)
        except (ImportError, AttributeError) as err:
            why = f"{self._prefix}{self.what} {name!r} ({target}) cannot be loaded: {err}"
            raise self._missing(why) from err
        base = _resolve(self.base)
        if not (isinstance(cls, type) and issubclass(cls, base)):
            base_name = self.base.replace(":", ".")
            raise ConfigError(f"{self._prefix}{self.what} {name!r} ({target}) is not a {base_name}")
        return cls
