"""Controller kinds by name: the one list of the laws labd ships and the plugins installed beside it.

The config (``controller.kind``), the API, the dashboard, the CLI and the studies all ask here. Plugins
are found through the ``labd.controllers`` entry-point group and imported lazily, so a broken plugin
fails with a clear error only when it is asked for, and ``labd controllers`` still lists the others.
A local user's file (``labd run trajectory --controller path/law.py:ClassName``) is loaded only by
:func:`load_file`, which only the command line calls; an installed-only check (:func:`check_installed`)
guards everything a network client can name.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import re
import sys
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path

from controllers.laws import LAWS
from controllers.plugin import ControllerPlugin
from labd.core.errors import ConfigError

ENTRY_POINT_GROUP = "labd.controllers"

#: the laws labd ships (:data:`controllers.laws.LAWS`, built by :func:`labd.assembly.build_law`): name → line
BUILTIN_CONTROLLERS: dict[str, str] = {name: kind.title for name, kind in LAWS.items()}

#: what an installed plugin's name may look like (never a path or a module string)
NAME_PATTERN = re.compile(r"^[a-z][a-z0-9_-]{0,47}$")

# spec ("path/law.py:Class") → class, for files the command line loaded in this process
_FILES: dict[str, type[ControllerPlugin]] = {}


@dataclass(frozen=True)
class ControllerEntry:
    """One selectable controller kind: its name, where it comes from, and what it is."""

    name: str
    origin: str  # "built-in", "plugin module:attr (distribution)", "file path:Class"
    title: str
    builtin: bool


def _entry_points() -> dict[str, tuple[str, str]]:
    """name → (module:attr, distribution) of every installed plugin (scanned once per import path: a
    plugin installed while a daemon runs is found when it restarts)."""
    return _scan(tuple(sys.path))


@functools.lru_cache(maxsize=8)
def _scan(path: tuple[str, ...]) -> dict[str, tuple[str, str]]:
    out: dict[str, tuple[str, str]] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        dist = ep.dist.name if ep.dist is not None else "?"
        out.setdefault(ep.name, (ep.value, dist))
    return out


def installed_names() -> list[str]:
    """Every kind a config, a request or a study may name: the built-ins and the installed plugins."""
    return [*BUILTIN_CONTROLLERS, *sorted(n for n in _entry_points() if n not in BUILTIN_CONTROLLERS)]


def is_builtin(kind: str) -> bool:
    return kind in BUILTIN_CONTROLLERS


def is_file_spec(kind: str) -> bool:
    """A ``path/law.py:ClassName`` a local user gave on the command line."""
    return ".py:" in kind


def entries() -> list[ControllerEntry]:
    """Every kind with its origin, for ``labd controllers`` and the API (plugins are imported here)."""
    out = [ControllerEntry(n, "built-in", t, True) for n, t in BUILTIN_CONTROLLERS.items()]
    for name, (target, dist) in sorted(_entry_points().items()):
        if name in BUILTIN_CONTROLLERS:
            continue
        try:
            title = plugin_class(name).title
        except ConfigError as err:
            title = f"cannot be loaded: {err}"
        out.append(ControllerEntry(name, f"plugin {target} ({dist})", title, False))
    for spec, cls in _FILES.items():
        out.append(ControllerEntry(spec, f"file {spec}", cls.title, False))
    return out


def check_kind(kind: str, field: str = "controller.kind") -> None:
    """Refuse a kind that is neither installed nor a file this process's command line loaded."""
    if kind in BUILTIN_CONTROLLERS or kind in _FILES or kind in _entry_points():
        return
    if is_file_spec(kind):
        raise ConfigError(
            f"{field}: {kind!r} is a file; only `labd run trajectory --controller FILE.py:CLASS` on the "
            "command line loads one (elsewhere name an installed plugin: `labd controllers`)"
        )
    raise ConfigError(f"{field}: unknown controller {kind!r}; available: {', '.join(installed_names())}")


def check_installed(kind: str, field: str = "controller") -> None:
    """What a network client names: a built-in or an installed plugin, by name only, never code."""
    if not isinstance(kind, str) or not NAME_PATTERN.match(kind):
        raise ConfigError(
            f"{field}: {str(kind)[:60]!r} is not a controller name (installed plugins only, by name: "
            f"{', '.join(installed_names())})"
        )
    if kind not in BUILTIN_CONTROLLERS and kind not in _entry_points():
        raise ConfigError(f"{field}: unknown controller {kind!r}; available: {', '.join(installed_names())}")


def plugin_class(kind: str) -> type[ControllerPlugin]:
    """The plugin class registered under ``kind`` (an entry point, or a file loaded by the command line)."""
    if kind in _FILES:
        return _FILES[kind]
    found = _entry_points().get(kind)
    if found is None:
        check_kind(kind)
        raise ConfigError(f"controller.kind: {kind!r} is a built-in law, not a plugin")
    target = found[0]
    module_name, _, attr = target.partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), attr)
    except Exception as err:  # a broken plugin's import may raise anything: it stays one line
        raise ConfigError(f"controller.kind: plugin {kind!r} ({target}) cannot be loaded: {err}") from err
    cls = _checked(cls, kind, target)
    if cls.name != kind:
        raise ConfigError(
            f"controller.kind: plugin {kind!r} ({target}) calls itself {cls.name!r}: the entry point's name "
            "and the class's name must agree (its parameters live under [controller.<name>])"
        )
    return cls


def load_file(spec: str) -> str:
    """Import ``path/law.py:ClassName`` (the command line only) and register it; returns the kind to use."""
    path_text, sep, attr = spec.rpartition(":")
    path = Path(path_text)
    if not sep or path.suffix != ".py" or not attr.isidentifier():
        raise ConfigError(f"--controller {spec!r}: expected path/to/law.py:ClassName")
    if not path.is_file():
        raise ConfigError(f"--controller {spec!r}: {path} is not a file")
    key = f"{path.resolve()}:{attr}"
    if key in _FILES:
        return key
    module_name = f"labd_controller_file_{len(_FILES)}_{path.stem}"
    try:
        loader_spec = importlib.util.spec_from_file_location(module_name, path)
        assert loader_spec is not None and loader_spec.loader is not None
        module = importlib.util.module_from_spec(loader_spec)
        sys.modules[module_name] = module
        loader_spec.loader.exec_module(module)
        cls = getattr(module, attr)
    except Exception as err:  # the user's file may raise anything on import: one line
        sys.modules.pop(module_name, None)
        raise ConfigError(f"--controller {spec!r}: cannot be loaded: {type(err).__name__}: {err}") from err
    _FILES[key] = _checked(cls, spec, str(path))
    return key


def loaded_files() -> list[str]:
    """The file specs loaded in this process (a real-time run hands them to its rig process)."""
    return list(_FILES)


def _checked(cls: object, kind: str, where: str) -> type[ControllerPlugin]:
    if not (isinstance(cls, type) and issubclass(cls, ControllerPlugin)):
        raise ConfigError(f"controller.kind: {kind!r} ({where}) is not a controllers.plugin.ControllerPlugin")
    if not NAME_PATTERN.match(cls.name or ""):
        raise ConfigError(
            f"controller.kind: {kind!r} ({where}) needs a class attribute name of lowercase letters, digits, "
            f"'-' or '_' (got {cls.name!r})"
        )
    return cls
