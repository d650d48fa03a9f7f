"""Beyond one process (issue 14): ingestion and locating apart, connected by NATS JetStream,
partitioned by tag. Real processes, the machine's NATS, a PostgreSQL schema of their own."""

from __future__ import annotations

import json
import os
import socket
import threading
import time
import uuid

import httpx
import pytest
from sqlalchemy import create_engine, func, select
from websockets.sync.client import connect

from app.broker.partitions import partition_of
from app.storage.models import Position, UwbMeasurement
from tests.conftest import ServerProcess, make_key
from tests.factories import ranges_for, square_room_deployment

NATS = ("127.0.0.1", 4222)


@pytest.fixture
def nats_url():
    try:
        with socket.create_connection(NATS, timeout=2):
            pass
    except OSError:
        if os.environ.get("CI"):
            pytest.fail("NATS unreachable at 127.0.0.1:4222")
        pytest.skip("NATS unreachable at 127.0.0.1:4222")
    return f"nats://{NATS[0]}:{NATS[1]}"


@pytest.fixture
def installation(postgres_schema_url, nats_url, tmp_path):
    """Start processes of one installation (its own namespace on the shared NATS)."""
    namespace = f"test{uuid.uuid4().hex[:8]}"
    env = {"LOCUS_BROKER_URL": nats_url, "LOCUS_NAMESPACE": namespace, "LOCUS_PARTITIONS": "4",
           "LOCUS_PARTITION_LEASE_S": "3", "LOCUS_RECOVERY_SWEEP_S": "5"}
    processes: list[ServerProcess] = []

    def start(role: str) -> ServerProcess:
        process = ServerProcess(postgres_schema_url, tmp_path / f"{role}-{len(processes)}.log", env=env, role=role)
        processes.append(process.start())
        return process

    key = make_key(postgres_schema_url, scope="admin")
    yield start, key, postgres_schema_url
    for process in processes:
        process.stop()


def walk(doc: dict, tag: str, start_s: float) -> list[dict]:
    """West -> east -> west through the doorway of the square room, 10 reports a second."""
    xs = [2.0 + 0.1 * k for k in range(61)] + [8.0 - 0.1 * k for k in range(1, 61)]
    return [{"tag_id": tag, "site_id": doc["site"]["id"], "timestamp": start_s + 0.1 * k, "gateway_id": f"gw-{tag}",
             "seq": k, "ranges": ranges_for(doc, x, 5.0)} for k, x in enumerate(xs)]


def test_a_tag_posted_round_robin_to_two_ingesters_is_located_by_one_tracker(installation):
    start, key, db_url = installation
    ingesters = [start("ingest"), start("ingest")]
    locators = [start("locate"), start("locate")]
    headers = {"Authorization": f"Bearer {key}"}
    site = f"scale-{uuid.uuid4().hex[:6]}"
    doc = square_room_deployment(site, tag_ids=(f"{site}-walker",))
    assert httpx.put(f"{ingesters[0].base_url}/api/v1/sites/{site}/deployment", json=doc, headers=headers,
                     timeout=30).status_code == 200
    frames: dict[int, list] = {0: [], 1: []}
    ready = threading.Barrier(3)

    def listen(k: int) -> None:
        with connect(f"ws://127.0.0.1:{ingesters[k].port}/api/v1/stream?site_id={site}&token={key}") as ws:
            ws.recv(timeout=10)
            ready.wait()
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                try:
                    frames[k].append(json.loads(ws.recv(timeout=1)))
                except TimeoutError:
                    if len([f for f in frames[k] if f["type"] == "zone_event"]) >= 5 and \
                            sum(len(f.get("positions", [])) for f in frames[k]) >= 121:
                        return

    listeners = [threading.Thread(target=listen, args=(k,)) for k in (0, 1)]
    for listener in listeners:
        listener.start()
    ready.wait(timeout=30)
    reports = walk(doc, f"{site}-walker", time.time() - 20)
    clients = [httpx.Client(base_url=i.base_url, headers=headers, timeout=30) for i in ingesters]
    for k, report in enumerate(reports):  # in order, alternating between the two ingesters
        assert clients[k % 2].post("/api/v1/measurements/uwb", json=report).status_code == 202
    for listener in listeners:
        listener.join(timeout=90)
    engine = create_engine(db_url)
    with engine.connect() as c:
        fixes = dict(c.execute(select(Position.report_id, func.count()).where(  # this site's alone: the schema is shared
                Position.site_id == site, Position.report_kind == "uwb").group_by(Position.report_id)).all())
    engine.dispose()
    assert len(fixes) == len(reports) and set(fixes.values()) == {1}
    for k in (0, 1):  # every process's websocket clients see every fix and every event
        seen = sorted(p["timestamp"] for f in frames[k] if f["type"] == "positions" for p in f["positions"])
        # timestamps are kept to the microsecond (the database column), not to the last bit of a float
        assert seen == pytest.approx(sorted(r["timestamp"] for r in reports), abs=1e-6), k
        events = [(f["event"], f["zone_id"]) for f in frames[k] if f["type"] == "zone_event"]
        assert events == [("enter", "west"), ("exit", "west"), ("enter", "east"), ("exit", "east"),
                          ("enter", "west")], k
    # The four partitions were shared between the two locators, and one of them held the tag's.
    shares = [json.loads([line for line in locator.log.splitlines() if "partitions held:" in line][-1]
                         .split("held: ")[1].split(" (")[0]) for locator in locators]
    assert sorted(shares[0] + shares[1]) == [0, 1, 2, 3] and all(shares), shares
    assert sum(partition_of(f"{site}-walker", 4) in share for share in shares) == 1
    for client in clients:
        client.close()


