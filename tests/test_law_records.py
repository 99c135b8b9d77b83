"""Each law declares the record fields it writes; a run's log holds exactly those (read back by the
mcap library, not labd); a log of the previous version, whose every law wrote the DLA's fields, still
reruns bit-exactly; and the controller kinds are one registry."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from controllers import registry
from controllers.base import DLA_RECORD, GAIN_TERMS, ControlLayout, group_size
from controllers.laws import LAWS
from labd.assembly import RECORD_LAW, build_pipeline, schema_for
from labd.cli import main as labd_main
from labd.config import config_dir, load_config
from labd.core.errors import ConfigError
from labd.replay import rerun
from logs.reader import open_log
from rigs.cart import LabCartRig
from rigs.cart.config import PlantParams

DATA = Path(__file__).parent / "data"
#: an LQR run written by the version before laws declared their fields: its record has the DLA's
#: fields, all 0 (1 s at 400 Hz on the lab cart, its design recorded)
OLD_LQR_LOG = DATA / "lab-cart-lqr-ecb7059.mcap"
DLA_NAMES = ("kd11", "kd12", "kd22", "s1", "s2", "u1", "u2", "f1", "f2", "s_norm")
DLA_BLOCK = [*DLA_NAMES, "bound_c1", "bound_c2", "bound_c3", "bound_delta", "bound_b"]
TERMS = ("volts_term_x", "volts_term_theta", "volts_term_dx", "volts_term_dtheta")
# a plugin written outside labd (loaded from a file by the command line, as a user would)
PLUGIN = """
from controllers.plugin import ControllerPlugin


class Hold(ControllerPlugin):
    name = "hold"
    title = "a PD on the cart, no pendulum feedback"

    def command(self, t_s, q, dq, desired):
        return [-8.0 * (q[0] - desired[0][0]) - 2.0 * dq[0]]
"""


def _run(out: Path, controller: str, *extra: str) -> dict:
    buf = io.StringIO()
    argv = ["run", "trajectory", "--fast", "--duration", "0.5", "--rate", "400", "--controller", controller]
    with contextlib.redirect_stdout(buf):
        code = labd_main([*argv, "--out", str(out), "--json", *extra])
    assert code == 0, buf.getvalue()
    summary: dict = json.loads(buf.getvalue().strip().splitlines()[-1])
    return summary


def _mcap_fields(path: Path) -> tuple[list[str], list]:
    """The /tick message fields, in order, and the messages, as the mcap library decodes them."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        msgs = [m for _, _, _, m in reader.iter_decoded_messages(topics=["/tick"])]
    return [fd.name for fd in msgs[0].DESCRIPTOR.fields], msgs


def _law_block(names: list[str]) -> list[str]:
    """What lies between the desired history and the per-input law field: the law's declared fields."""
    start = max(i for i, n in enumerate(names) if n.startswith("dd") and "_d_" in n) + 1
    return names[start : names.index("volts_law")]


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("laws")
    plugin = tmp / "hold_law.py"
    plugin.write_text(PLUGIN)
    out = {}
    for kind in ("dla", "lqr", "linear"):
        out[kind] = tmp / f"{kind}.mcap"
        _run(out[kind], kind)
    out["plugin"] = tmp / "plugin.mcap"
    _run(
        out["plugin"],
        f"{plugin}:Hold",
        "--set",
        "supervisor.enabled=false",
        "--set",
        "supervisor.isolation='none'",
    )
    return out


@pytest.mark.parametrize(
    ("kind", "declared"),
    [
        ("dla", DLA_BLOCK),  # the thesis's: K_D (2.20), s (2.4), u₁ (2.35), u₂, F₁, F₂ (2.22), ‖s‖, bound
        ("lqr", list(TERMS)),
        ("linear", list(TERMS)),
        ("plugin", []),
    ],
)
def test_a_laws_declared_fields_are_exactly_its_logs_law_fields(
    logs: dict[str, Path], kind: str, declared: list[str]
) -> None:
    names, msgs = _mcap_fields(logs[kind])
    block = _law_block(names)
    assert block == declared
    rig = LabCartRig(PlantParams())
    record = LAWS[kind].record if kind in LAWS else ()
    assert len(block) == sum(group_size(g, rig.n, rig.m) for g in record)
    log = open_log(logs[kind])
    assert log.run_metadata[RECORD_LAW].strip('"').endswith(kind if kind != "plugin" else ":Hold")
    if record == GAIN_TERMS:  # the terms are the law: K_jk·e_k summed is the command it sent
        law = np.array([m.volts_law for m in msgs[1:]])
        terms = np.array([[getattr(m, t) for t in TERMS] for m in msgs[1:]])
        assert np.max(np.abs(law)) > 0.05
        np.testing.assert_allclose(terms.sum(axis=1), law, rtol=1e-12, atol=1e-15)


