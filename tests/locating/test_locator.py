"""The locator while reports keep coming: the engine sees one batch at a time, every report is
stored once and in order, fixes are published in the order stored, and ``drain`` waits for the
last store."""

from __future__ import annotations

import asyncio
import threading
import time

from app.locating.engine import Engine, EngineSettings, LocateResult
from app.locating.locator import Locator
from app.locating.reports import RangeReading, UwbReport
from app.locating.site_model import SiteModel
from tests.factories import ranges_for, square_room_deployment

STORE_S = 0.05


class SlowStore:
    """A ReportStore whose writes take ``STORE_S`` (a database round trip), recording what
    each store held."""

    def __init__(self):
        self.stored: list[list[float]] = []  # each store's report timestamps
        self.lock = threading.Lock()
        self.active = 0
        self.overlapping_stores = 0

    def store(self, batch, result: LocateResult) -> LocateResult:
        with self.lock:
            self.active += 1
            self.overlapping_stores += self.active > 1
        time.sleep(STORE_S)
        with self.lock:
            self.active -= 1
        self.stored.append([r.timestamp_s for r in batch])
        return result

    def newest_ids(self):
        return {}

    def unlocated(self, **_):
        return []

    def zone_states(self, tag_ids):
        return {}


class TimedEngine(Engine):
    """The real engine, noting whether two calls ever ran at once."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.concurrent = 0
        self._running = threading.Lock()

    def locate(self, batch):
        if not self._running.acquire(blocking=False):
            self.concurrent += 1
            self._running.acquire()
        try:
            return super().locate(batch)
        finally:
            self._running.release()


def test_reports_arriving_while_a_batch_is_stored_go_out_once_and_in_order():
    doc = square_room_deployment("pipe")
    model = SiteModel.from_deployment(doc)
    engine = TimedEngine(lambda site_id: model, EngineSettings(method="uwb"))
    store = SlowStore()
    published: list[float] = []

    async def publish(fixes, events):
        published.extend(f["timestamp"] for f in fixes)

    async def run():
        locator = Locator(engine, reports=store, publish=publish)
        locator.start()
        for k in range(30):
            ranges = tuple(RangeReading(r["anchor_id"], r["distance_m"]) for r in ranges_for(doc, 2.0 + 0.1 * k, 3.0))
            await locator.submit([UwbReport("pipe", "pipe-t1", 100.0 + k, ranges)])
            await asyncio.sleep(0.01)  # reports keep coming while a batch is stored
        await asyncio.wait_for(locator.drain(), timeout=30)
        done = len(store.stored)
        await locator.stop()
        return done

    stored_at_drain = asyncio.run(run())
    timestamps = [t for batch in store.stored for t in batch]
    assert timestamps == [100.0 + k for k in range(30)]  # every report stored once, in order
    assert stored_at_drain == len(store.stored)  # drain waited for the last store
    assert published == timestamps  # published in the order stored
    assert engine.concurrent == 0 and store.overlapping_stores == 0
    assert 3 <= len(store.stored) < 30  # reports that came during a store were batched together