def test_killing_a_locator_moves_its_partitions_and_loses_no_fix(installation):
    start, key, db_url = installation
    ingester = start("ingest")
    locators = [start("locate"), start("locate")]
    headers = {"Authorization": f"Bearer {key}"}
    site = f"kill-{uuid.uuid4().hex[:6]}"
    tags = [f"{site}-t{i}" for i in range(12)]  # spread over every partition
    doc = square_room_deployment(site, tag_ids=tuple(tags))
    assert httpx.put(f"{ingester.base_url}/api/v1/sites/{site}/deployment", json=doc, headers=headers,
                     timeout=30).status_code == 200
    time.sleep(4)  # both locators hold their share
    acknowledged: list[int] = []
    stop = threading.Event()

    def post() -> None:
        seq = 0
        with httpx.Client(base_url=ingester.base_url, headers=headers, timeout=30) as c:
            while not stop.is_set():
                body = [{"tag_id": tag, "site_id": site, "timestamp": time.time(), "gateway_id": "gw-k", "seq": seq + i,
                         "ranges": ranges_for(doc, 1 + (seq % 80) / 10, 2 + i % 6)} for i, tag in enumerate(tags)]
                if c.post("/api/v1/measurements/uwb", json=body).status_code == 202:
                    acknowledged.extend(range(seq, seq + len(tags)))
                seq += len(tags)
                time.sleep(0.05)

    poster = threading.Thread(target=post)
    poster.start()
    time.sleep(3)
    locators[0].kill()  # mid-stream: its partitions and its unacknowledged batch move on
    time.sleep(8)
    stop.set()
    poster.join(timeout=30)
    engine = create_engine(db_url)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        with engine.connect() as c:
            left = c.scalar(select(func.count()).select_from(UwbMeasurement).where(
                    UwbMeasurement.site_id == site, UwbMeasurement.located_at.is_(None)))
        if left == 0:
            break
        time.sleep(0.5)
    with engine.connect() as c:
        stored = {seq: rid for rid, seq in c.execute(select(UwbMeasurement.id, UwbMeasurement.seq).where(
            UwbMeasurement.site_id == site)).all()}
        fixes = dict(c.execute(select(Position.report_id, func.count()).where(  # this site's alone: the schema is shared
                Position.site_id == site, Position.report_kind == "uwb").group_by(Position.report_id)).all())
    engine.dispose()
    assert len(acknowledged) > 200
    assert set(acknowledged) <= set(stored)
    assert {stored[s] for s in acknowledged} <= set(fixes), "an acknowledged report has no fix"
    assert set(fixes.values()) == {1}, "a report was located twice into the positions"
    held_lines = [line for line in locators[1].log.splitlines() if "partitions held:" in line]
    assert len(held_lines) >= 2 and "partitions held: [0, 1, 2, 3]" in held_lines[-1], held_lines  # it took them all
