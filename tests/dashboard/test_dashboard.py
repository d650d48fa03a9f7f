"""The dashboard in a real headless Chromium against a live server.

Needs the `live_server` fixture (tests/conftest.py: a running server on a fresh database,
with `.base_url`). Skipped where no `chromium` is installed, except under CI, which must
have one.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from pathlib import Path

import httpx
import pytest

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium")
if CHROMIUM is None and not os.environ.get("CI"):
    pytest.skip("chromium is not installed (CI must have it)", allow_module_level=True)
if not os.environ.get("CI"):
    pytest.importorskip("playwright.sync_api")

from playwright.sync_api import Browser, Page, expect, sync_playwright  # noqa: E402

from tests.factories import png_floorplan  # noqa: E402

SITE_ID = "dash-test"
TAG_WEST = "dash-t1"
TAG_EAST = "dash-t2"
ANCHOR_Z_M = 2.0
TAG_Z_M = 1.0
TOLERANCE_M = 0.3
WAIT_MS = 15_000

# Two rooms side by side (x 0-4 and 4-8, y 0-3), an anchor in each corner, outer walls
# that stand between no tag and no anchor, so every range is line of sight.
ANCHORS = [
    {"id": f"DA{i + 1}", "index": i, "floor": "g", "x_m": x_m, "y_m": y_m, "z_m": ANCHOR_Z_M,
     "role": "primary"}
    for i, (x_m, y_m) in enumerate([(0.2, 0.2), (7.8, 0.2), (7.8, 2.8), (0.2, 2.8)])
]
DEPLOYMENT = {
    "version": 1,
    "site": {"id": SITE_ID, "name": "Dashboard test flat"},
    "floors": [
        {
            "id": "g",
            "level": 0,
            "name": "Ground",
            "walls": [
                {"from": [0.0, 0.0], "to": [8.0, 0.0], "attenuation_db": 8.0},
                {"from": [8.0, 0.0], "to": [8.0, 3.0], "attenuation_db": 8.0},
                {"from": [8.0, 3.0], "to": [0.0, 3.0], "attenuation_db": 8.0},
                {"from": [0.0, 3.0], "to": [0.0, 0.0], "attenuation_db": 8.0},
            ],
        }
    ],
    "anchors": ANCHORS,
    "wifi_aps": [],
    "zones": [
        {"id": "DZW", "floor": "g", "name": "West room", "polygon": [[0, 0], [4, 0], [4, 3], [0, 3]]},
        {"id": "DZE", "floor": "g", "name": "East room", "polygon": [[4, 0], [8, 0], [8, 3], [4, 3]]},
    ],
    "reference_points": [],
    "tags": [
        {"id": TAG_WEST, "name": "West walker", "height_m": TAG_Z_M},
        {"id": TAG_EAST, "name": "East walker", "height_m": TAG_Z_M},
    ],
}

LAUNCH_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
]




def uwb_report(tag_id: str, x_m: float, y_m: float, timestamp: float) -> dict:
    """A noiseless report from a tag at (x_m, y_m, TAG_Z_M) to every anchor."""
    tag_m = (x_m, y_m, TAG_Z_M)
    ranges = [
        {"anchor_id": a["id"], "distance_m": round(math.dist((a["x_m"], a["y_m"], a["z_m"]), tag_m), 4)}
        for a in ANCHORS
    ]
    return {"tag_id": tag_id, "site_id": SITE_ID, "timestamp": timestamp, "ranges": ranges}


def uwb_reports(tag_id: str, x_m: float, y_m: float, *, count: int = 5) -> list[dict]:
    """`count` reports, 0.1 s apart and ending now, from a tag standing still."""
    now = time.time()
    return [uwb_report(tag_id, x_m, y_m, now - 0.1 * (count - 1 - i)) for i in range(count)]


# The server's admin key, as the API calls of these tests send it (set by `_auth`).
AUTH: dict[str, str] = {}


@pytest.fixture(scope="module", autouse=True)
def _auth(live_server):
    AUTH.update(live_server.headers)
    yield
    AUTH.clear()


def put_deployment(base_url: str, site_id: str, document: dict) -> None:
    response = httpx.put(f"{base_url}/api/v1/sites/{site_id}/deployment", json=document, timeout=10, headers=AUTH)
    assert response.status_code in (200, 201, 204), response.text


def post_uwb(base_url: str, reports: list[dict]) -> None:
    response = httpx.post(f"{base_url}/api/v1/measurements/uwb", json=reports, timeout=10, headers=AUTH)
    assert response.status_code == 202, response.text


def walk(base_url: str, tag_id: str, start: tuple[float, float], end: tuple[float, float], *,
         speed_m_s: float = 2.0, rate_hz: float = 10.0) -> None:
    """Report a tag walking from start to end in real time, then standing at the end.

    Real time keeps the timestamps plausible for a tracking filter: no jump faster than
    `speed_m_s`, never a report older than the last one.
    """
    steps = max(1, math.ceil(math.dist(start, end) / speed_m_s * rate_hz))
    for i in range(1, steps + 6):
        f = min(1.0, i / steps)
        x_m = start[0] + f * (end[0] - start[0])
        y_m = start[1] + f * (end[1] - start[1])
        post_uwb(base_url, [uwb_report(tag_id, x_m, y_m, time.time())])
        time.sleep(1.0 / rate_hz)


def wait_for_tag_near(page: Page, tag_id: str, x_m: float, y_m: float) -> None:
    page.wait_for_function(
        """([id, x, y, tol]) => {
             const fix = window.locus && window.locus.state[id];
             return !!fix && Math.hypot(fix.x_m - x, fix.y_m - y) <= tol;
           }""",
        arg=[tag_id, x_m, y_m, TOLERANCE_M],
        timeout=WAIT_MS,
    )


@pytest.fixture(scope="module")
def browser() -> Browser:
    if CHROMIUM is None:
        pytest.fail("CI is set but there is no chromium on PATH")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS)
        yield browser
        browser.close()


@pytest.fixture
def screenshot_dir(tmp_path: Path) -> Path:
    directory = Path(os.environ.get("LOCUS_SCREENSHOT_DIR") or tmp_path)
    directory.mkdir(parents=True, exist_ok=True)
    return directory


@pytest.fixture
def page_errors() -> list[str]:
    """Uncaught exceptions in the page; every test ends by asserting there were none."""
    return []


def signed_in(context, key: str | None) -> None:
    """Open pages of ``context`` as a user who has signed in with ``key`` already."""
    if key:
        context.add_init_script(f"sessionStorage.setItem('locus.key', {json.dumps(key)})")


@pytest.fixture
def page(browser: Browser, page_errors: list[str], live_server):
    context = browser.new_context(viewport={"width": 1440, "height": 900})
    signed_in(context, live_server.admin_key)
    page = context.new_page()
    page.on("pageerror", lambda error: page_errors.append(str(error)))
    yield page
    context.close()


@pytest.fixture(scope="module")
def deployed(live_server) -> str:
    put_deployment(live_server.base_url, SITE_ID, DEPLOYMENT)
    return live_server.base_url


def open_dashboard(page: Page, base_url: str, site_id: str = SITE_ID) -> None:
    page.goto(f"{base_url}/?site={site_id}")
    status = page.get_by_test_id("connection-status")
    expect(status).to_have_attribute("data-state", "connected", timeout=WAIT_MS)
    expect(status).to_contain_text("Connected")


def test_live_tags_zone_events_and_reconnect(
    page: Page, page_errors: list[str], deployed: str, screenshot_dir: Path
) -> None:
    base_url = deployed
    open_dashboard(page, base_url)
    assert page.evaluate("window.locus.connected") is True
    expect(page.locator("#site-select")).to_have_value(SITE_ID)

    post_uwb(base_url, uwb_reports(TAG_WEST, 2.0, 1.5) + uwb_reports(TAG_EAST, 6.0, 1.5))
    wait_for_tag_near(page, TAG_WEST, 2.0, 1.5)
    wait_for_tag_near(page, TAG_EAST, 6.0, 1.5)
    assert page.evaluate("window.locus.framesReceived") >= 1

    west_row = page.locator(f'[data-testid="tag-row"][data-tag-id="{TAG_WEST}"]')
    east_row = page.locator(f'[data-testid="tag-row"][data-tag-id="{TAG_EAST}"]')
    expect(west_row).to_be_visible()
    expect(west_row).to_contain_text("West room", timeout=WAIT_MS)
    expect(east_row).to_contain_text("East room", timeout=WAIT_MS)
    expect(page.get_by_test_id("tag-row")).to_have_count(2)
    page.screenshot(path=str(screenshot_dir / "dashboard-two-tags.png"))

    # Selecting a row opens the tag's card with the anchors its fix used.
    west_row.click()
    detail = page.get_by_test_id("tag-detail")
    expect(detail).to_be_visible()
    expect(detail).to_contain_text(TAG_WEST)
    expect(detail).to_contain_text("DA1")
    page.keyboard.press("Escape")
    expect(detail).to_be_hidden()

    # Walk the west tag into the east room: the log shows it entering.
    walk(base_url, TAG_WEST, (2.0, 1.5), (5.5, 2.2))
    wait_for_tag_near(page, TAG_WEST, 5.5, 2.2)
    entered = page.locator(
        f'[data-testid="zone-event"][data-tag-id="{TAG_WEST}"][data-event="enter"][data-zone-id="DZE"]'
    )
    expect(entered).to_have_count(1, timeout=WAIT_MS)
    expect(entered).to_contain_text("East room")
    expect(west_row).to_contain_text("East room", timeout=WAIT_MS)
    events = page.evaluate("window.locus.zoneEvents")
    assert any(e["tag_id"] == TAG_WEST and e["event"] == "enter" and e["zone_id"] == "DZE" for e in events)
    page.screenshot(path=str(screenshot_dir / "dashboard-zone-event.png"))

    # Drop the socket and move a tag while the page is offline: it reconnects by itself
    # and catches up, from the latest positions or the new stream.
    frames_before = page.evaluate("window.locus.framesReceived")
    page.evaluate("window.locus.dropConnection()")
    walk(base_url, TAG_EAST, (6.0, 1.5), (6.5, 1.0))
    page.wait_for_function("window.locus.reconnects >= 1 && window.locus.connected", timeout=WAIT_MS)
    expect(page.get_by_test_id("connection-status")).to_have_attribute("data-state", "connected")
    wait_for_tag_near(page, TAG_EAST, 6.5, 1.0)

    # And the new socket streams: a fresh report arrives as a frame.
    walk(base_url, TAG_EAST, (6.5, 1.0), (7.0, 2.0))
    wait_for_tag_near(page, TAG_EAST, 7.0, 2.0)
    assert page.evaluate("window.locus.framesReceived") > frames_before
    page.screenshot(path=str(screenshot_dir / "dashboard-after-reconnect.png"))

    assert page_errors == []


def test_reload_shows_latest_positions_without_new_fixes(
    page: Page, page_errors: list[str], deployed: str
) -> None:
    base_url = deployed
    walk(base_url, TAG_WEST, (5.5, 2.2), (1.0, 1.0))
    open_dashboard(page, base_url)
    # Nothing new is posted: what the page shows comes from the latest-positions fetch.
    wait_for_tag_near(page, TAG_WEST, 1.0, 1.0)
    expect(page.locator(f'[data-testid="tag-row"][data-tag-id="{TAG_WEST}"]')).to_contain_text("West room")
    assert page_errors == []


def test_floor_tabs_for_a_site_with_two_floors(
    page: Page, page_errors: list[str], live_server, screenshot_dir: Path
) -> None:
    site_id = "dash-two-floors"
    document = {
        "version": 1,
        "site": {"id": site_id, "name": "Two-storey house"},
        "floors": [
            {"id": "down", "level": 0, "name": "Downstairs",
             "walls": [{"from": [0.0, 0.0], "to": [6.0, 0.0]}, {"from": [6.0, 0.0], "to": [6.0, 4.0]}]},
            {"id": "up", "level": 1, "name": "Upstairs",
             "walls": [{"from": [0.0, 0.0], "to": [3.0, 0.0]}, {"from": [3.0, 0.0], "to": [3.0, 5.0]}]},
        ],
        "anchors": [
            {"id": "U1", "index": 0, "floor": "down", "x_m": 0.0, "y_m": 0.0, "z_m": 2.0, "role": "primary"},
            {"id": "U2", "index": 1, "floor": "up", "x_m": 3.0, "y_m": 5.0, "z_m": 2.0, "role": "secondary"},
        ],
        "zones": [{"id": "UZ", "floor": "up", "name": "Attic", "polygon": [[0, 0], [3, 0], [3, 5], [0, 5]]}],
    }
    put_deployment(live_server.base_url, site_id, document)

    open_dashboard(page, live_server.base_url, site_id)
    tabs = page.get_by_test_id("floor-tab")
    expect(tabs).to_have_count(2)
    expect(tabs.first).to_have_attribute("aria-selected", "true")
    assert page.evaluate("window.locus.floorId") == "down"

    tabs.nth(1).click()
    expect(tabs.nth(1)).to_have_attribute("aria-selected", "true")
    assert page.evaluate("window.locus.floorId") == "up"
    assert "floor=up" in page.url
    page.screenshot(path=str(screenshot_dir / "dashboard-upstairs.png"))
    assert page_errors == []


def test_floorplan_image_is_drawn_when_the_floor_has_one(
    page: Page, page_errors: list[str], live_server, screenshot_dir: Path
) -> None:
    site_id = "dash-image"
    document = {
        "version": 1,
        "site": {"id": site_id, "name": "Flat with a plan"},
        "floors": [{"id": "p0", "level": 0, "name": "Plan",
                    "floorplan": {"image": "plan.png", "width_m": 8.0, "height_m": 3.0}}],
        "anchors": [{**a, "floor": "p0"} for a in ANCHORS],
        "zones": [{"id": "PZ", "floor": "p0", "name": "Whole flat",
                   "polygon": [[0, 0], [8, 0], [8, 3], [0, 3]]}],
    }
    base_url = live_server.base_url
    put_deployment(base_url, site_id, document)
    response = httpx.put(
        f"{base_url}/api/v1/sites/{site_id}/floors/p0/floorplan",
        content=png_floorplan(320, 120),
        headers={"Content-Type": "image/png", **AUTH},
        timeout=10,
    )
    assert response.status_code in (200, 201, 204), response.text

    with page.expect_response(lambda r: r.url.endswith("/floors/p0/floorplan")) as floorplan:
        open_dashboard(page, base_url, site_id)
    assert floorplan.value.status == 200
    page.wait_for_function("window.locus.floorplan === 'loaded'", timeout=WAIT_MS)
    page.screenshot(path=str(screenshot_dir / "dashboard-floorplan-image.png"))
    assert page_errors == []


def test_a_floor_without_an_uploaded_image_falls_back_to_walls(
    page: Page, page_errors: list[str], live_server
) -> None:
    site_id = "dash-image-missing"
    document = {
        "version": 1,
        "site": {"id": site_id, "name": "Plan named, never uploaded"},
        "floors": [{"id": "m0", "level": 0, "name": "Plan",
                    "floorplan": {"image": "missing.png", "width_m": 8.0, "height_m": 3.0},
                    "walls": [{"from": [0.0, 0.0], "to": [8.0, 0.0]}]}],
        "anchors": [],
        "zones": [],
    }
    put_deployment(live_server.base_url, site_id, document)
    open_dashboard(page, live_server.base_url, site_id)
    page.wait_for_function("window.locus.floorplan === 'error'", timeout=WAIT_MS)
    assert page_errors == []


def test_a_crowd_of_tags_lands_in_state_and_the_list(
    page: Page, page_errors: list[str], live_server
) -> None:
    site_id = "dash-crowd"
    document = {**DEPLOYMENT, "site": {"id": site_id, "name": "Crowded flat"}, "tags": []}
    base_url = live_server.base_url
    put_deployment(base_url, site_id, document)
    open_dashboard(page, base_url, site_id)

    n_tags = 150
    now = time.time()
    reports = []
    for k in range(n_tags):
        x_m, y_m = 0.5 + (k % 15) * 0.5, 0.5 + (k // 15) * 0.2
        for i in range(2):
            report = uwb_report(f"crowd-{k:03d}", x_m, y_m, now - 0.1 + 0.1 * i)
            reports.append({**report, "site_id": site_id})
    post_uwb(base_url, reports)

    page.wait_for_function(
        "n => Object.keys(window.locus.state).length >= n", arg=n_tags, timeout=WAIT_MS
    )
    expect(page.get_by_test_id("tag-row")).to_have_count(n_tags, timeout=WAIT_MS)
    expect(page.get_by_test_id("tag-count")).to_have_text(str(n_tags))
    assert page_errors == []


def test_sign_in_asks_for_a_key_and_keeps_it_for_the_tab(
    browser: Browser, live_server, deployed: str, screenshot_dir: Path
) -> None:
    """On a server that needs keys, the page asks for one, says when it is refused, and once
    given a read key shows the live map; the key lives in this tab's session storage only."""
    errors: list[str] = []
    context = browser.new_context(viewport={"width": 1440, "height": 900})
    page = context.new_page()
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.goto(f"{deployed}/?site={SITE_ID}")
    form = page.get_by_test_id("sign-in")
    expect(form).to_be_visible(timeout=WAIT_MS)
    expect(page.get_by_test_id("connection-status")).to_contain_text("Sign in")
    page.screenshot(path=str(screenshot_dir / "dashboard-sign-in.png"))

    page.get_by_label("API key").fill("locus_not-a-real-key")
    page.get_by_test_id("sign-in-submit").click()
    expect(page.get_by_test_id("sign-in-error")).to_contain_text("refused", timeout=WAIT_MS)

    read_key = live_server.key("read")
    page.get_by_label("API key").fill(read_key)
    page.keyboard.press("Enter")
    expect(form).to_be_hidden(timeout=WAIT_MS)
    status = page.get_by_test_id("connection-status")
    expect(status).to_have_attribute("data-state", "connected", timeout=WAIT_MS)
    post_uwb(deployed, uwb_reports(TAG_WEST, 2.0, 1.5))
    wait_for_tag_near(page, TAG_WEST, 2.0, 1.5)
    assert page.evaluate("sessionStorage.getItem('locus.key')") == read_key
    assert page.evaluate("localStorage.length") == 0  # nothing outlives the tab

    page.reload()  # still signed in within the tab
    expect(status).to_have_attribute("data-state", "connected", timeout=WAIT_MS)
    expect(form).to_be_hidden()
    page.get_by_test_id("sign-out").click()
    expect(form).to_be_visible(timeout=WAIT_MS)
    assert page.evaluate("sessionStorage.getItem('locus.key')") is None
    assert errors == []
    context.close()


def test_interactive_docs_work_offline(browser: Browser, live_server, screenshot_dir: Path) -> None:
    """/docs renders every operation from local files: nothing is fetched from another host."""
    context = browser.new_context(viewport={"width": 1440, "height": 900})
    page = context.new_page()
    requested: list[str] = []
    errors: list[str] = []
    page.on("request", lambda request: requested.append(request.url))
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.goto(f"{live_server.base_url}/docs")
    expect(page.locator(".opblock").first).to_be_visible(timeout=WAIT_MS)
    assert page.locator(".opblock").count() >= 20
    expect(page.get_by_role("button", name="Authorize")).to_be_visible()
    page.screenshot(path=str(screenshot_dir / "docs-offline.png"))
    assert requested and all(url.startswith(live_server.base_url) or url.startswith("data:") for url in requested), \
        [u for u in requested if not u.startswith(live_server.base_url)]
    assert errors == []
    context.close()
