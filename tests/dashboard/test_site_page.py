"""The site page (static/site.html: issue 13 items 4-6) in headless Chromium: anchors' health,
survey controls that change the server's state, model versions with restore, the survey's
accuracy, read keys that only see, and no sideways overflow on a phone."""

from __future__ import annotations

import json
import time
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Browser, Page, expect

from tests.conftest import drain, make_key, wait_models_ready
from tests.dashboard.test_dashboard import LAUNCH_ARGS, CHROMIUM, signed_in  # noqa: F401  (skips without chromium)
from tests.factories import ranges_for, square_room_deployment

pytestmark = pytest.mark.browser

SITE = "site-page"
WAIT_MS = 20_000


def _fingerprints(doc: dict, points) -> str:
    return "\n".join(json.dumps({"kind": "wifi_fingerprint", "floor": "f0", "x_m": float(x), "y_m": float(y),
                                 "rss": {ap["bssid"]: round(-40.0 - 3.0 * abs(ap["x_m"] - x) - 3.0 * abs(ap["y_m"] - y), 1)
                                         for ap in doc["wifi_aps"]}}) for x, y in points)


@pytest.fixture(scope="module")
def site(live_server) -> dict:
    doc = square_room_deployment(SITE, tag_ids=("site-page-t1",))
    headers = {"Authorization": f"Bearer {live_server.admin_key}"} if live_server.admin_key else {}
    with httpx.Client(base_url=live_server.base_url, headers=headers, timeout=60) as c:
        assert c.put(f"/api/v1/sites/{SITE}/deployment", json=doc).status_code == 200
        reports = [{"tag_id": "site-page-t1", "site_id": SITE, "timestamp": time.time() - 30 + i,
                    "ranges": [r for r in ranges_for(doc, 2.0 + i % 5, 3.0) if r["anchor_id"] != "A4"]}
                   for i in range(10)]
        assert c.post("/api/v1/measurements/uwb", json=reports).status_code == 202
        grid = [(x / 2, y / 2) for x in range(2, 20) for y in range(2, 20)]
        for part in (grid[::2], grid[1::2]):  # two fits: two model versions
            assert c.post(f"/api/v1/sites/{SITE}/fingerprints", content=_fingerprints(doc, part),
                          headers={"content-type": "application/x-ndjson"}).status_code == 200
            wait_models_ready(c, SITE, until=lambda s, n=len(part): s["survey_lines"]["wifi"] >= n)
    drain(live_server)
    return doc


@pytest.fixture(scope="module")
def browser() -> Browser:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS)
        yield browser
        browser.close()


def _page(browser: Browser, key: str | None, width: int = 1440) -> tuple[Page, list[str]]:
    context = browser.new_context(viewport={"width": width, "height": 900})
    signed_in(context, key)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    return page, errors


def _shots(tmp_path: Path) -> Path:
    import os

    directory = Path(os.environ.get("LOCUS_SCREENSHOT_DIR") or tmp_path)
    directory.mkdir(parents=True, exist_ok=True)
    return directory


