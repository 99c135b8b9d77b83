"""Keys that name one element of a list value: ``controller.dla.lambda[1]``, ``controller.dla.kdf[0][1]``.

A study varies such keys and names its ``results.csv`` columns after them; ``--set`` takes them too, so
a trial can be re-run by hand with the names its table gives. The other elements keep their values.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from typing import Any

from labd.core.errors import ConfigError

_INDEX_RE = re.compile(r"\[(\d+)\]")
KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*(\[\d+\])*$")


def split_key(key: str) -> tuple[str, tuple[int, ...]]:
    """``controller.dla.kdf[0][1]`` → (``controller.dla.kdf``, (0, 1))."""
    if not KEY_RE.match(key):
        raise ConfigError(f"{key[:60]!r} is not a config key (section.key, optionally with [index])")
    base = key.split("[", 1)[0]
    return base, tuple(int(i) for i in _INDEX_RE.findall(key))


def lookup(data: Mapping[str, Any], name: str, key: str) -> Any:
    """A deep copy of the value at dotted ``name`` of plain config data (ConfigError naming ``key``)."""
    node: Any = data
    for part in name.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise ConfigError(f"{key}: the base config has no value for {name} to start from")
        node = node[part]
    return json.loads(json.dumps(node))


def set_element(current: Any, index: Sequence[int], value: Any, key: str) -> Any:
    """``current`` (a nested list) with the element at ``index`` replaced by ``value``."""
    node = current
    if not isinstance(node, list):
        raise ConfigError(f"{key}: {key.split('[', 1)[0]} is not a list, it takes no [index]")
    for depth, i in enumerate(index):
        if not isinstance(node, list) or i >= len(node):
            n = len(node) if isinstance(node, list) else 0
            raise ConfigError(f"{key}: index {i} is out of range (the list at depth {depth} has {n})")
        if depth == len(index) - 1:
            node[i] = value
        else:
            node = node[i]
    return current


def is_element_item(item: str) -> bool:
    """Whether a ``key=value`` override names a list element (``key[i]=value``)."""
    return "[" in item.partition("=")[0]


def whole_items(items: Sequence[str], data: Mapping[str, Any], parse: Any) -> list[str]:
    """``key[i]=value`` overrides as ``key=[…whole list…]`` ones, starting from the config ``data``
    (plain, defaults filled in); ``parse`` reads a value's TOML text."""
    whole: dict[str, Any] = {}
    for item in items:
        key, _, text = item.partition("=")
        name, index = split_key(key.strip())
        current = whole[name] if name in whole else lookup(data, name, key.strip())
        whole[name] = set_element(current, index, parse(text), key.strip())
    return [f"{name}={json.dumps(value)}" for name, value in whole.items()]
