"""The config format: shipped configs load, errors name the key, the value and the unit."""

from __future__ import annotations

from pathlib import Path

import pytest

from labd.config import LabConfig, apply_override, config_dir, load_config, validate_config
from labd.core.errors import ConfigError


def test_shipped_configs_load_with_their_sources() -> None:
    lab = load_config()
    assert lab.name == "lab-cart"
    assert lab.rig.plant.a4_n_per_v == pytest.approx(4.9695)
    assert lab.controller.dla.constants_applied == "dla-v001"  # the tuned set (docs/tuning.md)
    thesis = load_config(overrides=["controller.dla.constants=thesis"]).controller.dla
    assert thesis.kdf == [[40.0, -50.0], [-50.0, 75.0]]
    assert thesis.lambda_ == [0.85, 1.7]
    assert "appendix" in lab.rig.plant.source
    ch3 = load_config(config_dir() / "chapter3-cart.toml")
    assert ch3.rig.plant.input == "force"
    assert ch3.rig.plant.pendulum_inertia_kgm2 == pytest.approx(0.245)
    assert ch3.sim.initial.pendulum_rate_radps == 15.0
    for cfg in (lab, ch3):
        for block in (cfg.rig.plant, cfg.sim.plant, cfg.sim.friction, cfg.controller.dla, cfg.antistiction):
            assert block.source.strip(), f"{type(block).__name__} of {cfg.name} says where it comes from"


def test_bad_value_names_key_value_and_unit() -> None:
    with pytest.raises(ConfigError) as err:
        load_config(overrides=["sim.friction.static_pos_n=-1.0"])
    assert "sim.friction.static_pos_n: -1.0 is not >= 0 (newtons" in str(err.value)


def test_unknown_key_is_an_error_and_named() -> None:
    with pytest.raises(ConfigError, match=r"sim\.friction\.bogus: unknown key"):
        load_config(overrides=["sim.friction.bogus=1"])
    with pytest.raises(ConfigError, match=r"nosuchsection: unknown key"):
        validate_config({"nosuchsection": {}})


def test_wrong_type_is_named() -> None:
    with pytest.raises(ConfigError, match=r"loop\.rate_hz: 'fast'"):
        load_config(overrides=["loop.rate_hz=fast"])


def test_cross_field_rule_names_both_values() -> None:
    with pytest.raises(ConfigError, match=r"static_pos_n 2\.0 is below coulomb_pos_n 2\.5"):
        load_config(overrides=["sim.friction.static_pos_n=2.0"])


def test_overrides_parse_toml_values_and_bare_words() -> None:
    cfg = load_config(
        overrides=[
            "loop.rate_hz=5000",
            "controller.kind=lqr",
            "sim.friction.enabled=false",
            "observer.poles=[-30, -32, -34, -36]",
            "controller.dla.lambda=[1.0, 2.0]",
        ]
    )
    assert cfg.loop.rate_hz == 5000.0
    assert cfg.controller.kind == "lqr"
    assert cfg.sim.friction.enabled is False
    assert cfg.observer.poles == [-30.0, -32.0, -34.0, -36.0]
    assert cfg.controller.dla.lambda_ == [1.0, 2.0]


@pytest.mark.parametrize("item", ["novalue", "=3", "a..b=1", ".a=1"])
def test_malformed_override_is_refused(item: str) -> None:
    with pytest.raises(ConfigError, match=r"section\.key=value"):
        apply_override({}, item)


def test_override_into_a_value_is_refused() -> None:
    with pytest.raises(ConfigError, match="is a value, not a section"):
        load_config(overrides=["backend.x=1"])


def test_missing_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[rig\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_round_trip_through_plain_data() -> None:
    cfg = load_config(overrides=["loop.rate_hz=1000"])
    again = validate_config(cfg.to_toml_dict())
    assert again == cfg
    assert isinstance(again, LabConfig)


def test_cli_reports_config_errors_without_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    from labd.cli import main

    assert main(["config", "check", "--set", "sim.daq.dac_bits=0"]) == 2
    err = capsys.readouterr().err
    assert "sim.daq.dac_bits: 0 is not >= 1 (bits)" in err
    assert "Traceback" not in err
