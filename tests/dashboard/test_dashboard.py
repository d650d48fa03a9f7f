"""The dashboard in a real headless Chromium against a live server.

Needs the `live_server` fixture (tests/conftest.py: a running server on a fresh database,
with `.base_url`). Skipped where no `chromium` is installed, except under CI, which must
have one.
"""

from __future__ import annotations

import json
import math
import re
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

from tests.conftest import drain  # noqa: E402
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




def uwb_report(tag_id: str, x_m: float, y_m: float, timestamp: float, *, site_id: str = SITE_ID) -> dict:
    """A noiseless report from a tag at (x_m, y_m, TAG_Z_M) to every anchor."""
    tag_m = (x_m, y_m, TAG_Z_M)
    ranges = [
        {"anchor_id": a["id"], "distance_m": round(math.dist((a["x_m"], a["y_m"], a["z_m"]), tag_m), 4)}
        for a in ANCHORS
    ]
    return {"tag_id": tag_id, "site_id": site_id, "timestamp": timestamp, "ranges": ranges}


def uwb_reports(tag_id: str, x_m: float, y_m: float, *, count: int = 5, site_id: str = SITE_ID) -> list[dict]:
    """`count` reports, 0.1 s apart and ending now, from a tag standing still."""
    now = time.time()
    return [uwb_report(tag_id, x_m, y_m, now - 0.1 * (count - 1 - i), site_id=site_id) for i in range(count)]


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
         speed_m_s: float = 2.0, rate_hz: float = 10.0, site_id: str = SITE_ID) -> None:
    """Report a tag walking from start to end in real time, then standing at the end.

    Real time keeps the timestamps plausible for a tracking filter: no jump faster than
    `speed_m_s`, never a report older than the last one.
    """
    steps = max(1, math.ceil(math.dist(start, end) / speed_m_s * rate_hz))
    for i in range(1, steps + 6):
        f = min(1.0, i / steps)
        x_m = start[0] + f * (end[0] - start[0])
        y_m = start[1] + f * (end[1] - start[1])
        post_uwb(base_url, [uwb_report(tag_id, x_m, y_m, time.time(), site_id=site_id)])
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
    page.wait_for_function("() => window.locus.reconnects >= 1 && window.locus.connected", timeout=WAIT_MS)
    expect(page.get_by_test_id("connection-status")).to_have_attribute("data-state", "connected")
    wait_for_tag_near(page, TAG_EAST, 6.5, 1.0)

    # And the new socket streams: a fresh report arrives as a frame.
    walk(base_url, TAG_EAST, (6.5, 1.0), (7.0, 2.0))
    wait_for_tag_near(page, TAG_EAST, 7.0, 2.0)
    assert page.evaluate("window.locus.framesReceived") > frames_before
    page.screenshot(path=str(screenshot_dir / "dashboard-after-reconnect.png"))

    assert page_errors == []


def test_reload_shows_latest_positions_without_new_fixes(
    page: Page, page_errors: list[str], deployed: str, screenshot_dir: Path
) -> None:
    base_url = deployed
    walk(base_url, TAG_WEST, (5.5, 2.2), (1.0, 1.0))
    open_dashboard(page, base_url)
    # Nothing new is posted: what the page shows comes from the latest-positions fetch.
    wait_for_tag_near(page, TAG_WEST, 1.0, 1.0)
    expect(page.locator(f'[data-testid="tag-row"][data-tag-id="{TAG_WEST}"]')).to_contain_text("West room")
    expect(page.get_by_test_id("tags-empty")).to_be_hidden()
    page.screenshot(path=str(screenshot_dir / "dashboard-after-reload.png"))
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
    page.wait_for_function("() => window.locus.floorplan === 'loaded'", timeout=WAIT_MS)
    page.screenshot(path=str(screenshot_dir / "dashboard-floorplan-image.png"))
    assert page_errors == []


