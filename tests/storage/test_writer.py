"""Group commit: waiting writes share one transaction; writes of a merging kind share one call;
one bad write fails alone; repeats of (gateway_id, seq) inside one insert are duplicates."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timezone

import pytest
from sqlalchemy import func, select, text

from app.ingestion import repository
from app.storage.db import Database, migrate_to_head
from app.storage.models import Site, UwbMeasurement
from app.storage.writer import GroupWriter


@pytest.fixture
def db(fresh_database_url):
    database = Database(fresh_database_url)
    migrate_to_head(database.engine)
    with database.unit_of_work() as session:
        session.add(Site(id="s", name="s", version=1))
    yield database
    database.dispose()


def _row(seq: int | None, gateway_id: str | None = "g", tag_id: str = "t") -> dict:
    now = datetime.now(timezone.utc)
    return {"site_id": "s", "tag_id": tag_id, "timestamp": now, "received_at": now, "ranges": [],
            "distances_m": None, "height_m": None, "gateway_id": gateway_id, "seq": seq}


def _hold(writer: GroupWriter) -> threading.Event:
    """Keep the writer busy in a plain write until the returned event is set, so that what is
    submitted meanwhile waits and forms the next group."""
    release, started = threading.Event(), threading.Event()

    def block(connection):
        started.set()
        release.wait(20)

    threading.Thread(target=writer.write, args=(block,), daemon=True).start()
    assert started.wait(10)
    return release


def _submit_while_held(writer: GroupWriter, calls) -> list:
    release = _hold(writer)
    with ThreadPoolExecutor(len(calls)) as pool:
        futures = []
        for call in calls:
            futures.append(pool.submit(call))
            time.sleep(0.02)  # in this order
        deadline = time.monotonic() + 10
        while writer._jobs.qsize() < len(calls) and time.monotonic() < deadline:
            time.sleep(0.01)
        release.set()
        return [f.exception(timeout=20) or f.result() for f in futures]


def test_waiting_writes_of_a_merging_kind_are_applied_in_one_call_in_order(db):
    writer = GroupWriter(db)
    calls: list[list] = []

    def apply_many(connection, payloads):
        calls.append(list(payloads))
        return [p * 10 for p in payloads]

    writer.merging("numbers", apply_many)
    try:
        results = _submit_while_held(writer, [lambda k=k: writer.write_merged("numbers", k) for k in range(6)])
    finally:
        writer.close()
    assert results == [0, 10, 20, 30, 40, 50]
    assert calls == [[0, 1, 2, 3, 4, 5]]


def test_a_bad_merged_write_fails_alone_and_its_neighbours_are_stored(db):
    writer = GroupWriter(db)

    def apply_many(connection, payloads):
        for p in payloads:
            if p == "bad":
                raise ValueError("bad payload")
            connection.execute(text("UPDATE sites SET name = :n WHERE id = 's'"), {"n": p})
        return payloads

    writer.merging("names", apply_many)
    try:
        results = _submit_while_held(writer, [lambda p=p: writer.write_merged("names", p) for p in ("a", "bad", "c")])
    finally:
        writer.close()
    assert results[0] == "a" and results[2] == "c"
    assert isinstance(results[1], ValueError)
    with db.engine.connect() as c:
        assert c.execute(text("SELECT name FROM sites WHERE id = 's'")).scalar_one() == "c"


def test_requests_stored_together_get_their_own_ids_and_a_repeat_across_them_is_a_duplicate(db):
    from app.ingestion.service import _store_reports

    writer = GroupWriter(db)
    writer.merging("reports:uwb", lambda c, payloads: _store_reports("uwb", c, payloads))
    requests = [[_row(1), _row(2)], [_row(2), _row(None, None)], [_row(3)]]  # seq 2 twice, across requests
    try:
        results = _submit_while_held(writer, [lambda r=r: writer.write_merged("reports:uwb", (r, {}, [None] * len(r)))
                                              for r in requests])
    finally:
        writer.close()
    assert [len(ids) for ids in results] == [2, 2, 1]
    assert results[1][0] is None  # the second request's seq 2 came after the first's
    stored = [i for ids in results for i in ids if i is not None]
    assert len(stored) == len(set(stored)) == 4
    with db.engine.connect() as c:
        assert c.execute(select(func.count()).select_from(UwbMeasurement)).scalar_one() == 4
        seqs = dict(c.execute(select(UwbMeasurement.id, UwbMeasurement.seq)).all())
    assert [seqs[i] for i in (results[0][0], results[0][1], results[2][0])] == [1, 2, 3]


def test_a_repeat_inside_one_insert_is_stored_once(db):
    with db.engine.begin() as c:
        ids = repository.insert_uwb(c, [_row(7), _row(7), _row(8)])
    assert ids[0] is not None and ids[1] is None and ids[2] is not None
    with db.engine.begin() as c:  # and once stored, a later repeat is a duplicate too
        assert repository.insert_uwb(c, [_row(7)]) == [None]
