"""The websocket stream: reports posted over HTTP come back as position frames, filtered."""

from __future__ import annotations

import json
import time

import httpx
import pytest
from websockets.sync.client import connect

from tests.conftest import start_server
from tests.factories import square_room_deployment, uwb_report


def receive_until(ws, predicate, timeout_s=10.0):
    frames = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            frame = json.loads(ws.recv(timeout=max(0.05, deadline - time.monotonic())))
        except TimeoutError:
            break
        frames.append(frame)
        if predicate(frames):
            return frames
    raise AssertionError(f"condition not met; got {frames}")


def positions_of(frames):
    return [p for f in frames if f["type"] == "positions" for p in f["positions"]]


def test_posted_reports_arrive_over_the_websocket(client, live_server, site_id):
    doc = square_room_deployment(site_id)
    client.put(f"/api/v1/sites/{site_id}/deployment", json=doc)
    tag = f"{site_id}-ws"
    with connect(f"{live_server.ws_url}/api/v1/stream?site_id={site_id}") as ws, \
         connect(f"{live_server.ws_url}/api/v1/stream?site_id=elsewhere&token={live_server.admin_key}") as other:
        ws.send(json.dumps({"type": "auth", "token": live_server.admin_key}))  # the key as a first message
        assert json.loads(ws.recv(timeout=5))["type"] == "hello"
        assert json.loads(other.recv(timeout=5))["type"] == "hello"
        body = [uwb_report(doc, tag, 2.0 + 0.5 * i, 5.0, timestamp=50.0 + i) for i in range(12)]
        started = time.monotonic()
        assert client.post("/api/v1/measurements/uwb", json=body).status_code == 202
        frames = receive_until(ws, lambda fs: len(positions_of(fs)) >= 12)
        latency_s = time.monotonic() - started
        fixes = positions_of(frames)
        assert [f["timestamp"] for f in fixes] == [50.0 + i for i in range(12)]
        assert all(f["site_id"] == site_id and f["method"] == "uwb" for f in fixes)
        # Twelve reports from one request share frames rather than one frame each.
        assert len([f for f in frames if f["type"] == "positions"]) < 12
        print(f"post -> websocket latency {latency_s * 1000:.1f} ms")
        with pytest.raises(TimeoutError):
            other.recv(timeout=0.5)  # the filter keeps other sites' fixes away


def test_zone_events_and_tag_filter(client, live_server, site_id):
    doc = square_room_deployment(site_id)
    client.put(f"/api/v1/sites/{site_id}/deployment", json=doc)
    tag = f"{site_id}-z"
    with connect(f"{live_server.ws_url}/api/v1/stream?tag_id={tag}&token={live_server.admin_key}") as ws:
        ws.recv(timeout=5)
        # A zone change counts once it lasted LOCUS_ZONE_DWELL_S (1 s): three fixes in each room.
        body = [uwb_report(doc, f"{site_id}-other", 8.0, 8.0, timestamp=1.0)]
        body += [uwb_report(doc, tag, 2.0, 5.0, timestamp=t) for t in (1.0, 1.5, 2.5)]
        body += [uwb_report(doc, tag, 8.0, 5.0, timestamp=t) for t in (3.0, 3.5, 4.5)]
        client.post("/api/v1/measurements/uwb", json=body)
        frames = receive_until(ws, lambda fs: sum(f["type"] == "zone_event" for f in fs) >= 3)
        events = [(f["event"], f["zone_id"], f["timestamp"]) for f in frames if f["type"] == "zone_event"]
        assert events == [("enter", "west", 1.0), ("exit", "west", 3.0), ("enter", "east", 3.0)]
        assert {p["tag_id"] for p in positions_of(frames)} == {tag}