def test_status_surveys_versions_and_accuracy_as_an_admin(browser, live_server, site, tmp_path):
    page, errors = _page(browser, live_server.admin_key)
    headers = {"Authorization": f"Bearer {live_server.admin_key}"} if live_server.admin_key else {}
    api = httpx.Client(base_url=live_server.base_url, headers=headers, timeout=60)
    shots = _shots(tmp_path)
    page.goto(f"{live_server.base_url}/static/site.html?site={SITE}")
    rows = page.get_by_test_id("anchor-table")
    expect(rows.locator("tr[data-anchor='A4'] td.health")).to_have_text("silent", timeout=WAIT_MS)
    expect(rows.locator("tr[data-anchor='A1'] td.health")).to_have_text("ok")
    page.screenshot(path=str(shots / "site-status.png"), full_page=True)

    # Survey controls change the server's state.
    page.get_by_role("tab", name="Survey").click()
    page.fill("#survey-tag", "site-page-t1")
    page.select_option("#survey-zone", "west")
    page.fill("#survey-count", "50")
    page.get_by_test_id("survey-start").click()
    table = page.get_by_test_id("survey-table")
    expect(table.locator("td.state")).to_have_text("active", timeout=WAIT_MS)
    sessions = api.get(f"/api/v1/sites/{SITE}/surveys").json()
    assert [(s["kind"], s["zone_id"], s["state"]) for s in sessions] == [("zone", "west", "active")]
    table.get_by_role("button", name=f"pause session {sessions[0]['id']}").click()
    expect(table.locator("td.state")).to_have_text("paused", timeout=WAIT_MS)
    assert api.get(f"/api/v1/sites/{SITE}/surveys/{sessions[0]['id']}").json()["state"] == "paused"
    table.get_by_role("button", name=f"stop session {sessions[0]['id']}").click()
    expect(table.locator("td.state")).to_contain_text("stopped", timeout=WAIT_MS)
    for plot in ("zone_density", "zone_identification"):
        page.wait_for_function(f"() => document.getElementById('plot-{plot}').naturalWidth > 0", timeout=60_000)
    page.screenshot(path=str(shots / "site-survey.png"), full_page=True)

    # Model versions: restore the older one.
    page.get_by_role("tab", name="Models").click()
    versions = api.get(f"/api/v1/sites/{SITE}/models/versions").json()
    older = next(v for v in versions if not v["live"] and v["restorable"])
    page.get_by_role("button", name=f"restore version {older['number']}").click()
    expect(page.locator(f"tr[data-version='{older['number']}']")).to_have_class("live", timeout=WAIT_MS)
    assert [v["number"] for v in api.get(f"/api/v1/sites/{SITE}/models/versions").json() if v["live"]] == \
        [older["number"]]
    page.screenshot(path=str(shots / "site-models.png"), full_page=True)

    page.get_by_role("tab", name="Accuracy").click()
    expect(page.get_by_test_id("accuracy-table")).to_contain_text("WiFi hold-out", timeout=60_000)
    served = api.get(f"/api/v1/sites/{SITE}/efficacy").json()["methods"]
    wifi_row = page.get_by_test_id("method-table").locator("tr[data-method='wifi']")
    expect(wifi_row).to_contain_text(f"{served[0]['n_fixed']}/{served[0]['n']}")
    expect(wifi_row).to_contain_text(f"{served[0]['mean_error_m']} m")
    for plot in ("holdout_cdf", "rp_accuracy"):
        page.wait_for_function(f"() => document.getElementById('plot-{plot}').naturalWidth > 0", timeout=60_000)
    page.screenshot(path=str(shots / "site-accuracy.png"), full_page=True)
    assert errors == []
    api.close()
    page.context.close()


def test_a_read_key_sees_but_cannot_act_and_a_phone_does_not_overflow(browser, live_server, site, tmp_path):
    if not live_server.admin_key:
        pytest.skip("the server runs without keys")
    read = make_key(live_server.database_url, scope="read")
    page, errors = _page(browser, read, width=390)
    page.goto(f"{live_server.base_url}/static/site.html?site={SITE}")
    expect(page.get_by_test_id("anchor-table").locator("tr[data-anchor='A4'] td.health")).to_have_text(
        "silent", timeout=WAIT_MS)
    overflow = page.evaluate("document.documentElement.scrollWidth - document.documentElement.clientWidth")
    assert overflow <= 0, overflow
    page.get_by_role("tab", name="Survey").click()
    expect(page.get_by_test_id("survey-form")).to_be_hidden()
    page.get_by_role("tab", name="Models").click()
    expect(page.locator("#version-rows tr").first).to_be_visible(timeout=WAIT_MS)
    assert page.get_by_role("button", name=__import__("re").compile("^restore version")).count() == 0
    assert page.evaluate("document.documentElement.scrollWidth - document.documentElement.clientWidth") <= 0
    page.screenshot(path=str(_shots(tmp_path) / "site-read-key-phone.png"), full_page=True)
    assert errors == []
    page.context.close()


def test_without_a_key_the_page_asks_for_one(browser, live_server, site, tmp_path):
    if not live_server.admin_key:
        pytest.skip("the server runs without keys")
    page, errors = _page(browser, None)
    page.goto(f"{live_server.base_url}/static/site.html?site={SITE}")
    expect(page.get_by_test_id("sign-in")).to_be_visible(timeout=WAIT_MS)
    page.fill("#key-input", live_server.admin_key)
    page.get_by_role("button", name="Sign in").click()
    expect(page.get_by_test_id("anchor-table").locator("tr[data-anchor='A1'] td.health")).to_have_text(
        "ok", timeout=WAIT_MS)
    page.screenshot(path=str(_shots(tmp_path) / "site-signed-in.png"))
    assert errors == []
    page.context.close()


def test_the_live_map_links_to_its_site_page(browser, live_server, site, tmp_path):
    page, errors = _page(browser, live_server.admin_key, width=390)
    page.goto(f"{live_server.base_url}/?site={SITE}")
    link = page.get_by_test_id("site-link")
    expect(link).to_have_attribute("href", f"/static/site.html?site={SITE}", timeout=WAIT_MS)
    link.click()
    expect(page.get_by_test_id("anchor-table").locator("tr[data-anchor='A1']")).to_be_visible(timeout=WAIT_MS)
    assert page.evaluate("document.documentElement.scrollWidth - document.documentElement.clientWidth") <= 0
    assert errors == []
    page.context.close()
