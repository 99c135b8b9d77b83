"""Parameter sets: versioned TOML with provenance, applied to the controller's or the simulator's config,
made current with ``labd params use``, and recorded in every run's log."""

from __future__ import annotations

import contextlib
import io
import json
import tomllib
from pathlib import Path

import pytest

from labd.cli import main
from labd.config import load_config
from labd.core.errors import ConfigError
from labd.runkinds.sysid import plan_test, run_test
from labd.runs import RunSpec, VoltageProfile, resolve_run
from logs.reader import open_log
from sysid.design import StepTestDesign
from sysid.paramsets import dumps_toml, list_sets, use_set, write_set


def cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def make_set(directory: Path, *, name: str | None = None, a2: float = 2.41, kind: str = "drive") -> Path:
    return write_set(
        directory,
        kind=kind,
        name=name,
        method="test fixture",
        plant={"a2_kg": a2, "a3_ns_per_m": 7.25, "a4_n_per_v": 4.9695},
        friction={"coulomb_pos_n": 2.1, "coulomb_neg_n": 2.6, "static_pos_n": 3.5, "static_neg_n": 4.0},
        fit={"intervals": {"a2_kg": [a2 - 0.01, a2 + 0.01]}, "residual_rms_m": 1e-4},
        provenance={"runs": ["r1"], "logs": ["runs/r1.mcap"], "config": load_config().to_toml_dict()},
    )


def test_the_toml_writer_round_trips_through_tomllib() -> None:
    doc = {
        "set": {"name": "x", "n": 3, "ok": True, "q": 'a "quoted"\nline'},
        "plant": {"a2_kg": 2.5, "tiny": 1e-9},
        "fit": {"intervals": {"a2_kg": [2.4, 2.6]}, "steps": [{"step": 1, "volts": -1.0}]},
        "provenance": {"config": load_config().to_toml_dict()},
    }
    assert tomllib.loads(dumps_toml(doc)) == doc


def test_sets_are_versioned_and_never_overwritten(tmp_path: Path) -> None:
    first = make_set(tmp_path)
    second = make_set(tmp_path, kind="friction")
    assert (first.name, second.name) == ("drive-v001.toml", "friction-v002.toml")
    with pytest.raises(ConfigError, match="never overwritten"):
        make_set(tmp_path, name="drive-v001")
    assert [s.name for s in list_sets(tmp_path)] == ["drive-v001", "friction-v002"]


def test_a_set_configures_the_controller_and_explicit_overrides_win(tmp_path: Path) -> None:
    make_set(tmp_path)
    base = [f'params.dir="{tmp_path}"', "params.rig=drive-v001"]
    cfg = load_config(None, base)
    assert cfg.rig.plant.a2_kg == 2.41 and cfg.rig.plant.a3_ns_per_m == 7.25
    assert cfg.antistiction.coulomb_neg_n == 2.6 and cfg.antistiction.static_pos_n == 3.5
    assert cfg.params.rig_applied == "drive-v001" and "drive-v001" in cfg.rig.plant.source
    assert cfg.sim.plant.a2_kg == 2.8188  # the simulator keeps its own true plant
    mine = load_config(None, [*base, "rig.plant.a2_kg=3.0"])
    assert mine.rig.plant.a2_kg == 3.0 and mine.rig.plant.a3_ns_per_m == 7.25
    # a run's own config is re-resolved from the config: the set is not applied twice over the override
    run = resolve_run(
        mine, RunSpec(kind="sysid_step", profile=VoltageProfile(((1.0, 1.0, 1.0),)), on_blocks=True)
    )
    assert run.config.rig.plant.a2_kg == 3.0 and run.config.params.rig_applied == "drive-v001"


def test_a_set_configures_the_simulator(tmp_path: Path) -> None:
    make_set(tmp_path)
    cfg = load_config(None, [f'params.dir="{tmp_path}"', "params.rig=", "params.sim=drive-v001"])
    assert cfg.sim.plant.a2_kg == 2.41 and cfg.sim.friction.static_neg_n == 4.0
    assert cfg.rig.plant.a2_kg == 2.8188 and cfg.params.sim_applied == "drive-v001"


def test_unknown_or_broken_sets_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"parameter set 'nope'.*does not exist.*labd params list"):
        load_config(None, [f'params.dir="{tmp_path}"', "params.rig=nope"])
    (tmp_path / "bad.toml").write_text("[set\n")
    with pytest.raises(ConfigError, match=r"bad\.toml is not valid TOML"):
        load_config(None, [f'params.dir="{tmp_path}"', "params.rig=bad"])
    with pytest.raises(ConfigError, match="does not exist"):
        use_set(tmp_path, "nope")


def test_params_use_list_show(tmp_path: Path) -> None:
    make_set(tmp_path)
    make_set(tmp_path, a2=2.6)
    pdir = ["--set", f'params.dir="{tmp_path}"']
    code, out, err = cli(["params", "use", "drive-v002", *pdir])
    assert code == 0, err
    cfg = load_config(None, [f'params.dir="{tmp_path}"'])  # params.rig = "current" by default
    assert cfg.rig.plant.a2_kg == 2.6 and cfg.params.rig_applied == "drive-v002"
    code, out, _ = cli(["params", "list", "--json", *pdir])
    listed = json.loads(out)
    assert [(s["name"], s["current"]) for s in listed] == [("drive-v001", False), ("drive-v002", True)]
    code, out, _ = cli(["params", "show", "drive-v001", *pdir])
    assert code == 0 and tomllib.loads(out)["plant"]["a2_kg"] == 2.41
    code, out, _ = cli(["params", "list", *pdir])
    assert code == 0 and "drive-v002" in out
    assert cli(["params", "use", "none", *pdir])[0] == 0
    plain = load_config(None, [f'params.dir="{tmp_path}"'])
    assert plain.params.rig_applied == "none" and plain.rig.plant.a2_kg == 2.8188
    # a process keeps what it resolved at its start: configs derived from it do not follow `use`
    use_set(tmp_path, "drive-v001")
    assert load_config(base=plain.to_toml_dict()).rig.plant.a2_kg == 2.8188
    assert load_config(base=plain.to_toml_dict(), overrides=["params.rig=current"]).rig.plant.a2_kg == 2.41


def test_a_runs_log_records_the_set_it_ran_with(tmp_path: Path) -> None:
    make_set(tmp_path / "params")
    use_set(tmp_path / "params", "drive-v001")
    cfg = load_config(None, [f'params.dir="{tmp_path / "params"}"', f'log.dir="{tmp_path / "runs"}"'])
    plan = plan_test(cfg, StepTestDesign((2.0,), "forward", duration_each_s=0.5, rest_s=0.5, lead_in_s=0.2))
    result = run_test(cfg, plan)
    assert result.log_path is not None
    log = open_log(result.log_path)
    assert log.config["params"]["rig_applied"] == "drive-v001"
    assert log.config["rig"]["plant"]["a2_kg"] == 2.41
    assert log.params is not None and "drive-v001" in log.params["source"]