def test_redis_fans_out_between_workers(postgres_schema_url):
    """Two server processes' worth of app on one PostgreSQL: a client on B sees A's fixes."""
    redis = pytest.importorskip("redis")
    try:
        redis.Redis(host="127.0.0.1", port=6379, socket_connect_timeout=2).ping()
    except redis.exceptions.ConnectionError:
        import os

        if os.environ.get("CI"):
            pytest.fail("Redis unreachable at 127.0.0.1:6379")
        pytest.skip("Redis unreachable")
    channel_url = "redis://127.0.0.1:6379/0"
    a = start_server(postgres_schema_url, redis_url=channel_url)
    b = start_server(postgres_schema_url, redis_url=channel_url)
    try:
        site = f"redis-{int(time.time() * 1000)}"
        doc = square_room_deployment(site)
        with httpx.Client(base_url=a[2].base_url, headers=a[2].headers) as ca:
            assert ca.put(f"/api/v1/sites/{site}/deployment", json=doc).status_code == 200
            with connect(f"{b[2].ws_url}/api/v1/stream?site_id={site}&token={b[2].admin_key}") as ws:
                ws.recv(timeout=5)
                ca.post("/api/v1/measurements/uwb", json=uwb_report(doc, f"{site}-t", 4.0, 4.0, timestamp=9.0))
                frames = receive_until(ws, lambda fs: len(positions_of(fs)) >= 1)
                assert positions_of(frames)[0]["tag_id"] == f"{site}-t"
    finally:
        for server, thread, _ in (a, b):
            server.should_exit = True
            thread.join(timeout=10)


def test_installations_sharing_a_redis_keep_to_their_own_namespace(postgres_schema_url, tmp_path):
    """Two installations on one Redis (LOCUS_NAMESPACE differs): neither sees the other's fixes."""
    redis = pytest.importorskip("redis")
    try:
        redis.Redis(host="127.0.0.1", port=6379, socket_connect_timeout=2).ping()
    except redis.exceptions.ConnectionError:
        import os

        if os.environ.get("CI"):
            pytest.fail("Redis unreachable at 127.0.0.1:6379")
        pytest.skip("Redis unreachable")
    url = "redis://127.0.0.1:6379/0"
    ours = start_server(postgres_schema_url, redis_url=url, namespace=f"ns-a-{time.time_ns()}")
    theirs = start_server(f"sqlite:///{tmp_path / 'theirs.db'}", redis_url=url, namespace=f"ns-b-{time.time_ns()}")
    try:
        site = f"ns-{int(time.time() * 1000)}"
        doc = square_room_deployment(site)
        with httpx.Client(base_url=ours[2].base_url, headers=ours[2].headers) as c:
            assert c.put(f"/api/v1/sites/{site}/deployment", json=doc).status_code == 200
            with connect(f"{theirs[2].ws_url}/api/v1/stream?token={theirs[2].admin_key}") as other, \
                 connect(f"{ours[2].ws_url}/api/v1/stream?site_id={site}&token={ours[2].admin_key}") as mine:
                other.recv(timeout=5)
                mine.recv(timeout=5)
                c.post("/api/v1/measurements/uwb", json=uwb_report(doc, f"{site}-t", 4.0, 4.0, timestamp=9.0))
                assert positions_of(receive_until(mine, lambda fs: len(positions_of(fs)) >= 1))
                with pytest.raises(TimeoutError):
                    other.recv(timeout=1.0)
    finally:
        for server, thread, _ in (ours, theirs):
            server.should_exit = True
            thread.join(timeout=10)


@pytest.mark.parametrize("compression", [False, True])
def test_frames_are_compressed_only_when_asked(database_url, compression):
    """permessage-deflate compresses every frame once per client: off unless
    LOCUS_STREAM_COMPRESSION asks for it (the client below offers it either way)."""
    server, thread, live = start_server(database_url, **({"stream_compression": True} if compression else {}))
    try:
        with connect(f"{live.ws_url}/api/v1/stream?token={live.admin_key}") as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "hello"
            offered = ws.request.headers.get("Sec-WebSocket-Extensions") or ""
            accepted = ws.response.headers.get("Sec-WebSocket-Extensions") or ""
        assert "permessage-deflate" in offered
        assert ("permessage-deflate" in accepted) is compression
    finally:
        server.should_exit = True
        thread.join(timeout=10)
