"""The CLI against hostile values for every config key: one line on stderr, exit status 2, no traceback.

The cases are generated from the config schema (:class:`labd.config.LabConfig`): every leaf key gets
NaN, ±inf, 1e308, −1, "", and a value of the wrong type (a bool for a number, a string for a bool, a
number for a string, a list for a scalar). ``labd config check`` runs in-process through
:func:`labd.cli.main`; it validates the config and builds the controllers as a run would. A value it
accepts must also be one the schema accepts: the key's JSON Schema (exported from the config models)
checked by an independent validator (jsonschema-rs) on the value as TOML reads it (tomllib), with
the project's one rule the export cannot carry — every number finite. A handful of cases go through a
real ``labd`` subprocess and through ``labd run``, where the reported tracebacks came from.
"""

from __future__ import annotations

import functools
import math
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from typing import Any, get_args, get_origin

import jsonschema_rs
import pytest
from pydantic import BaseModel

from labd.cli import main
from labd.config import LabConfig
from rigs.registry import rig_class

pytestmark = pytest.mark.slow


#: the blocks the rig model owns (validated by its own models): the default rig's, the lab cart
RIG_SECTIONS = rig_class("lab-cart").config_sections()


def _leaves(model: type[BaseModel], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for name, field in model.model_fields.items():
        key = f"{prefix}{field.alias or name}"
        annotation = field.annotation
        if key in RIG_SECTIONS:
            annotation = RIG_SECTIONS[key]
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            yield from _leaves(annotation, key + ".")
        elif key != "rig.sensors":  # the lab cart has no such block (its sensors are rig.encoders)
            yield key, annotation


def _kind(annotation: Any) -> str:
    """number | bool | text | list | other, from a field's annotation (Optional stripped)."""
    args = [a for a in get_args(annotation) if a is not type(None)]
    if get_origin(annotation) is not None and len(args) == 1 and get_origin(annotation) is not list:
        annotation = args[0]
    if annotation is bool:
        return "bool"
    if annotation in (int, float):
        return "number"
    if annotation is str or get_origin(annotation) is type(None):
        return "text"
    origin = get_origin(annotation)
    if origin is list or any(get_origin(a) is list for a in args):
        return "list"
    return "other"


#: hostile values by the kind of key (wrong types included: a bool for a number, a string for a bool …)
HOSTILE: dict[str, list[str]] = {
    "number": ["nan", "inf", "-inf", "1e308", "-1", '""', "true", "[1.0]"],
    "bool": ['""', '"yes"', "1", "[true]"],
    "text": ["1", "true", "[1.0]", '""', "nan"],
    "list": ["nan", "[nan]", "[inf]", "[1e308]", "[-1.0]", '""', "true", "[]"],
    "other": ["nan", "inf", '""', "true", "[1.0]"],
}
LEAVES = list(_leaves(LabConfig))
CASES = [(key, value) for key, annotation in LEAVES for value in HOSTILE[_kind(annotation)]]


def _resolve(root: dict[str, Any], node: dict[str, Any]) -> dict[str, Any]:
    """A model's schema behind ``$ref`` and an optional section's ``anyOf: [model, null]``."""
    while "properties" not in node:
        if "$ref" in node:
            node = root["$defs"][node["$ref"].rsplit("/", 1)[1]]
        else:
            models = [n for n in node.get("anyOf", []) if n.get("type") != "null"]
            assert len(models) == 1, node
            node = models[0]
    return node


@functools.cache
def _leaf_validator(key: str) -> Any:
    """The key's own JSON Schema (from its section's model, the rig's for its blocks), compiled."""
    section = next((s for s in RIG_SECTIONS if key.startswith(f"{s}.")), None)
    model = RIG_SECTIONS[section] if section else LabConfig
    root = model.model_json_schema()
    node = root
    for part in key.removeprefix(f"{section}.").split(".") if section else key.split("."):
        node = _resolve(root, node)["properties"][part]
    return jsonschema_rs.validator_for({**node, "$defs": root.get("$defs", {})})


def _finite(value: Any) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, list):
        return all(_finite(v) for v in value)
    return True


def _schema_accepts(key: str, text: str) -> bool:
    value = tomllib.loads(f"value = {text}")["value"]
    return _finite(value) and bool(_leaf_validator(key).is_valid(value))