def test_an_lqr_runs_log_has_no_dla_columns(logs: dict[str, Path]) -> None:
    for kind in ("lqr", "linear", "plugin"):
        names, _ = _mcap_fields(logs[kind])
        assert not set(DLA_BLOCK) & set(names), kind
        assert not any(n.startswith("kd") for n in names)


def test_a_previous_versions_lqr_log_opens_and_reruns_bit_exactly() -> None:
    log = open_log(OLD_LQR_LOG)
    assert RECORD_LAW not in log.run_metadata  # written before laws declared their fields
    ticks = log.ticks()
    assert {"kd11", "s1", "bound_b"} <= set(log.schema.names)
    assert not np.any(ticks["kd11"]) and not np.any(ticks["s_norm"])  # the LQR left them 0
    res = rerun(log)
    assert res.exact and res.ticks == len(ticks) == 400 and res.law_ticks == 400
    assert {"volts_law", "volts_cmd", "x_hat_m", "dtheta_hat_radps"} <= set(res.field_max_abs_diff)
    assert "kd11" not in res.field_max_abs_diff  # the new layout has none: nothing to compare


def test_every_law_writes_what_its_kind_declares_on_every_rig() -> None:
    built = set()
    for config in ("lab-cart", "chapter3-cart", "ball-beam", "rolling-wheel"):
        cfg = load_config(config_dir() / f"{config}.toml")
        for kind in LAWS:
            try:
                pipe = build_pipeline(cfg, controller=kind)
            except ConfigError as err:  # a kind this rig does not run, or one its model refuses
                assert "\n" not in str(err) and ("for rig" in str(err) or "design failed" in str(err))
                continue
            built.add((config, kind))
            assert pipe.law.record == LAWS[kind].record == pipe.layout.record
            lay = ControlLayout(pipe.n, pipe.m, record=LAWS[kind].record)
            assert lay.law == pipe.layout.law  # the law's fields sit where its declaration puts them
    assert {("lab-cart", k) for k in ("dla", "linear", "lqr")} <= built
    assert {("rolling-wheel", "dla"), ("rolling-wheel", "feedforward"), ("ball-beam", "lqr")} <= built


def test_the_dla_layout_is_the_one_every_log_has_had() -> None:
    lay = ControlLayout(2, 1)
    assert lay.record == DLA_RECORD
    assert (lay.kd, lay.s, lay.bound, lay.law, lay.command) == (
        (12, 13, 14),
        (15, 16),
        tuple(range(21, 27)),
        (27,),
        (29,),
    )
    lqr = ControlLayout(2, 1, record=GAIN_TERMS)
    assert lqr.kd == lqr.s == lqr.bound == () and lqr.terms == (12, 13, 14, 15) and lqr.law == (16,)
    with pytest.raises(ValueError, match="must be groups of"):
        ControlLayout(2, 1, record=("s", "kd"))


def test_an_unknown_kind_is_one_line_naming_the_registry() -> None:
    assert registry.installed_names()[: len(LAWS)] == list(LAWS)  # the registry is the laws' one list
    for check in (registry.check_kind, registry.check_installed):
        with pytest.raises(ConfigError) as err:
            check("pid")
        text = str(err.value)
        assert "\n" not in text and "'pid'" in text
        assert text.endswith(f"available: {', '.join(registry.installed_names())}")
    with pytest.raises(
        ConfigError, match=r"lab-cart.toml: controller.kind: unknown controller 'pid'; available: "
    ):
        load_config(overrides=["controller.kind='pid'"])


def test_the_command_line_refuses_an_unknown_kind_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert labd_main(["run", "trajectory", "--fast", "--duration", "0.1", "--controller", "pid"]) != 0
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    assert "'pid'" in err and f"available: {', '.join(registry.installed_names())}" in err


def test_the_supervisors_fallback_writes_nothing_into_a_plugins_record(tmp_path: Path) -> None:
    plugin = tmp_path / "hold_law.py"
    plugin.write_text(PLUGIN)
    kind = registry.load_file(f"{plugin}:Hold")
    cfg = load_config(overrides=["supervisor.enabled=true", "supervisor.isolation='none'"])
    pipe = build_pipeline(cfg, controller=kind)
    sup = pipe.supervisor
    assert sup is not None and pipe.layout.record == sup.record == () == sup.fallback.record
    names = schema_for(cfg, kind).control_fields
    assert not [n for n in names if "_term_" in n or n.startswith("kd")]
    for k in range(40):  # the fallback computes every tick; its terms have no slots to land in
        pipe.observe((k, 3), (0.0,))
        pipe.control(k / 400)
    mode = pipe.record[names.index("supervisor_mode")]
    assert mode in (0.0, 1.0) and pipe.record[names.index("volts_cmd")] != 0.0
    with pytest.raises(TypeError, match="writes its record fields"):
        build_pipeline(load_config(), controller="dla").law.unrecorded()
