"""MQTT in and out (CONTRACT §8) against a real Mosquitto: the same validation, storage and
deduplication as HTTP, refusals on the errors topic, fixes and zone events published,
nothing the broker delivered lost when the server is killed, reconnection after the broker
restarts."""

from __future__ import annotations

import random
import threading
import time
import uuid

import httpx
import pytest
from sqlalchemy import create_engine, func, select

from app.storage.models import Position, UwbMeasurement
from tests.conftest import ServerProcess, drain, make_key, start_server
from tests.factories import ranges_for, rss_for, square_room_deployment, uwb_report


def wait_until(predicate, timeout_s: float = 20.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"{what} not met within {timeout_s} s")


@pytest.fixture
def mqtt_server(database_url, broker, prefix):
    namespace = f"ns-{uuid.uuid4().hex[:8]}"
    server, thread, live = start_server(database_url, mqtt_url=f"mqtt://{broker[0]}:{broker[1]}",
                                        mqtt_topic_prefix=prefix, namespace=namespace)
    bridge = live.services.mqtt
    wait_until(lambda: bridge.ingest is not None and bridge.ingest.connected.is_set(), what="the MQTT subscription")
    yield live
    server.should_exit = True
    thread.join(timeout=20)


def test_reports_over_mqtt_are_stored_located_and_published(mqtt_server, listener, prefix, site_id):
    live = mqtt_server
    c = httpx.Client(base_url=live.base_url, headers=live.headers, timeout=10)
    doc = square_room_deployment(site_id)
    assert c.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    assert c.put(f"/api/v1/sites/{site_id}/settings", json={"zone_dwell_s": 0.0}).status_code == 200  # one fix counts
    tag = f"{site_id}-t1"
    listener.subscribe(f"{prefix}/{site_id}/positions/#", f"{prefix}/{site_id}/zones/#", f"{prefix}/{site_id}/errors")

    # The topic names the site: a report need not.
    west = {"tag_id": tag, "timestamp": 100.0, "ranges": ranges_for(doc, 2.0, 5.0)}
    east = {"tag_id": tag, "timestamp": 101.0, "ranges": ranges_for(doc, 8.0, 5.0), "gateway_id": "gw-m", "seq": 1}
    listener.publish(f"{prefix}/{site_id}/uwb", [west, east])
    got = listener.collect(lambda seen: sum("/zones/" in t for t, _ in seen) >= 3 and
                           sum("/positions/" in t for t, _ in seen) >= 2)
    fixes = [body for topic, body in got if topic == f"{prefix}/{site_id}/positions/{tag}"]
    assert [f["timestamp"] for f in fixes] == [100.0, 101.0] and fixes[0]["method"] == "uwb"
    assert set(fixes[0]) >= {"tag_id", "site_id", "floor", "x_m", "y_m", "accuracy_m", "method", "zone_id"}
    events = [(topic.split("/")[-2], body["event"]) for topic, body in got if "/zones/" in topic]
    assert events == [("west", "enter"), ("west", "exit"), ("east", "enter")]

    # Refused: the reason on the errors topic, naming the field; nothing stored.
    bad = {"tag_id": tag, "timestamp": 102.0, "gateway_id": "gw-m", "seq": 2,
           "ranges": [{**ranges_for(doc, 3, 3)[0], "distance_m": -1.0}]}
    listener.publish(f"{prefix}/{site_id}/uwb", bad)
    topic, refusal = listener.collect(lambda seen: any(t.endswith("/errors") for t, _ in seen))[-1]
    assert topic == f"{prefix}/{site_id}/errors"
    assert refusal["topic"] == f"{prefix}/{site_id}/uwb" and refusal["gateway_id"] == "gw-m" and refusal["seq"] == 2
    assert refusal["errors"][0]["field"] == "ranges[0].distance_m"
    other_site = {**west, "site_id": "somewhere-else", "timestamp": 103.0}
    listener.publish(f"{prefix}/{site_id}/uwb", other_site)
    _, refusal = listener.collect(lambda seen: any(t.endswith("/errors") for t, _ in seen))[-1]
    assert refusal["errors"][0]["field"] == "site_id" and site_id in refusal["errors"][0]["message"]
    listener.publish(f"{prefix}/{site_id}/uwb", b"{not json")
    _, refusal = listener.collect(lambda seen: any(t.endswith("/errors") for t, _ in seen))[-1]
    assert refusal["errors"][0]["field"] == "body" and refusal["gateway_id"] is None

    # The same (gateway_id, seq) over HTTP is a duplicate of the MQTT one; WiFi scans come in too.
    again = c.post("/api/v1/measurements/uwb", json={**east, "site_id": site_id})
    assert again.json()["duplicates"] == 1
    listener.publish(f"{prefix}/{site_id}/wifi", {"tag_id": f"{site_id}-w", "timestamp": 104.0,
                                                  "rss": rss_for(doc, 5.0, 5.0)})
    wait_until(lambda: c.get("/api/v1/positions", params={"tag_id": tag}).json()["positions"] != [], what="fixes")
    drain(live)
    history = c.get("/api/v1/positions", params={"tag_id": tag}).json()["positions"]
    assert [p["timestamp"] for p in history] == [100.0, 101.0]
    ingest = live.services.mqtt.ingest
    wait_until(lambda: ingest.stored == 3, what="the WiFi scan stored too")
    assert ingest.refused == 3
    c.close()