def test_a_floor_without_an_uploaded_image_falls_back_to_walls(
    page: Page, page_errors: list[str], live_server, screenshot_dir: Path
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
    page.wait_for_function("() => window.locus.floorplan === 'error'", timeout=WAIT_MS)
    page.screenshot(path=str(screenshot_dir / "dashboard-floorplan-missing.png"))
    assert page_errors == []


def test_a_crowd_of_tags_lands_in_state_and_the_list(
    page: Page, page_errors: list[str], live_server, screenshot_dir: Path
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
    page.screenshot(path=str(screenshot_dir / "dashboard-crowd.png"))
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


# ---------------------------------------------------------------- helpers for the new screens

def site_document(site_id: str, *, zones: list[dict] | None = None) -> dict:
    """The two-room flat of DEPLOYMENT as another site (tags are global, so none are listed)."""
    return {**DEPLOYMENT, "site": {"id": site_id, "name": f"Flat {site_id}"}, "tags": [],
            "zones": DEPLOYMENT["zones"] if zones is None else zones}


def page_point(page: Page, x_m: float, y_m: float) -> tuple[float, float]:
    """Where the map draws a site point, in page pixels."""
    px, py = page.evaluate("([x, y]) => window.locus.toPage(x, y)", [x_m, y_m])
    return px, py


def click_site(page: Page, x_m: float, y_m: float) -> None:
    page.mouse.click(*page_point(page, x_m, y_m))


def drag_site(page: Page, start: tuple[float, float], end: tuple[float, float]) -> None:
    page.mouse.move(*page_point(page, *start))
    page.mouse.down()
    page.mouse.move(*page_point(page, *end), steps=8)
    page.mouse.up()


def open_mode(page: Page, base_url: str, site_id: str, mode: str) -> None:
    page.goto(f"{base_url}/?site={site_id}&mode={mode}")
    expect(page.get_by_test_id("connection-status")).to_have_attribute("data-state", "connected", timeout=WAIT_MS)
    page.wait_for_function("id => window.locus.siteId === id && window.locus.floorId !== null", arg=site_id)


def deployment_of(base_url: str, site_id: str) -> dict:
    response = httpx.get(f"{base_url}/api/v1/sites/{site_id}/deployment", headers=AUTH, timeout=10)
    assert response.status_code == 200, response.text
    return response.json()


def no_horizontal_overflow(page: Page) -> int:
    return page.evaluate("document.documentElement.scrollWidth - window.innerWidth")


def clipped(page: Page, selector: str) -> list[str]:
    """Texts of the elements matching ``selector`` that are cut off (ellipsis or hidden)."""
    return page.evaluate(
        """sel => [...document.querySelectorAll(sel)]
             .filter(e => e.offsetParent !== null && e.scrollWidth > e.clientWidth + 1)
             .map(e => e.textContent)""",
        selector,
    )


# ---------------------------------------------------------------- live map

@pytest.mark.parametrize("width", [390, 768, 1440])
def test_no_horizontal_overflow_at_phone_tablet_and_desktop_widths(
    browser: Browser, live_server, deployed: str, screenshot_dir: Path, width: int
) -> None:
    """Nothing runs off sideways, the connection state and tag ids read whole and the method
    column stays, in every mode."""
    errors: list[str] = []
    context = browser.new_context(viewport={"width": width, "height": 844 if width < 500 else 900})
    signed_in(context, live_server.admin_key)
    page = context.new_page()
    page.on("pageerror", lambda error: errors.append(str(error)))
    post_uwb(deployed, uwb_reports(TAG_WEST, 2.0, 1.5) + uwb_reports(TAG_EAST, 6.0, 1.5))
    open_dashboard(page, deployed)
    wait_for_tag_near(page, TAG_EAST, 6.0, 1.5)
    expect(page.get_by_test_id("tag-row")).to_have_count(2, timeout=WAIT_MS)
    expect(page.get_by_test_id("tags-empty")).to_be_hidden()
    page.wait_for_timeout(300)  # a few frames: labels placed, panel refreshed
    assert no_horizontal_overflow(page) <= 0
    assert clipped(page, ".status-text") == []
    assert clipped(page, ".tag-name") == []
    assert clipped(page, ".tag-table td.num") == []  # accuracy and age read whole
    expect(page.locator(".method-pill").first).to_be_visible()
    expect(page.locator(".method-pill").first).to_have_text("uwb")
    # Tag labels never sit on zone names or on each other: both are drawn here.
    assert page.evaluate("window.locus.view.tagLabels") == 2
    page.screenshot(path=str(screenshot_dir / f"dashboard-live-{width}.png"), full_page=True)
    for mode in ("replay", "edit", "status"):
        page.get_by_test_id(f"mode-{mode}").click()
        expect(page.locator(f'[data-panel="{mode}"]')).to_be_visible()
        assert no_horizontal_overflow(page) <= 0, mode
        page.screenshot(path=str(screenshot_dir / f"dashboard-{mode}-{width}.png"), full_page=True)
    assert errors == []
    context.close()


def test_many_floors_get_a_drop_down_that_fits_a_phone(
    browser: Browser, live_server, screenshot_dir: Path
) -> None:
    site_id = "dash-tower"
    floors = [{"id": f"L{k}", "level": k, "building": "Tower" if k < 10 else "Annex", "name": f"Level {k}",
               "walls": [{"from": [0.0, 0.0], "to": [8.0, 0.0]}, {"from": [8.0, 0.0], "to": [8.0, 3.0]}]}
              for k in range(13)]
    anchors = [{**a, "floor": "L7"} for a in ANCHORS]
    put_deployment(live_server.base_url, site_id, {"version": 1, "site": {"id": site_id, "name": "Tower"},
                                                   "floors": floors, "anchors": anchors})
    errors: list[str] = []
    context = browser.new_context(viewport={"width": 390, "height": 844})
    signed_in(context, live_server.admin_key)
    page = context.new_page()
    page.on("pageerror", lambda error: errors.append(str(error)))
    open_dashboard(page, live_server.base_url, site_id)
    picker = page.get_by_test_id("floor-select")
    expect(picker).to_be_visible()
    expect(page.get_by_test_id("floor-tab")).to_have_count(0)
    assert picker.locator("option").count() == 13
    assert picker.locator("optgroup").count() == 2  # one per building
    post_uwb(live_server.base_url, [{**r, "tag_id": "tower-t1"} for r in
                                    uwb_reports("tower-t1", 3.0, 1.5, site_id=site_id)])
    # The tag is on level 7: its option says so, and choosing it shows the tag.
    expect(picker.locator('option[value="L7"]')).to_have_text("Level 7 · 1 tag", timeout=WAIT_MS)
    picker.select_option("L7")
    page.wait_for_function("() => window.locus.floorId === 'L7'")
    assert "floor=L7" in page.url
    assert no_horizontal_overflow(page) <= 0
    page.screenshot(path=str(screenshot_dir / "dashboard-13-floors-390.png"), full_page=True)
    assert errors == []
    context.close()


def test_pan_zoom_and_follow_a_tag(page: Page, page_errors: list[str], deployed: str, screenshot_dir: Path) -> None:
    base_url = deployed
    post_uwb(base_url, uwb_reports(TAG_EAST, 6.0, 1.5))
    open_dashboard(page, base_url)
    wait_for_tag_near(page, TAG_EAST, 6.0, 1.5)
    view = lambda: page.evaluate("window.locus.view")  # noqa: E731
    assert view()["zoom"] == 1
    page.get_by_test_id("zoom-in").click()
    assert view()["zoom"] == pytest.approx(1.4)
    page.mouse.move(*page_point(page, 2.0, 1.5))
    page.mouse.wheel(0, -400)
    page.wait_for_function("() => window.locus.view.zoom > 1.5")
    # The point under the pointer stays put while zooming.
    assert page_point(page, 2.0, 1.5) == pytest.approx(page.evaluate("[...window.locus.toPage(2, 1.5)]"), abs=1)
    before = view()["centerX"]
    drag_site(page, (2.0, 1.5), (1.0, 1.5))
    assert view()["centerX"] == pytest.approx(before + 1.0, abs=0.05)  # dragged 1 m west: the view moved east
    page.get_by_test_id("zoom-fit").click()
    assert view()["zoom"] == 1

    page.locator(f'[data-testid="tag-row"][data-tag-id="{TAG_EAST}"]').click()
    page.get_by_test_id("follow").click()
    expect(page.get_by_test_id("follow-note")).to_contain_text(TAG_EAST)
    page.wait_for_function("() => Math.abs(window.locus.view.centerX - 6) < 0.1")
    walk(base_url, TAG_EAST, (6.0, 1.5), (7.0, 2.2))
    wait_for_tag_near(page, TAG_EAST, 7.0, 2.2)
    page.wait_for_function("() => Math.hypot(window.locus.view.centerX - 7, window.locus.view.centerY - 2.2) < 0.3")
    page.screenshot(path=str(screenshot_dir / "dashboard-follow.png"))
    page.get_by_test_id("follow").click()
    expect(page.get_by_test_id("follow-note")).to_be_hidden()
    assert page_errors == []


def test_root_opens_the_site_in_use(
    page: Page, page_errors: list[str], live_server, deployed: str, screenshot_dir: Path
) -> None:
    """`/` without ?site= opens the site whose newest fix is newest, not the first by name."""
    put_deployment(live_server.base_url, "aaa-idle", site_document("aaa-idle"))
    post_uwb(deployed, uwb_reports(TAG_WEST, 2.0, 1.5))
    page.goto(f"{deployed}/")
    expect(page.get_by_test_id("connection-status")).to_have_attribute("data-state", "connected", timeout=WAIT_MS)
    assert page.evaluate("window.locus.siteId") == SITE_ID
    expect(page.locator("#site-select")).to_have_value(SITE_ID)
    page.screenshot(path=str(screenshot_dir / "dashboard-root.png"))
    assert page_errors == []


# ---------------------------------------------------------------- deployment editor

def test_editing_an_anchor_persists_after_reload(
    page: Page, page_errors: list[str], live_server, screenshot_dir: Path
) -> None:
    base_url = live_server.base_url
    site_id = "dash-edit"
    put_deployment(base_url, site_id, site_document(site_id))
    open_mode(page, base_url, site_id, "edit")
    expect(page.get_by_test_id("editor")).to_be_visible()

    # Click an anchor, type new coordinates, save.
    click_site(page, 7.8, 0.2)
    form = page.get_by_test_id("anchor-form")
    expect(form).to_be_visible()
    expect(form.get_by_label("Id", exact=True)).to_have_value("DA2")
    form.get_by_label("x, m").fill("7.5")
    form.get_by_label("z, m").fill("2.4")
    form.get_by_test_id("item-save").click()
    expect(page.get_by_test_id("editor-message")).to_contain_text("DA2 saved", timeout=WAIT_MS)
    # Drag another one.
    drag_site(page, (0.2, 0.2), (1.0, 0.6))
    page.wait_for_function("() => window.locus.editor.saves >= 2 && !window.locus.editor.busy", timeout=WAIT_MS)
    expect(page.get_by_test_id("editor-message")).to_contain_text("DA1 moved")

    page.reload()
    expect(page.get_by_test_id("connection-status")).to_have_attribute("data-state", "connected", timeout=WAIT_MS)
    anchors = {a["id"]: a for a in deployment_of(base_url, site_id)["anchors"]}
    assert (anchors["DA2"]["x_m"], anchors["DA2"]["y_m"], anchors["DA2"]["z_m"]) == (7.5, 0.2, 2.4)
    assert math.dist((anchors["DA1"]["x_m"], anchors["DA1"]["y_m"]), (1.0, 0.6)) < 0.1
    # The reloaded page shows the stored values.
    click_site(page, 7.5, 0.2)
    expect(form.get_by_label("x, m")).to_have_value("7.5")
    expect(form.get_by_label("z, m")).to_have_value("2.4")
    page.screenshot(path=str(screenshot_dir / "editor-anchor.png"))

    # A refused edit says why, beside the field: DA1 holds index 0 already.
    form.get_by_label("Index").fill("0")
    form.get_by_test_id("item-save").click()
    error = page.locator('[data-testid="field-error"][data-field="index"]')
    expect(error).to_be_visible(timeout=WAIT_MS)
    expect(form.get_by_label("Index")).to_have_attribute("aria-invalid", "true")
    page.screenshot(path=str(screenshot_dir / "editor-validation.png"))
    form.get_by_label("Index").fill("1")

    # Someone else edits the site meanwhile: the save is refused (412) and explained.
    other = httpx.put(f"{base_url}/api/v1/sites/{site_id}/anchors/DA4", headers=AUTH, timeout=10,
                      json={**anchors["DA4"], "z_m": 2.2})
    assert other.status_code == 200, other.text
    form.get_by_label("x, m").fill("7.4")
    form.get_by_test_id("item-save").click()
    message = page.get_by_test_id("editor-message")
    expect(message).to_contain_text("Someone else changed this site", timeout=WAIT_MS)
    page.screenshot(path=str(screenshot_dir / "editor-conflict.png"))
    assert {a["id"]: a for a in deployment_of(base_url, site_id)["anchors"]}["DA2"]["x_m"] == 7.5
    page.get_by_test_id("conflict-reload").click()
    click_site(page, 7.5, 0.2)
    form.get_by_label("x, m").fill("7.4")
    form.get_by_test_id("item-save").click()
    expect(message).to_contain_text("DA2 saved", timeout=WAIT_MS)
    stored = {a["id"]: a for a in deployment_of(base_url, site_id)["anchors"]}
    assert stored["DA2"]["x_m"] == 7.4 and stored["DA4"]["z_m"] == 2.2  # both edits kept

    # A new anchor: click where it goes, choose its role, add it.
    page.get_by_test_id("tool-anchor").click()
    click_site(page, 4.0, 2.8)
    expect(form.get_by_label("Id", exact=True)).to_have_value("A1")
    expect(form.get_by_label("Index")).to_have_value("4")
    form.get_by_label("Role").select_option("secondary")
    form.get_by_test_id("item-save").click()
    expect(message).to_contain_text("Anchor A1 added", timeout=WAIT_MS)
    added = {a["id"]: a for a in deployment_of(base_url, site_id)["anchors"]}["A1"]
    assert (added["index"], added["role"], added["floor"]) == (4, "secondary", "g")
    assert math.dist((added["x_m"], added["y_m"]), (4.0, 2.8)) < 0.05
    page.screenshot(path=str(screenshot_dir / "editor-anchor-added.png"))
    assert page_errors == []


def test_a_drawn_zone_produces_zone_events(
    page: Page, page_errors: list[str], live_server, screenshot_dir: Path
) -> None:
    base_url = live_server.base_url
    site_id = "dash-zone"
    tag_id = "zone-walker"
    put_deployment(base_url, site_id, site_document(site_id, zones=[DEPLOYMENT["zones"][0]]))
    open_mode(page, base_url, site_id, "edit")
    page.get_by_test_id("tool-zone").click()
    corners = [(5.0, 0.5), (7.5, 0.5), (7.5, 2.5), (5.0, 2.5)]
    for corner in corners:
        click_site(page, *corner)
    click_site(page, *corners[0])  # back on the first corner closes the zone
    form = page.get_by_test_id("zone-form")
    expect(form).to_be_visible()
    form.get_by_label("Name").fill("Desk corner")
    form.get_by_label("DA2").check()
    form.get_by_label("DA3").check()
    form.get_by_test_id("item-save").click()
    expect(page.get_by_test_id("editor-message")).to_contain_text("Zone Z1 added", timeout=WAIT_MS)
    zones = {z["id"]: z for z in deployment_of(base_url, site_id)["zones"]}
    assert zones["Z1"]["name"] == "Desk corner" and zones["Z1"]["los_set"] == ["DA2", "DA3"]
    for got, want in zip(zones["Z1"]["polygon"], corners):
        assert math.dist(got, want) < 0.05
    # The new zone is selected: dragging a corner reshapes it.
    drag_site(page, (7.5, 2.5), (7.8, 2.8))
    expect(page.get_by_test_id("editor-message")).to_contain_text("Zone Z1 reshaped", timeout=WAIT_MS)
    polygon = {z["id"]: z for z in deployment_of(base_url, site_id)["zones"]}["Z1"]["polygon"]
    assert math.dist(polygon[2], (7.8, 2.8)) < 0.05 and math.dist(polygon[0], corners[0]) < 0.05
    # A wall drawn with two clicks is stored on the floor.
    page.get_by_test_id("tool-wall").click()
    click_site(page, 4.0, 0.0)
    click_site(page, 4.0, 1.2)
    page.wait_for_function("() => window.locus.editor.saves >= 3 && !window.locus.editor.busy", timeout=WAIT_MS)
    walls = deployment_of(base_url, site_id)["floors"][0]["walls"]
    assert len(walls) == 5 and math.dist(walls[-1]["to"], (4.0, 1.2)) < 0.05
    page.screenshot(path=str(screenshot_dir / "editor-zone-drawn.png"))

    page.get_by_test_id("mode-live").click()
    walk(base_url, tag_id, (2.0, 1.5), (6.2, 1.5), site_id=site_id)
    entered = page.locator(f'[data-testid="zone-event"][data-tag-id="{tag_id}"][data-event="enter"][data-zone-id="Z1"]')
    expect(entered).to_have_count(1, timeout=WAIT_MS)
    expect(entered).to_contain_text("Desk corner")
    expect(page.locator('[data-testid="zone-count"][data-zone-id="Z1"]')).to_have_attribute("data-count", "1",
                                                                                           timeout=WAIT_MS)
    page.screenshot(path=str(screenshot_dir / "editor-zone-events.png"))
    assert page_errors == []


def test_a_floorplan_is_uploaded_and_scaled_by_two_points(
    page: Page, page_errors: list[str], live_server, tmp_path: Path, screenshot_dir: Path
) -> None:
    base_url = live_server.base_url
    site_id = "dash-plan"
    put_deployment(base_url, site_id, site_document(site_id))
    open_mode(page, base_url, site_id, "edit")
    plan = tmp_path / "plan.png"
    plan.write_bytes(png_floorplan(400, 150))
    page.get_by_test_id("plan-file").set_input_files(str(plan))
    expect(page.get_by_test_id("editor-message")).to_contain_text("Plan uploaded", timeout=WAIT_MS)
    page.wait_for_function("() => window.locus.floorplan === 'loaded'", timeout=WAIT_MS)
    floor = deployment_of(base_url, site_id)["floors"][0]
    width_m, height_m = floor["floorplan"]["width_m"], floor["floorplan"]["height_m"]
    assert height_m == pytest.approx(width_m * 150 / 400, rel=1e-3)  # the image's proportions
    # Two points 2 m apart on the provisional plan are really 3 m apart: everything grows by 1.5.
    expect(page.get_by_test_id("tool-scale")).to_have_attribute("aria-pressed", "true")
    click_site(page, 1.0, 1.0)
    click_site(page, 3.0, 1.0)
    page.get_by_test_id("scale-distance").fill("3")
    page.get_by_test_id("scale-apply").click()
    expect(page.get_by_test_id("editor-message")).to_contain_text("Scale set", timeout=WAIT_MS)
    scaled = deployment_of(base_url, site_id)["floors"][0]["floorplan"]
    measured_m = page.evaluate("window.locus.lastScale")
    assert scaled["width_m"] == pytest.approx(width_m * 3 / measured_m, rel=2e-3)
    assert measured_m == pytest.approx(2.0, abs=0.05)
    assert scaled["image"]
    page.screenshot(path=str(screenshot_dir / "editor-plan-scaled.png"))
    assert page_errors == []


def test_a_read_key_cannot_edit(browser: Browser, live_server, deployed: str, screenshot_dir: Path) -> None:
    errors: list[str] = []
    context = browser.new_context(viewport={"width": 1440, "height": 900})
    read_key = live_server.key("read")
    signed_in(context, read_key)
    page = context.new_page()
    page.on("pageerror", lambda error: errors.append(str(error)))
    before = deployment_of(deployed, SITE_ID)
    open_mode(page, deployed, SITE_ID, "edit")
    expect(page.get_by_test_id("role")).to_have_text("read only")
    expect(page.get_by_test_id("editor-readonly")).to_be_visible()
    expect(page.get_by_test_id("tool-anchor")).to_be_hidden()
    expect(page.get_by_test_id("plan-file")).to_be_hidden()
    # Clicking and dragging on the map changes nothing.
    drag_site(page, (0.2, 0.2), (1.0, 1.0))
    click_site(page, 7.8, 0.2)
    expect(page.get_by_test_id("anchor-form")).to_have_count(0)
    # And the server refuses the key's edits whatever the page does.
    status = page.evaluate(
        """async () => (await fetch('/api/v1/sites/dash-test/anchors/DA1', {method: 'PUT',
              headers: {'Content-Type': 'application/json',
                        Authorization: 'Bearer ' + sessionStorage.getItem('locus.key')},
              body: JSON.stringify({id: 'DA1', index: 0, floor: 'g', x_m: 1, y_m: 1})})).status""")
    assert status == 403
    assert deployment_of(deployed, SITE_ID) == before
    page.screenshot(path=str(screenshot_dir / "editor-read-only.png"))
    assert errors == []
    context.close()


def test_keyboard_and_screen_reader_basics(
    page: Page, page_errors: list[str], deployed: str, screenshot_dir: Path
) -> None:
    """Every control has a name, focus starts at a skip link and goes through the top bar in
    reading order, and text colours keep WCAG AA contrast on the card background."""
    open_dashboard(page, deployed)
    unnamed = page.evaluate(
        """() => [...document.querySelectorAll('button, input, select, [tabindex="0"]')]
             .filter(e => e.offsetParent !== null)
             .filter(e => !(e.getAttribute('aria-label') || e.labels?.length || e.textContent.trim()
                            || e.getAttribute('title')))
             .map(e => e.outerHTML.slice(0, 80))""")
    assert unnamed == []
    page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.className") == "skip-link"
    page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.id") == "site-select"
    page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.dataset.mode") == "live"

    ratios = page.evaluate(
        """() => {
          const css = getComputedStyle(document.documentElement);
          const lum = hex => { const n = parseInt(hex.trim().slice(1), 16);
            const c = [n >> 16 & 255, n >> 8 & 255, n & 255].map(v => { v /= 255;
              return v <= 0.03928 ? v / 12.92 : ((v + 0.055) / 1.055) ** 2.4; });
            return 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]; };
          const ratio = (a, b) => { const [x, y] = [lum(a), lum(b)].sort((p, q) => q - p); return (x + 0.05) / (y + 0.05); };
          const bg = css.getPropertyValue('--bg-card');
          return Object.fromEntries(['--text', '--muted', '--accent', '--ok', '--warn', '--bad']
            .map(v => [v, ratio(css.getPropertyValue(v), bg)]));
        }""")
    assert all(r >= 4.5 for r in ratios.values()), ratios

    # The editor draws without a mouse too: arrows pan, Space places at the map's middle.
    page.get_by_test_id("mode-edit").click()
    page.get_by_test_id("tool-anchor").click()
    canvas = page.locator("#floor-canvas")
    canvas.focus()
    page.keyboard.press("ArrowLeft")
    page.keyboard.press("Space")
    form = page.get_by_test_id("anchor-form")
    expect(form).to_be_visible()
    view = page.evaluate("window.locus.view")
    assert float(form.get_by_label("x, m").input_value()) == pytest.approx(view["centerX"], abs=0.02)
    assert float(form.get_by_label("y, m").input_value()) == pytest.approx(view["centerY"], abs=0.02)
    page.screenshot(path=str(screenshot_dir / "editor-keyboard-anchor.png"))
    page.keyboard.press("Escape")
    expect(form).to_have_count(0)
    assert page_errors == []


# ---------------------------------------------------------------- history replay

def test_replay_shows_the_stored_track(page: Page, page_errors: list[str], live_server, screenshot_dir: Path) -> None:
    base_url = live_server.base_url
    site_id = "dash-replay"
    tag_id = "replay-walker"
    put_deployment(base_url, site_id, site_document(site_id))
    walk(base_url, tag_id, (1.0, 1.0), (6.5, 2.0), site_id=site_id, speed_m_s=3.0)
    drain(live_server)  # every report located and stored before the history is read
    stored = httpx.get(f"{base_url}/api/v1/positions", params={"tag_id": tag_id, "limit": 10000},
                       headers=AUTH, timeout=10).json()["positions"]
    assert len(stored) >= 10

    open_mode(page, base_url, site_id, "replay")
    page.locator(f'[data-testid="replay-tag"][value="{tag_id}"]').check()
    page.get_by_role("button", name="Last 5 min").click()
    page.get_by_test_id("replay-load").click()
    expect(page.get_by_test_id("replay-status")).to_contain_text(f"{len(stored)} fixes", timeout=WAIT_MS)
    assert page.evaluate("window.locus.replay.fixes") == len(stored)
    expect(page.locator(f'[data-testid="replay-track"][data-tag-id="{tag_id}"]')).to_contain_text(str(len(stored)))

    # "To" holds whole seconds and means the end of that second: a range ending on the last fix's
    # second still holds the last fix, whatever its fraction.
    page.evaluate("""(s) => { const d = new Date(Math.floor(s) * 1000), p = (n) => String(n).padStart(2, '0');
        document.getElementById('replay-to').value = `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())}` +
          `T${p(d.getHours())}:${p(d.getMinutes())}:${p(d.getSeconds())}`; }""", stored[-1]["timestamp"])
    page.get_by_test_id("replay-load").click()
    expect(page.get_by_test_id("replay-status")).to_contain_text(f"{len(stored)} fixes", timeout=WAIT_MS)

    # At the start the tag stands where its first fix put it; at the end, where the last did.
    shown = lambda: page.evaluate("window.locus.replay.shown")  # noqa: E731
    page.wait_for_function("() => window.locus.replay.shown.length === 1")
    first, last = stored[0], stored[-1]
    assert math.dist((shown()[0]["x"], shown()[0]["y"]), (first["x_m"], first["y_m"])) < 0.01
    page.get_by_test_id("replay-slider").fill("1000")
    page.wait_for_function("() => window.locus.replay.t === window.locus.replay.t1")
    page.wait_for_function("([x, y]) => { const s = window.locus.replay.shown[0];"
                           " return s && Math.hypot(s.x - x, s.y - y) < 0.01; }", arg=[last["x_m"], last["y_m"]])
    assert last["x_m"] == pytest.approx(6.5, abs=TOLERANCE_M)
    page.screenshot(path=str(screenshot_dir / "replay-end.png"))

    # Play from the start at 600x: the clock runs to the end by itself.
    page.get_by_test_id("replay-slider").fill("0")
    page.get_by_test_id("replay-speed").select_option("600")
    page.get_by_test_id("replay-play").click()
    page.wait_for_function("() => !window.locus.replay.playing && window.locus.replay.t === window.locus.replay.t1",
                           timeout=WAIT_MS)
    expect(page.get_by_test_id("replay-play")).to_have_text("Play")
    assert page_errors == []


# ---------------------------------------------------------------- the map's drawing, in the page

# Draws on a FloorView of its own (600 x 400 CSS px) and answers what the test asks of it.
RENDER_HARNESS = """async ([tags, zones, probes]) => {
  const { FloorView } = await import('/static/render.js');
  const box = document.createElement('div');
  Object.assign(box.style, {position: 'fixed', left: '0', top: '0', width: '600px', height: '400px', zIndex: 99});
  const canvas = document.createElement('canvas');
  box.append(canvas);
  document.body.append(box);
  const view = new FloorView(canvas);
  view.resize();
  view.setFloor({floor: {id: 'f', walls: []}, anchors: [], zones});
  view.draw(tags, {occupancy: new Map()});
  const ctx = canvas.getContext('2d');
  const pixel = ([x, y]) => [...ctx.getImageData(Math.round(view.sx(x) * view.dpr), Math.round(view.sy(y) * view.dpr), 1, 1).data];
  const out = {pixels: probes.map(pixel), tagLabels: view.tagLabelBoxes, zoneLabels: view.zoneLabelBoxes};
  // A picture of the frame stays for the test's screenshot (the canvas is cleared on its next resize).
  document.getElementById('harness')?.remove();
  const img = new Image();
  img.src = canvas.toDataURL();
  canvas.style.display = 'none';
  box.append(img);
  box.style.background = '#0d1117';
  box.id = 'harness';
  return out;
}"""
ROOM = [{"id": "R", "floor": "f", "name": "Open plan office", "polygon": [[0, 0], [10, 0], [10, 10], [0, 10]]}]


def drawn_tag(tag_id: str, x_m: float, y_m: float, trail=(), method: str = "uwb") -> dict:
    return {"id": tag_id, "fix": {"method": method, "accuracy_m": 0.0}, "trail": [list(p) for p in trail],
            "dispX": x_m, "dispY": y_m, "stale": False}


def overlapping(a: dict, b: dict) -> bool:
    return a["x"] < b["x"] + b["w"] and b["x"] < a["x"] + a["w"] and a["y"] < b["y"] + b["h"] and b["y"] < a["y"] + a["h"]


def test_trail_segments_take_the_colour_of_their_own_fix_method(
    page: Page, page_errors: list[str], deployed: str, screenshot_dir: Path
) -> None:
    """A trail that went uwb then wifi is drawn blue (uwb) where it was uwb and green (wifi)
    where it was wifi, not recoloured whole by the latest method."""
    open_dashboard(page, deployed)
    trail = [(1.0 + k, 5.0, "uwb" if k <= 4 else "wifi") for k in range(9)]  # x 1..9, wifi from x 6 on
    tag = drawn_tag("t", 9.0, 5.0, trail, method="wifi")
    probes = [[2.5, 5.0], [7.5, 5.0], [5.0, 8.0]]
    uwb_px, wifi_px, background = page.evaluate(RENDER_HARNESS, [[tag], ROOM, probes])["pixels"]
    page.locator("#harness").screenshot(path=str(screenshot_dir / "render-trail-methods.png"))
    # uwb is #4cc2ff (blue over green), wifi #3ddc97 (green over blue).
    assert uwb_px[2] - background[2] > 15 and uwb_px[2] > uwb_px[1], (uwb_px, background)
    assert wifi_px[1] - background[1] > 15 and wifi_px[1] > wifi_px[2], (wifi_px, background)
    assert page_errors == []


def test_labels_keep_clear_of_each_other_and_of_zone_names(
    page: Page, page_errors: list[str], deployed: str, screenshot_dir: Path
) -> None:
    open_dashboard(page, deployed)
    # A few tags, one on the zone's name: every one is labelled, none on another or on the name.
    few = [drawn_tag(f"walker-{k}", x, y) for k, (x, y) in enumerate([(5.0, 5.0), (5.3, 5.2), (2, 2), (8, 8), (5.1, 4.7)])]
    drawn = page.evaluate(RENDER_HARNESS, [few, ROOM, []])
    labels, names = drawn["tagLabels"], drawn["zoneLabels"]
    page.locator("#harness").screenshot(path=str(screenshot_dir / "render-labels-few.png"))
    assert sorted(b["id"] for b in labels) == sorted(t["id"] for t in few)
    assert len(names) == 1
    for i, a in enumerate(labels):
        assert not any(overlapping(a, b) for b in labels[i + 1:]), a
        assert not overlapping(a, names[0]), a
    # A crowd: labels where they fit, never on top of each other.
    crowd = [drawn_tag(f"crowd-{k:02d}", 3.0 + 0.25 * (k % 8), 3.0 + 0.25 * (k // 8)) for k in range(40)]
    labels = page.evaluate(RENDER_HARNESS, [crowd, ROOM, []])["tagLabels"]
    page.locator("#harness").screenshot(path=str(screenshot_dir / "render-labels-crowd.png"))
    assert 5 <= len(labels) < 40
    for i, a in enumerate(labels):
        assert not any(overlapping(a, b) for b in labels[i + 1:]), a
    assert page_errors == []


def test_an_anchor_calibration_proposal_is_shown_then_applied(
    page: Page, page_errors: list[str], live_server, screenshot_dir: Path
) -> None:
    """The editor asks for a proposal from the stored anchor-to-anchor ranges, draws it over the
    plan with each anchor's 1-sigma, and applies the ticked anchors only."""
    from tests.calibration.factories import PINS, flat_site, positions, range_lines, rough

    base_url = live_server.base_url
    site_id = "dash-calib"
    truth = flat_site(site_id)
    typed = rough(truth)
    put_deployment(base_url, site_id, typed)
    ranges = httpx.post(f"{base_url}/api/v1/sites/{site_id}/anchor-ranges", json={"ranges": range_lines(truth)},
                        headers=AUTH, timeout=30)
    assert ranges.status_code == 202, ranges.text

    open_mode(page, base_url, site_id, "edit")
    page.get_by_test_id("calibration").locator("summary").click()
    expect(page.get_by_test_id("calib-ranges")).to_contain_text("range samples", timeout=WAIT_MS)
    for box in page.get_by_test_id("calib-pin").all():
        box.set_checked(box.get_attribute("value") in PINS)
    page.get_by_test_id("calib-run").click()
    rows = page.get_by_test_id("calib-anchor")
    expect(rows.first).to_be_visible(timeout=30_000)
    proposal = page.evaluate("window.locus.editor.proposal")
    placed = [a["id"] for a in proposal["anchors"] if a["status"] == "placed"]
    assert rows.count() == len(placed) and len(placed) >= 3 and not set(placed) & set(PINS)
    page.screenshot(path=str(screenshot_dir / "editor-calibration.png"))

    left_out = placed[0]
    page.locator(f'[data-testid="calib-anchor"][data-anchor-id="{left_out}"] input').uncheck()
    page.get_by_test_id("calib-apply").click()
    expect(page.get_by_test_id("editor-message")).to_contain_text("Calibration applied", timeout=WAIT_MS)
    after, before, true = positions(deployment_of(base_url, site_id)), positions(typed), positions(truth)
    assert after[left_out] == before[left_out]
    for anchor_id in placed[1:]:
        assert math.dist(after[anchor_id], true[anchor_id]) < min(0.1, math.dist(before[anchor_id], true[anchor_id]))
    expect(rows).to_have_count(0)  # the proposal is gone once applied
    assert page_errors == []


ANCHOR_HARNESS = """async ([anchors, walls]) => {
  const { FloorView } = await import('/static/render.js');
  const box = document.createElement('div');
  Object.assign(box.style, {position: 'fixed', left: '0', top: '0', width: '600px', height: '400px', zIndex: 99});
  const canvas = document.createElement('canvas');
  box.append(canvas);
  document.body.append(box);
  const view = new FloorView(canvas);
  view.resize();
  view.setFloor({floor: {id: 'f', walls}, anchors, zones: []});
  view.draw([], {});
  const out = {labels: view.anchorLabelBoxes,
               walls: walls.map(w => [view.sx(w.from[0]), view.sy(w.from[1]), view.sx(w.to[0]), view.sy(w.to[1])])};
  // A picture of the frame stays for the test's screenshot (the canvas is cleared on its next resize).
  document.getElementById('harness')?.remove();
  const img = new Image();
  img.src = canvas.toDataURL();
  canvas.style.display = 'none';
  box.append(img);
  box.style.background = '#0d1117';
  box.id = 'harness';
  return out;
}"""


def test_anchor_labels_keep_off_walls_and_each_other(
    page: Page, page_errors: list[str], deployed: str, screenshot_dir: Path
) -> None:
    """Anchors a hand apart in a room's corners, on its walls: each id finds a spot of its own
    that crosses no wall."""
    open_dashboard(page, deployed)
    walls = [{"from": [0, 0], "to": [10, 0]}, {"from": [10, 0], "to": [10, 6]}, {"from": [10, 6], "to": [0, 6]},
             {"from": [0, 6], "to": [0, 0]}, {"from": [5, 0], "to": [5, 6]}]
    spots = [(0.05, 0.05), (0.35, 0.05), (0.05, 0.35), (4.75, 3.0), (5.25, 3.0), (4.75, 3.35), (9.95, 5.95), (9.6, 5.95)]
    anchors = [{"id": f"A{k}", "index": k, "floor": "f", "x_m": x, "y_m": y, "z_m": 2.0} for k, (x, y) in enumerate(spots)]
    drawn = page.evaluate(ANCHOR_HARNESS, [anchors, walls])
    page.locator("#harness").screenshot(path=str(screenshot_dir / "render-anchor-labels.png"))
    labels = drawn["labels"]
    assert sorted(b["id"] for b in labels) == sorted(a["id"] for a in anchors)
    for i, a in enumerate(labels):
        assert not any(overlapping(a, b) for b in labels[i + 1:]), (a, labels)
        for x1, y1, x2, y2 in drawn["walls"]:
            # Walls here are axis-aligned: a label crosses one when its box straddles the line.
            if x1 == x2:
                crosses = a["x"] < x1 < a["x"] + a["w"] and min(y1, y2) < a["y"] + a["h"] and a["y"] < max(y1, y2)
            else:
                crosses = a["y"] < y1 < a["y"] + a["h"] and min(x1, x2) < a["x"] + a["w"] and a["x"] < max(x1, x2)
            assert not crosses, (a, (x1, y1, x2, y2))
    assert page_errors == []


# ---------------------------------------------------------------- system status

def test_status_shows_the_server_the_traffic_and_each_anchor(
    page: Page, page_errors: list[str], live_server, screenshot_dir: Path
) -> None:
    base_url = live_server.base_url
    site_id = "dash-status"
    put_deployment(base_url, site_id, site_document(site_id))
    open_mode(page, base_url, site_id, "status")
    expect(page.get_by_test_id("status-ready")).to_contain_text("Ready", timeout=WAIT_MS)
    # This page's own websocket, counted once the server has taken its key.
    for _ in range(50):
        page.evaluate("window.locus.status.refresh()")
        if page.evaluate("window.locus.status.clients") >= 1:
            break
        page.wait_for_timeout(100)
    assert page.evaluate("window.locus.status.clients") >= 1
    expect(page.get_by_test_id("status-method")).not_to_contain_text("…")
    expect(page.get_by_test_id("status-models")).not_to_contain_text("…")
    # DA1..DA4 are listed; none has been used by a fix this page saw yet.
    rows = page.get_by_test_id("status-anchor")
    expect(rows).to_have_count(4)
    expect(page.locator('[data-testid="status-anchor"][data-anchor-id="DA1"]')).to_have_attribute("data-health", "unseen")
    walk(base_url, "status-walker", (1.0, 1.0), (2.0, 1.5), site_id=site_id)
    expect(page.locator('[data-testid="status-anchor"][data-anchor-id="DA1"]')).to_have_attribute("data-health", "ok",
                                                                                               timeout=WAIT_MS)
    # The next poll turns the counters into rates: UWB reports came in and uwb fixes went out.
    page.evaluate("window.locus.status.refresh()")
    rates = page.evaluate("[window.locus.status.reportRates.uwb, window.locus.status.fixRates.uwb]")
    assert rates[0] > 0 and rates[1] > 0, rates
    # /metrics counts for the whole process, which other tests' servers share: uwb is one of the
    # methods listed, not necessarily the first.
    expect(page.get_by_test_id("status-fixes").filter(has_text=re.compile(r"·\s*uwb(?![_a-z])"))).to_have_count(1)
    page.screenshot(path=str(screenshot_dir / "status.png"), full_page=True)
    assert page_errors == []
