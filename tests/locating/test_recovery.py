"""Every acknowledged report gets its fix, exactly once, however often the server is killed.

A real ``locus serve`` process takes a steady stream of reports and is SIGKILLed again and
again (mid-request, mid-batch, once right after it restarted); after the last restart, the
database must hold every acknowledged report once and exactly one fix for each of them (and
for every report stored at all: one committed just before a kill, whose 202 never arrived,
gets its fix too).
"""

from __future__ import annotations

import random
import threading
import time

import httpx
from sqlalchemy import create_engine, func, select

from app.storage.models import Position, UwbMeasurement
from tests.conftest import ServerProcess, make_key
from tests.factories import ranges_for, square_room_deployment

SITE = "crashy"
TAGS = [f"crashy-t{i}" for i in range(4)]


class Poster(threading.Thread):
    """Posts batches of 1-12 reports, each with a unique (gateway_id, seq), and remembers which
    the server acknowledged; a batch whose answer never came is posted again after the restart
    (as a gateway does), so some arrive twice and must be deduplicated."""

    def __init__(self, server: ServerProcess, key: str, doc: dict):
        super().__init__(daemon=True)
        self.server, self.doc = server, doc
        self.headers = {"Authorization": f"Bearer {key}"}
        self.acknowledged: set[tuple[str, int]] = set()
        self.stop = threading.Event()
        self.seq = 0
        self.unanswered: list[list[dict]] = []
        self.rng = random.Random(7)

    def batch(self) -> list[dict]:
        out = []
        for _ in range(self.rng.randint(1, 12)):
            self.seq += 1
            tag = TAGS[self.seq % len(TAGS)]
            x_m, y_m = 1.0 + (self.seq % 80) / 10.0, 2.0 + (self.seq % 7)
            out.append({"tag_id": tag, "site_id": SITE, "timestamp": time.time(), "gateway_id": "gw-crash",
                        "seq": self.seq, "ranges": ranges_for(self.doc, x_m, y_m)})
        return out

    def post(self, client: httpx.Client, body: list[dict]) -> bool:
        try:
            r = client.post("/api/v1/measurements/uwb", json=body, headers=self.headers)
        except httpx.HTTPError:
            return False
        if r.status_code != 202:
            return False
        self.acknowledged.update((b["gateway_id"], b["seq"]) for b in body)
        return True

    def run(self) -> None:
        with httpx.Client(base_url=self.server.base_url, timeout=5) as client:
            while not self.stop.is_set():
                retry, self.unanswered = self.unanswered, []
                for body in retry + [self.batch()]:
                    if not self.post(client, body):
                        self.unanswered.append(body)
                        time.sleep(0.05)
                time.sleep(0.005)


def wait_until_all_located(engine, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with engine.connect() as c:
            left = c.scalar(select(func.count()).select_from(UwbMeasurement).where(UwbMeasurement.located_at.is_(None)))
        if left == 0:
            return
        time.sleep(0.5)
    raise AssertionError(f"{left} stored reports still have no fix")


def test_sigkill_during_ingestion_loses_no_fix_and_doubles_none(fresh_database_url, tmp_path):
    key = make_key(fresh_database_url, scope="admin")
    server = ServerProcess(fresh_database_url, tmp_path / "server.log").start()
    doc = square_room_deployment(SITE, tag_ids=TAGS)
    assert httpx.put(f"{server.base_url}/api/v1/sites/{SITE}/deployment", json=doc,
                     headers={"Authorization": f"Bearer {key}"}, timeout=30).status_code == 200
    poster = Poster(server, key, doc)
    poster.start()
    rng = random.Random(11)
    kills = 6
    try:
        for k in range(kills):
            time.sleep(rng.uniform(0.8, 2.0))
            server.kill()
            server.start()
            if k == kills // 2:  # a kill while the restarted server is still recovering
                server.kill()
                server.start()
        time.sleep(1.5)
        poster.stop.set()
        poster.join(timeout=30)
        # The last unanswered batches: a gateway keeps trying until it gets its 202 (a 503 while
        # the restarted server catches up says to come back shortly).
        with httpx.Client(base_url=server.base_url, timeout=30) as client:
            for body in poster.unanswered:
                for attempt in range(30):
                    if poster.post(client, body):
                        break
                    time.sleep(1.0)
                else:
                    raise AssertionError(f"a batch was refused 30 times: {server.log[-3000:]}")
        engine = create_engine(fresh_database_url)
        wait_until_all_located(engine)
    finally:
        server.stop()

    assert len(poster.acknowledged) > 200, "too little traffic to prove anything"
    with engine.connect() as c:
        stored = c.execute(select(UwbMeasurement.id, UwbMeasurement.gateway_id, UwbMeasurement.seq)).all()
        fixes = c.execute(select(Position.report_id, func.count()).where(Position.report_kind == "uwb")
                          .group_by(Position.report_id)).all()
    engine.dispose()
    keys = [(g, s) for _, g, s in stored]
    assert len(keys) == len(set(keys)), "a report was stored twice"
    assert poster.acknowledged <= set(keys), "an acknowledged report was lost"
    fix_count = dict(fixes)
    assert {i for i, _, _ in stored} == set(fix_count), "a stored report has no fix"
    assert set(fix_count.values()) == {1}, "a report got more than one fix"
    recovered = [line for line in server.log.splitlines() if "stored reports that had no fix" in line]
    print(f"{len(poster.acknowledged)} acknowledged, {len(stored)} stored; recoveries: {recovered}")
    assert recovered  # at least one restart found reports to recover
