"""One registry of run kinds, and the typed messages between the loop process and its owner."""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path
from typing import Literal

import pytest

from labd.config import load_config
from labd.core.errors import ConfigError
from labd.loopproc import messages as msg
from labd.runkinds import RunContext, RunRequestBase, load_run_kinds, register_run_kind, registry, run_kind
from labd.runs import RunSpec, resolve_run


def test_each_kind_is_registered_once_with_what_the_loop_and_the_api_need() -> None:
    kinds = load_run_kinds()
    assert sorted(kinds) == ["friction_ramp", "sysid_step", "trajectory"]
    # the loop's facts: the trajectory balances the pendulum under the law; the sysid kinds are open-loop
    assert [(k.open_loop, k.balancing) for k in (kinds["trajectory"], kinds["sysid_step"])] == [
        (False, True),
        (True, False),
    ]
    assert kinds["friction_ramp"].open_loop and not kinds["friction_ramp"].balancing
    for name, kind in kinds.items():
        # the API's facts on the same object: the request body whose `kind` names it, and its to_spec
        assert kind.request_model.model_fields["kind"].annotation == Literal[name]  # type: ignore[valid-type]
        assert callable(kind.to_spec)
    assert kinds["sysid_step"].after_run is not None and kinds["trajectory"].after_run is None
    # resolve_run asks the same registry
    resolved = resolve_run(load_config(), RunSpec(duration_s=1.0))
    assert resolved.kind is kinds["trajectory"]


def test_a_kind_registered_twice_by_another_model_is_refused() -> None:
    class Imposter(RunRequestBase):
        kind: Literal["trajectory"]

    def to_spec(request: Imposter, ctx: RunContext) -> RunSpec:
        return RunSpec()

    load_run_kinds()
    with pytest.raises(ValueError, match="already registered by TrajectoryRunRequest"):
        register_run_kind(Imposter, to_spec, open_loop=False, balancing=True)
    assert run_kind("trajectory").request_model.__name__ == "TrajectoryRunRequest"


def test_unknown_kind_names_the_known_ones() -> None:
    known = "known: friction_ramp, sysid_step, trajectory"
    with pytest.raises(ConfigError, match=f"unknown run kind 'warp'; {known}"):
        run_kind("warp")


def test_a_resolved_run_crosses_to_the_loop_process_with_its_kind_by_name(tmp_path: Path) -> None:
    resolved = resolve_run(load_config(), RunSpec(duration_s=0.5, out=tmp_path / "r.mcap"))
    start = msg.StartRun(resolved, "ring-name")
    data = pickle.dumps(start)
    assert b"TrajectoryRunRequest" not in data and b"trajectory_to_spec" not in data
    back = pickle.loads(data)
    assert back.resolved.kind is run_kind("trajectory") and back.ring_name == "ring-name"
    assert back.resolved.n_ticks == resolved.n_ticks and back.resolved.config == resolved.config


def test_messages_are_frozen_records() -> None:
    finished = msg.Finished("run-1", "done", {"ticks": 3}, 3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        finished.state = "failed"  # type: ignore[misc]
    refused = pickle.loads(pickle.dumps(msg.Refused("run-1", ConfigError("rate_hz: too fast"))))
    assert refused.run_id == "run-1" and isinstance(refused.error, ConfigError)
    assert str(refused.error) == "rate_hz: too fast"


def test_a_kind_registered_only_in_the_owner_reaches_the_loop_process_with_its_loop_facts() -> None:
    import subprocess
    import sys

    class SweepRequest(RunRequestBase):
        kind: Literal["owner_only_sweep"]

    def to_spec(request: SweepRequest, ctx: RunContext) -> RunSpec:
        return RunSpec(kind="owner_only_sweep")

    kind = register_run_kind(SweepRequest, to_spec, open_loop=True, balancing=False, description="a sweep")
    try:
        data = pickle.dumps(kind)
    finally:
        registry._KINDS.pop("owner_only_sweep")  # the other tests' daemons see the shipped kinds only
    # a fresh interpreter (as the spawned loop process is) never saw this registration
    code = (
        "import pickle, sys; k = pickle.loads(sys.stdin.buffer.read()); "
        "print(k.name, k.open_loop, k.balancing, k.description)"
    )
    out = subprocess.run([sys.executable, "-c", code], input=data, capture_output=True, check=True)
    assert out.stdout.decode().split() == ["owner_only_sweep", "True", "False", "a", "sweep"]
