"""The supervisor's mode live on the dashboard, in a real browser (headless Chromium) against a real
`labd serve` with the example plugins installed for real: a run of the plain PD (which tips into the
supervisor on the shipped trajectory) shows on the scope and on the run page who drives, and the
fallback when it does; the badges follow the very ticks the log holds."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from dashboard_support import Served, chromium_page, labd_serve, require_chromium
from plugin_support import example_plugins_installed

from logs.reader import open_log

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

require_chromium()  # the module is skipped, saying why, where there is no Chromium

from playwright.sync_api import Page, expect  # noqa: E402

TIMEOUT_MS = 30_000
expect.set_options(timeout=TIMEOUT_MS)


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    # the daemon's process finds the installed plugins too
    with (
        example_plugins_installed(tmp_path_factory.mktemp("plugins")) as site,
        pytest.MonkeyPatch.context() as mp,
    ):
        mp.setenv("PYTHONPATH", os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]))
        with labd_serve(tmp_path_factory.mktemp("dash")) as s:
            yield s


@pytest.fixture(scope="module")
def page(served: Served, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Page]:
    profile = tmp_path_factory.mktemp("chromium-profile")
    with chromium_page(profile, TIMEOUT_MS, viewport={"width": 1400, "height": 1000}) as (pg, errors):
        yield pg
    assert not errors, errors


def test_the_scope_and_the_run_page_show_who_drives_live(page: Page, served: Served, tmp_path: Path) -> None:
    page.goto(served.url + "/")
    page.fill("#login-token", served.token)
    page.click("#login-go")
    expect(page.locator("#login")).to_be_hidden()
    with served.client() as c:
        body = {"kind": "trajectory", "controller": "pd", "duration_s": 12.0, "rate_hz": 400}
        r = c.post("/runs", json=body)
        assert r.status_code in (200, 201, 202), r.text
        run_id = r.json()["run_id"]
    page.click("#tabs a[data-page=scope]")
    badge = page.locator("#scope-supervisor")
    expect(badge).to_be_visible()
    expect(badge).to_contain_text("eᵀPe/c")
    # the PD tips into the fallback within seconds: the badge says so, with why
    expect(badge).to_have_attribute("data-mode", "fallback")
    expect(badge).to_contain_text("FALLBACK drives (")
    seen = page.evaluate("() => document.querySelector('#scope-supervisor').textContent")
    page.screenshot(path=str(tmp_path / "scope-supervisor.png"))
    page.click("#tabs a[data-page=run]")
    expect(page.locator("#run-supervisor")).to_be_visible()
    expect(page.locator("#run-supervisor")).to_contain_text("supervisor: ")
    served.wait_idle()
    with served.client() as c:
        run = c.get(f"/runs/{run_id}").json()
    assert run["state"] == "done", run
    summary = run.get("summary", run)
    assert summary["supervisor_switches"] >= 1 and summary["supervisor_fallback_share"] > 0
    # what the page showed is what the log holds: it named a reason the log's fallback ticks have
    log = open_log(next(served.runs_dir.rglob(f"{run_id}*.mcap")))
    ticks = log.ticks()
    names = ["ok", "certificate", "raised", "non-finite", "out-of-range", "dwell", "late", "dead"]
    shown = seen.split("(")[1].split(")")[0]
    logged = {names[int(v)] for v in np.unique(ticks["supervisor_reason"][ticks["supervisor_mode"] == 1])}
    assert shown in logged, (seen, logged)
