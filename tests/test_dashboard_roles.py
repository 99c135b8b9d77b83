"""Who is signed in, in a real browser (Debian's headless Chromium against a real `labd serve`): the
header names the user and role, a viewer is not offered what the server would refuse them (start,
stop, reset, replay) but can press E-STOP, and an admin is offered all of it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from dashboard_support import Served, chromium_page, labd_serve, require_chromium

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

require_chromium()  # the module is skipped, saying why, where there is no Chromium

from playwright.sync_api import Page, expect  # noqa: E402

TIMEOUT_MS = 30_000
expect.set_options(timeout=TIMEOUT_MS)


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with labd_serve(tmp_path_factory.mktemp("dash-roles")) as s:
        yield s


@pytest.fixture(scope="module")
def page(served: Served, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Page]:
    profile = tmp_path_factory.mktemp("chromium-profile")
    with chromium_page(profile, TIMEOUT_MS, viewport={"width": 1400, "height": 900}) as (pg, errors):
        yield pg
    assert not errors, errors


def _sign_in(page: Page, served: Served, key: str) -> None:
    page.goto(served.url + "/")
    page.evaluate("() => sessionStorage.clear()")
    page.reload()
    page.fill("#login-token", key)
    page.click("#login-go")
    expect(page.locator("#login")).to_be_hidden()


def test_a_viewer_sees_who_they_are_and_only_what_they_may_do(
    page: Page, served: Served, tmp_path: Path
) -> None:
    with served.client() as admin:
        key = admin.post("/users", json={"name": "vera", "role": "viewer"}).json()["key"]
        queued = admin.post("/queue", json={"kind": "trajectory", "duration_s": 0.3, "label": "overnight"})
        assert queued.status_code == 201, queued.text
    _sign_in(page, served, key)
    expect(page.locator("#who")).to_have_text("vera · viewer")
    expect(page.locator("#state-badge")).to_have_text("DISARMED")
    expect(page.locator("#reset")).to_be_hidden()
    page.click("#tabs a[data-page=run]")
    expect(page.locator("#run-start")).to_be_hidden()
    expect(page.locator("#estop")).to_be_visible()
    page.screenshot(path=str(tmp_path / "viewer.png"))
    expect(page.locator("#tabs a[data-page=audit]")).to_be_hidden()  # an admin's page
    page.click("#tabs a[data-page=queue]")
    expect(page.locator("#queue-table tbody")).to_contain_text("overnight")
    expect(page.locator("#queue-state")).to_contain_text("paused")
    expect(page.locator("#queue-resume")).to_be_hidden()
    expect(page.locator("#queue-table tbody button").first).to_be_hidden()  # in the DOM, not shown
    page.screenshot(path=str(tmp_path / "viewer-queue.png"))
    page.click("#estop")  # anyone who can see the rig can stop it
    with served.client() as admin:
        deadline_rig = admin.get("/rig").json()
        for _ in range(100):
            if deadline_rig["faults"]:
                break
            page.wait_for_timeout(100)
            deadline_rig = admin.get("/rig").json()
        assert any("estop" in f for f in deadline_rig["faults"]), deadline_rig
        # the e-stop is answered first and put on the trail just after: give that write a moment
        audit = admin.get("/audit", params={"user": "vera"}).json()["entries"]
        for _ in range(50):
            if audit:
                break
            page.wait_for_timeout(100)
            audit = admin.get("/audit", params={"user": "vera"}).json()["entries"]
        assert [(e["action"], e["status"]) for e in audit] == [("POST /estop", 200)]


def test_the_token_files_key_is_an_admin_offered_everything(page: Page, served: Served) -> None:
    _sign_in(page, served, served.token)
    expect(page.locator("#who")).to_have_text("token-file · admin")
    expect(page.locator("#reset")).to_be_visible()
    page.click("#reset")
    expect(page.locator("#state-badge")).to_have_text("DISARMED")
    page.click("#tabs a[data-page=run]")
    expect(page.locator("#run-start")).to_be_visible()
    page.click("#tabs a[data-page=queue]")
    expect(page.locator("#queue-resume")).to_be_visible()
    page.click("#queue-table tbody button:has-text('remove')")
    expect(page.locator("#queue-table tbody")).not_to_contain_text("overnight")
    page.click("#tabs a[data-page=audit]")
    expect(page.locator("#audit-table tbody")).to_contain_text("POST /estop")
    expect(page.locator("#audit-table tbody")).to_contain_text("vera")
    expect(page.locator("#audit-table tbody")).to_contain_text("DELETE /queue/")
