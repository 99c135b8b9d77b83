"""Property-based fuzzing of every endpoint from the served OpenAPI schema: no 5xx, answers as documented.

Schemathesis generates valid and invalid requests for each operation and sends them over HTTP to a
real uvicorn server driving the simulated rig. Valid ``POST /runs`` bodies really start runs (short
ones are stopped by later requests or end by themselves); /live is left out because during an active
run it is an endless stream (it is tested in test_api_server).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator

import pytest
import schemathesis
from api_support import LiveServer, lab_config, start_server, wait_run_finished
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.checks import not_a_server_error

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

EXAMPLES_PER_OPERATION = 15


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    live = start_server(lab_config(tmp_path_factory.mktemp("fuzz")))
    try:
        yield live
    finally:
        with live.client() as c:  # leave no run behind, so the rig closes quickly
            active = c.get("/rig").json()["active_run"]
            if active:
                c.post(f"/runs/{active}/stop")
                wait_run_finished(c, active)
        live.stop()


@pytest.mark.parametrize("with_token", [True, False], ids=["token", "no-token"])
def test_no_endpoint_answers_5xx(server: LiveServer, with_token: bool) -> None:
    schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json")
    headers = server.auth if with_token else {}
    operations = [r.ok() for r in schema.get_all_operations()]
    labels = sorted(op.label for op in operations)
    assert "POST /runs" in labels and "POST /estop" in labels and "GET /metrics" in labels
    tried = 0
    statuses: Counter[tuple[str, int]] = Counter()
    for operation, mode in [(op, m) for op in operations for m in schemathesis.GenerationMode]:
        if operation.path == "/live":
            continue

        @settings(
            max_examples=EXAMPLES_PER_OPERATION,
            deadline=None,
            database=None,
            derandomize=True,
            phases=[Phase.explicit, Phase.generate],
            suppress_health_check=list(HealthCheck),
        )
        @given(case=operation.as_strategy(mode))
        def check(case: schemathesis.Case) -> None:
            response = case.call(base_url=server.url, headers=headers, timeout=30)
            case.validate_response(response, checks=[not_a_server_error])
            assert response.status_code < 500, (case.method, case.path, response.text)
            statuses[(f"{case.method.upper()} {case.operation.path}", response.status_code)] += 1
            if response.status_code == 201:  # a run started: stop it so later bodies reach validation
                with server.client() as c:
                    run_id = response.json()["run_id"]
                    c.post(f"/runs/{run_id}/stop")
                    wait_run_finished(c, run_id)
            if not with_token and case.method.upper() == "POST":
                assert response.status_code in (401, 403), (case.path, response.status_code)

        try:
            check()
        except Unsatisfiable:
            # no invalid request exists for an operation without parameters or body (GET /health)
            assert mode is schemathesis.GenerationMode.NEGATIVE, operation.label
            continue
        tried += 1
    assert tried >= 14
    if with_token:  # the fuzzer got past the token check and reached the rig
        assert statuses[("GET /rig", 200)] > 0 and statuses[("POST /runs", 422)] > 0, statuses
        assert statuses[("POST /runs", 201)] + statuses[("POST /runs", 409)] > 0, statuses
