"""The dashboard in a real browser: headless Chromium (Debian's) against a real `labd serve` on loopback.

Signs in (and is refused without or with a wrong token), starts a run from the form built from the
API's schema (an out-of-range value shows the API's own error next to its field), watches the live
scope's data advance at >= 20 Hz, presses E-STOP (the page shows the latched fault; the run's log has
0 V from the e-stop tick on), resets, opens the finished run (its plots, the replay difference plot)
and downloads its MCAP log, which reads back. A dropped connection is announced and recovers.
Screenshots of every page go to the test's tmp dir (``dashboard-screens``).
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from dashboard_support import Served, chromium_page, labd_serve, require_chromium

from labd.replay import rerun
from logs.reader import open_log

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

require_chromium()  # the module is skipped, saying why, where there is no Chromium

from playwright.sync_api import ConsoleMessage, Page, expect  # noqa: E402

TIMEOUT_MS = 30_000
expect.set_options(timeout=TIMEOUT_MS)  # a loaded machine draws plots and ends runs slowly


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with labd_serve(tmp_path_factory.mktemp("dash")) as s:
        yield s


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("dashboard-screens")


@pytest.fixture(scope="module")
def console_errors() -> list[str]:
    """What the browser logged as an error on its console (a failed request included), in order."""
    return []


@pytest.fixture(scope="module")
def page(
    served: Served, tmp_path_factory: pytest.TempPathFactory, console_errors: list[str]
) -> Iterator[Page]:
    profile = tmp_path_factory.mktemp("chromium-profile")  # a fresh user-data dir
    options: dict[str, Any] = {"accept_downloads": True, "viewport": {"width": 1400, "height": 1000}}
    with chromium_page(profile, TIMEOUT_MS, **options) as (pg, errors):

        def on_console(m: ConsoleMessage) -> None:
            if m.type == "error":
                console_errors.append(f"{m.text} ({m.location.get('url', '')})")

        pg.on("console", on_console)
        yield pg
    assert not errors, errors  # no uncaught JavaScript error on any page


def _shot(page: Page, shots: Path, name: str) -> None:
    page.evaluate("() => window.scrollTo(0, 0)")  # the bar is sticky: a full-page shot starts at the top
    page.screenshot(path=str(shots / f"{name}.png"), full_page=True)


def _scope(page: Page) -> dict[str, Any]:
    out: dict[str, Any] = page.evaluate(
        "() => ({samples: labd.scope.samples, lastT: labd.scope.lastT, stream: labd.scope.streamState,"
        " points: labd.scope.plots.map(p => p.plot.data[0].length),"
        " fields: labd.scope.plots.map(p => p.panel.fields)})"
    )
    return out


def test_without_a_token_the_page_says_why_and_shows_nothing(
    page: Page, served: Served, shots: Path, console_errors: list[str]
) -> None:
    page.goto(served.url + "/")
    page.wait_for_load_state("networkidle")  # the icon included: a 404 there is a console error
    assert console_errors == []
    expect(page.locator("#login")).to_be_visible()
    expect(page.locator("#login-why")).to_contain_text("token")
    expect(page.locator("#state-badge")).to_have_text("NO DATA")  # nothing was read without a token
    _shot(page, shots, "01-login")
    page.fill("#login-token", "not-the-token-of-this-daemon")
    page.click("#login-go")
    expect(page.locator("#login-why")).to_contain_text("refused")
    expect(page.locator("#login")).to_be_visible()
    _shot(page, shots, "02-wrong-token")
    # the refusal is the one error the browser logs here (a 403 for the wrong token), and only it
    deadline = time.monotonic() + 10
    while not console_errors and time.monotonic() < deadline:
        page.wait_for_timeout(50)  # lets the browser's pending events in
    assert len(console_errors) == 1 and "403" in console_errors[0], console_errors


def test_signed_in_the_rig_page_shows_the_rig_disarmed(
    page: Page, served: Served, shots: Path, console_errors: list[str]
) -> None:
    console_errors.clear()  # the wrong token's 403 before this was logged, as it should be
    page.fill("#login-token", served.token)
    page.click("#login-go")
    expect(page.locator("#login")).to_be_hidden()
    expect(page.locator("#state-badge")).to_have_text("DISARMED")
    expect(page.locator("#rig-name")).to_have_text("lab-cart")
    expect(page.locator("#rig-table")).to_contain_text("sim")
    expect(page.locator("#rig-params")).to_contain_text("a4_n_per_v")
    expect(page.locator("#estop")).to_be_visible()
    assert console_errors == []  # signed in, the page and everything it loads come up cleanly
    _shot(page, shots, "03-rig")


def test_an_out_of_range_value_shows_the_apis_error_next_to_the_field(page: Page, shots: Path) -> None:
    page.click("#tabs a[data-page=run]")
    expect(page.locator("#run-kind option")).to_have_count(3)  # trajectory, sysid_step, friction_ramp
    page.select_option("#run-kind", "trajectory")
    page.fill("#f-duration_s", "-1")
    page.click("#run-start")
    error = page.locator('[data-error-for="duration_s"]')
    expect(error).to_contain_text("greater than 0")
    expect(page.locator("#f-duration_s")).to_have_class("form-input invalid")
    # a limit only the daemon knows (what the backend can pace): its ConfigError lands at rate_hz
    page.fill("#f-duration_s", "5")
    page.fill("#f-rate_hz", "1000000")
    page.click("#run-start")
    expect(page.locator('[data-error-for="rate_hz"]')).to_contain_text("above what the")
    expect(page.locator("#run-form-error")).to_contain_text("HTTP 422")
    _shot(page, shots, "04-run-form-error")
    assert page.evaluate("() => labd.rig.active_run") is None  # nothing started


def test_a_run_from_the_form_streams_live_and_the_estop_latches_zero_volts(
    page: Page, served: Served, shots: Path
) -> None:
    page.fill("#f-duration_s", "30")
    page.fill("#f-rate_hz", "400")
    page.select_option("#f-controller", "dla")
    page.fill("#f-trajectory-amplitude_m", "0.1")
    page.click("#run-start")
    expect(page.locator("#page-scope")).to_be_visible()
    page.wait_for_function("() => labd.scope.samples > 40")
    first = _scope(page)
    page.wait_for_timeout(2000)
    second = _scope(page)
    rate = (second["samples"] - first["samples"]) / 2.0
    assert rate >= 20.0, (first, second)  # the scope updates at >= 20 Hz
    # the run's time advanced on the plots (a loaded machine paces the loop below real time)
    assert second["lastT"] > first["lastT"] + 0.5, (first, second)
    assert min(second["points"]) > 60  # every panel holds seconds of history (at 50 samples/s)
    assert second["fields"][0] == ["x_m", "x_d_m"]  # the panels are the rig's scope, from GET /rig
    x_d = page.evaluate("() => labd.scope.series.x_d_m.slice(-1)[0]")
    assert 0.0 < x_d <= 0.2 + 1e-9  # x_d = a(1 - cos ωt) with a = 0.1 m, live
    _shot(page, shots, "05-scope")

    run_id = page.evaluate("() => labd.rig.active_run")
    page.click("#estop")
    expect(page.locator("#state-badge")).to_contain_text("FAULTED")
    page.click("#tabs a[data-page=rig]")
    expect(page.locator("#rig-faults")).to_contain_text("estop")
    _shot(page, shots, "06-rig-faulted")
    served.wait_idle()
    with served.client() as c:
        run = c.get(f"/runs/{run_id}").json()
    assert run["state"] == "aborted"

    page.click("#reset")
    expect(page.locator("#state-badge")).to_have_text("DISARMED")
    expect(page.locator("#rig-faults")).to_be_empty()


def test_the_finished_run_shows_its_plots_replays_and_downloads_its_log(
    page: Page, served: Served, shots: Path, tmp_path: Path
) -> None:
    page.click("#tabs a[data-page=runs]")
    row = page.locator("#runs-table tbody tr").first
    expect(row).to_contain_text("aborted")
    run_id = row.get_attribute("data-run")
    row.click()
    expect(page.locator("#detail-title")).to_contain_text(str(run_id))
    plots = page.locator("#detail-plots img")
    expect(plots).to_have_count(5)  # cart, lateness, pendulum, sliding, volts
    page.wait_for_function(
        "() => [...document.querySelectorAll('#detail-plots img')].every(i => i.naturalWidth > 500)"
    )
    _shot(page, shots, "07-runs")

    with page.expect_download() as info:
        page.click("#detail-log")
    saved = tmp_path / "downloaded.mcap"
    info.value.save_as(saved)
    log = open_log(saved)
    ticks = log.ticks()
    assert log.run_metadata["run_id"] == run_id
    faulted = np.flatnonzero(ticks["fault"] != 0)
    assert len(faulted) > 0  # the e-stop is in the log …
    assert np.all(ticks["volts_applied"][faulted[0] :] == 0.0)  # … and 0 V from that tick on
    assert np.max(np.abs(ticks["volts_applied"][: faulted[0]])) > 0.0  # the law drove the cart before
    assert (ticks["t_ns"][faulted[0]] * 1e-9) > 1.0  # seconds of live run before the e-stop

    page.fill("#replay-set", "controller.dla.gamma = 1.0")
    page.click("#replay-go")
    diff = page.locator("#replay-result img")
    expect(diff).to_be_visible(timeout=60_000)
    page.wait_for_function("() => document.querySelector('#replay-result img').naturalWidth > 500")
    expect(page.locator("#replay-result")).to_contain_text("controller.dla.gamma=1")
    # the page's figure is the rerun's: the same change computed here from the downloaded log
    shown = re.search(r"up to ([0-9.eE+-]+) V", page.inner_text("#replay-result"))
    assert shown is not None
    expected = rerun(log, ["controller.dla.gamma=1"]).volts_cmd_change(ticks)["max_abs_v"]
    assert expected > 1e-3  # γ changes the command …
    assert float(shown.group(1)) == pytest.approx(expected, rel=1e-3)  # … by what the page says
    page.fill("#replay-set", "loop.rate_hz = 5")
    page.click("#replay-go")
    expect(page.locator("#replay-error")).to_contain_text("set.loop.rate_hz")
    page.fill("#replay-set", "controller.dla.gamma = 1.0")
    page.click("#replay-go")
    expect(page.locator("#replay-result img")).to_be_visible(timeout=60_000)
    page.wait_for_function("() => document.querySelector('#replay-result img').naturalWidth > 500")
    _shot(page, shots, "08-replay")


def test_a_dropped_connection_says_so_and_reconnects(page: Page, shots: Path) -> None:
    page.context.set_offline(True)
    expect(page.locator("#conn")).to_have_text("connection lost — retrying")
    expect(page.locator("#banner")).to_contain_text("reconnecting")
    expect(page.locator("#state-badge")).to_have_text("LINK LOST")  # no stale state shown as current
    _shot(page, shots, "09-connection-lost")
    page.context.set_offline(False)
    expect(page.locator("#conn")).to_have_text("connected")
    expect(page.locator("#banner")).to_contain_text("reconnected")
    expect(page.locator("#state-badge")).to_have_text("DISARMED")
    time.sleep(0.1)
