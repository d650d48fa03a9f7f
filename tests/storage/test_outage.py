"""A database that goes away or freezes (CONTRACT §9): answered with 503, never hidden, never
hung on, and service resumes by itself. Against a PostgreSQL instance the test starts itself
(``own_postgres``), which it stops and freezes (SIGSTOP) under a running server."""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from sqlalchemy import create_engine, func, select
from websockets.sync.client import connect

from app.storage.models import Position, UwbMeasurement
from tests.conftest import start_server
from tests.factories import square_room_deployment, uwb_report

SITE = "outage"
TAG = "outage-t1"
# Short timeouts keep the test quick; the defaults are a few times longer.
SETTINGS = {"db_statement_timeout_s": 2.0, "db_connect_timeout_s": 2.0, "db_retry_after_s": 2, "key_cache_s": 1.0}


@pytest.fixture
def server(own_postgres):
    server, thread, live = start_server(own_postgres.url, **SETTINGS)
    yield live
    own_postgres.thaw()
    server.should_exit = True
    thread.join(timeout=30)


def wait_for(predicate, timeout_s: float = 60.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"{what} not met within {timeout_s} s")


def assert_unavailable(response: httpx.Response) -> None:
    assert response.status_code == 503, response.text
    assert response.headers["content-type"].startswith("application/json")
    assert int(response.headers["retry-after"]) >= 1
    assert response.json()["detail"].startswith("database unavailable")


def fixes_for_every_report(url: str) -> tuple[int, int]:
    engine = create_engine(url)
    with engine.connect() as c:
        reports = c.scalar(select(func.count()).select_from(UwbMeasurement))
        fixed = c.scalar(select(func.count(func.distinct(Position.report_id))).where(Position.report_kind == "uwb"))
    engine.dispose()
    return reports, fixed


def test_a_stopped_database_gets_503s_and_service_resumes(server, own_postgres):
    c = httpx.Client(base_url=server.base_url, headers=server.headers, timeout=30)
    doc = square_room_deployment(SITE, tag_ids=(TAG,))
    assert c.put(f"/api/v1/sites/{SITE}/deployment", json=doc).status_code == 200
    assert c.post("/api/v1/measurements/uwb", json=uwb_report(doc, TAG, 3, 4, timestamp=time.time())).status_code == 202
    assert c.get("/api/v1/ready").status_code == 200

    own_postgres.stop()
    assert_unavailable(c.post("/api/v1/measurements/uwb", json=uwb_report(doc, TAG, 5, 5, timestamp=time.time())))
    assert_unavailable(c.get(f"/api/v1/sites/{SITE}/deployment"))
    assert_unavailable(c.get("/api/v1/positions", params={"site_id": SITE}))
    health = c.get("/api/v1/health")
    assert health.status_code == 200 and health.json()["status"] == "ok"  # liveness: the process is fine
    ready = c.get("/api/v1/ready")
    assert ready.status_code == 503 and any(r.startswith("database") for r in ready.json()["reasons"])
    # The stream needs no database: a client with a key seen before still connects.
    with connect(f"{server.ws_url}/api/v1/stream?site_id={SITE}&token={server.admin_key}") as ws:
        assert json.loads(ws.recv(timeout=10))["type"] == "hello"

    own_postgres.start()
    wait_for(lambda: c.get("/api/v1/ready").status_code == 200, what="ready again")
    last = uwb_report(doc, TAG, 6, 6, timestamp=time.time())
    assert c.post("/api/v1/measurements/uwb", json=last).status_code == 202
    wait_for(lambda: c.get(f"/api/v1/tags/{TAG}/position").json().get("x_m", 0) > 5.5, what="the new fix")
    reports, fixed = fixes_for_every_report(own_postgres.url)
    assert reports == 2 and fixed == 2  # the refused report was not half-stored; both others have fixes
    c.close()


def test_a_frozen_database_never_hangs_the_server(server, own_postgres):
    c = httpx.Client(base_url=server.base_url, headers=server.headers, timeout=60)
    doc = square_room_deployment(SITE, tag_ids=(TAG,))
    assert c.put(f"/api/v1/sites/{SITE}/deployment", json=doc).status_code == 200
    acknowledged = 0
    for i in range(5):
        r = c.post("/api/v1/measurements/uwb", json=uwb_report(doc, TAG, 2 + i, 4, timestamp=time.time()))
        acknowledged += r.status_code == 202

    own_postgres.freeze()
    try:
        # Many requests at once, more than the database pool holds: every one is answered.
        def post(i):
            with httpx.Client(base_url=server.base_url, headers=server.headers, timeout=60) as each:
                return each.post("/api/v1/measurements/uwb", json=uwb_report(doc, TAG, 3, 3, timestamp=time.time()))

        with ThreadPoolExecutor(40) as pool:
            answers = list(pool.map(post, range(40)))
        for answer in answers:
            assert_unavailable(answer)
        assert c.get("/api/v1/health").status_code == 200
        assert c.get("/api/v1/ready").status_code == 503
        # New websocket connects are not stuck behind the blocked requests.
        with connect(f"{server.ws_url}/api/v1/stream?site_id={SITE}&token={server.admin_key}",
                     open_timeout=10) as ws:
            assert json.loads(ws.recv(timeout=10))["type"] == "hello"
    finally:
        own_postgres.thaw()

    wait_for(lambda: c.get("/api/v1/ready").status_code == 200, what="ready after the thaw")
    r = c.post("/api/v1/measurements/uwb", json=uwb_report(doc, TAG, 8, 8, timestamp=time.time()))
    assert r.status_code == 202
    acknowledged += 1
    wait_for(lambda: fixes_for_every_report(own_postgres.url) == (acknowledged, acknowledged),
             what="a fix for every acknowledged report")
    c.close()