class SteadyPublisher(threading.Thread):
    """Publishes one report per message, QoS 1, each with its own (gateway_id, seq)."""

    def __init__(self, listener, topic: str, doc: dict, tag: str, n: int):
        super().__init__(daemon=True)
        self.listener, self.topic, self.doc, self.tag, self.n = listener, topic, doc, tag, n

    def run(self) -> None:
        for seq in range(1, self.n + 1):
            report = {"tag_id": self.tag, "timestamp": 1000.0 + seq * 0.1, "gateway_id": "gw-kill", "seq": seq,
                      "ranges": ranges_for(self.doc, 1 + (seq % 80) / 10, 2 + (seq % 6))}
            self.listener.publish(self.topic, report)  # returns once the broker has it (PUBACK)
            time.sleep(0.004)


def test_sigkill_mid_stream_loses_nothing_the_broker_delivered(fresh_database_url, broker, listener, prefix,
                                                                tmp_path):
    site = "mqtt-kill"
    key = make_key(fresh_database_url, scope="admin")
    env = {"LOCUS_MQTT_URL": f"mqtt://{broker[0]}:{broker[1]}", "LOCUS_MQTT_TOPIC_PREFIX": prefix,
           "LOCUS_NAMESPACE": f"ns-{uuid.uuid4().hex[:8]}"}
    server = ServerProcess(fresh_database_url, tmp_path / "server.log", env=env).start()
    doc = square_room_deployment(site, tag_ids=(f"{site}-t",))
    assert httpx.put(f"{server.base_url}/api/v1/sites/{site}/deployment", json=doc,
                     headers={"Authorization": f"Bearer {key}"}, timeout=30).status_code == 200
    engine = create_engine(fresh_database_url)

    def stored() -> int:
        with engine.connect() as connection:
            return connection.scalar(select(func.count()).select_from(UwbMeasurement))

    wait_until(lambda: "takes MQTT reports" in server.log and "MQTT connected" in server.log, what="subscription")
    n = 800
    publisher = SteadyPublisher(listener, f"{prefix}/{site}/uwb", doc, f"{site}-t", n)
    publisher.start()
    rng = random.Random(5)
    try:
        for _ in range(3):
            time.sleep(rng.uniform(0.6, 1.4))
            server.kill()
            time.sleep(rng.uniform(0.0, 0.5))  # the broker keeps the session's messages meanwhile
            server.start()
        publisher.join(timeout=120)
        wait_until(lambda: stored() == n, timeout_s=120, what=f"all {n} delivered reports stored")
        wait_until(lambda: _unlocated(engine) == 0, timeout_s=120, what="a fix for each")
    finally:
        server.stop()
    with engine.connect() as connection:
        seqs = [s for (s,) in connection.execute(select(UwbMeasurement.seq))]
        fixes = dict(connection.execute(select(Position.report_id, func.count()).group_by(Position.report_id)).all())
    engine.dispose()
    assert sorted(seqs) == list(range(1, n + 1))  # every message once: none lost, none doubled
    assert len(fixes) == n and set(fixes.values()) == {1}


def _unlocated(engine) -> int:
    with engine.connect() as connection:
        return connection.scalar(select(func.count()).select_from(UwbMeasurement)
                                 .where(UwbMeasurement.located_at.is_(None)))


def test_the_bridge_reconnects_when_the_broker_comes_back(database_url, own_mosquitto, prefix, site_id):
    from tests.mqtt.conftest import Listener

    server, thread, live = start_server(database_url, mqtt_url=f"mqtt://127.0.0.1:{own_mosquitto.port}",
                                        mqtt_topic_prefix=prefix, namespace=f"ns-{uuid.uuid4().hex[:8]}")
    try:
        bridge = live.services.mqtt
        wait_until(lambda: bridge.ingest is not None and bridge.ingest.connected.is_set(), what="subscription")
        c = httpx.Client(base_url=live.base_url, headers=live.headers, timeout=10)
        doc = square_room_deployment(site_id)
        assert c.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
        assert c.get("/api/v1/ready").status_code == 200

        own_mosquitto.stop()
        wait_until(lambda: not bridge.publisher.connected.is_set(), what="the bridge noticing")
        ready = c.get("/api/v1/ready")
        assert ready.status_code == 503 and any("mqtt" in r for r in ready.json()["reasons"])
        own_mosquitto.start()
        wait_until(lambda: bridge.ingest.connected.is_set() and bridge.publisher.connected.is_set(), timeout_s=60,
                   what="reconnection")
        sender = Listener("127.0.0.1", own_mosquitto.port)
        try:
            sender.publish(f"{prefix}/{site_id}/uwb", uwb_report(doc, f"{site_id}-t1", 4, 4, timestamp=50.0))
            wait_until(lambda: c.get(f"/api/v1/tags/{site_id}-t1/position").status_code == 200, what="the fix")
        finally:
            sender.close()
        assert c.get("/api/v1/ready").status_code == 200
        c.close()
    finally:
        server.should_exit = True
        thread.join(timeout=20)