def test_the_oracle_judges_values_as_the_schema_declares() -> None:
    assert _schema_accepts("loop.ring_seconds", "4.0") and not _schema_accepts("loop.ring_seconds", "1e308")
    assert not _schema_accepts("loop.rate_hz", "nan") and not _schema_accepts("loop.rate_hz", "true")
    assert _schema_accepts("sim.on_blocks", "true") and not _schema_accepts("sim.on_blocks", '"yes"')
    assert not _schema_accepts("sim.encoders.seed", "-1") and _schema_accepts("sim.encoders.seed", "3")
    assert not _schema_accepts("rig.plant.a4_n_per_v", "inf")
    assert _schema_accepts("rig.plant.a4_n_per_v", "1.5")


def test_the_schema_walk_covers_every_section() -> None:
    keys = {k for k, _ in LEAVES}
    assert len(keys) > 120
    kinds = {_kind(a) for _, a in LEAVES}
    assert {"number", "bool", "text", "list"} <= kinds, kinds
    for key in (
        "loop.ring_seconds",
        "sim.encoders.seed",
        "rig.plant.a4_n_per_v",
        "controller.dla.kdf",
        "controller.dla.lambda",
        "observer.poles",
        "trajectory.amplitude_m",
        "api.max_body_bytes",
        "can.ids.sample",
        "sysid.step.volts",
        "safety.max_volts",
        "controller.runaway_factor",
    ):
        assert key in keys, key


@pytest.mark.parametrize(("key", "value"), CASES, ids=[f"{k}={v}" for k, v in CASES])
def test_config_check_answers_one_line_never_a_traceback(
    key: str, value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    status = main(["config", "check", "--set", f"{key}={value}"])
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    if status == 0:
        # accepted: then it is a value the schema itself accepts (and the controllers could be built)
        assert _schema_accepts(key, value), (key, value, out)
        assert err == ""
        return
    assert status == 2, (status, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("labd: error: "), err
    assert "unexpected" not in lines[0], lines[0]  # a named failure, not the last-resort catch-all
    if not _schema_accepts(key, value):
        assert key.split(".")[-1] in lines[0], lines[0]  # validation names the key


@pytest.mark.parametrize(
    ("key", "value", "words"),
    [
        ("loop.ring_seconds", "1e308", "not <= 60"),
        ("sim.encoders.seed", "-1", "not >= 0"),
        ("rig.plant.a4_n_per_v", "inf", "finite"),
        ("safety.max_volts", "inf", "finite"),
        ("loop.duration_s", "inf", "finite"),
        ("observer.poles", "[-inf, -1.0, -2.0, -3.0]", "finite"),
        ("controller.dla.kdf", "[[nan, 1.0], [1.0, 2.0]]", "finite"),
        ("controller.dla.lambda", "[nan, 1.0]", "finite"),
        ("trajectory.amplitude_m", "nan", "finite"),
        ("sim.initial.cart_position_m", "nan", "finite"),
        ("controller.runaway_factor", "1e308", "not <= 100"),
        ("loop.duration_s", "true", "valid number"),
        ("sim.on_blocks", '"yes"', "valid boolean"),
    ],
)
def test_the_reported_values_are_refused_with_key_value_and_unit(
    key: str, value: str, words: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["config", "check", "--set", f"{key}={value}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"{key}" in err and words in err, err
    assert "(" in err and err.endswith(")"), err  # the unit or range in brackets


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "trajectory", "--duration", "1e308", "--fast"],
        ["run", "trajectory", "--duration", "nan", "--fast"],
        ["run", "trajectory", "--set", "rig.plant.a4_n_per_v=inf", "--duration", "0.1", "--fast"],
        ["run", "trajectory", "--set", "loop.ring_seconds=1e308", "--duration", "0.1", "--fast"],
        ["run", "trajectory", "--duration", "abc"],
    ],
    ids=["duration-1e308", "duration-nan", "a4-inf", "ring-1e308", "duration-not-a-number"],
)
def test_run_refuses_in_one_line_in_a_real_process(argv: list[str]) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "labd.cli", *argv], capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("labd: error: "), proc.stderr
    assert "Traceback" not in proc.stderr
