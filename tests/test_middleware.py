"""What every answer goes through: request ids, a JSON 500 for the unexpected, security headers."""

from __future__ import annotations

import logging
import threading
import time

import httpx
import pytest
import uvicorn

from app.config import Settings
from app.main import create_app
from tests.conftest import free_port


@pytest.fixture
def failing_server(tmp_path):
    """A real server with one extra route that fails the way a bug would."""
    app = create_app(Settings(database_url=f"sqlite:///{tmp_path / 'm.db'}", auth="off"))

    @app.get("/api/v1/boom")
    def boom():
        raise ZeroDivisionError("a bug")

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            httpx.get(f"{base}/api/v1/health", timeout=1)
            break
        except httpx.HTTPError:
            time.sleep(0.05)
    yield base
    server.should_exit = True
    thread.join(timeout=10)


def test_an_unexpected_error_is_a_json_500_with_the_request_id_in_the_log(failing_server, caplog):
    with caplog.at_level(logging.ERROR, logger="locus.http"):
        with httpx.Client(base_url=failing_server, limits=httpx.Limits(max_connections=1)) as c:
            r = c.get("/api/v1/boom")
            assert r.status_code == 500 and r.headers["content-type"] == "application/json"
            request_id = r.json()["request_id"]
            assert r.headers["x-request-id"] == request_id and request_id in r.json()["detail"]
            assert "ZeroDivisionError" not in r.text  # the client learns nothing of the inside
            assert c.get("/api/v1/health").status_code == 200  # and the connection goes on
    logged = [rec for rec in caplog.records if request_id in rec.getMessage()]
    assert logged and logged[0].exc_info and logged[0].exc_info[0] is ZeroDivisionError


def test_a_proxys_request_id_is_kept_and_a_silly_one_replaced(failing_server):
    assert httpx.get(f"{failing_server}/api/v1/health", headers={"X-Request-ID": "edge-42"}).headers[
        "x-request-id"] == "edge-42"
    replaced = httpx.get(f"{failing_server}/api/v1/health", headers={"X-Request-ID": "<script>" * 20})
    assert replaced.headers["x-request-id"] != "<script>" * 20 and len(replaced.headers["x-request-id"]) == 16


def test_security_headers_on_every_answer(failing_server):
    api = httpx.get(f"{failing_server}/api/v1/health")
    page = httpx.get(f"{failing_server}/")
    missing = httpx.get(f"{failing_server}/no/such/page")
    for answer in (api, page, missing):
        assert answer.headers["x-content-type-options"] == "nosniff"
        assert answer.headers["x-frame-options"] == "DENY"
        assert "frame-ancestors 'none'" in answer.headers["content-security-policy"]
        assert answer.headers["referrer-policy"] == "no-referrer"
    assert "sandbox" in api.headers["content-security-policy"] and api.headers["cache-control"] == "no-store"
    assert "script-src 'self'" in page.headers["content-security-policy"]
    assert missing.status_code == 404 and set(missing.json()) == {"detail", "errors"}
