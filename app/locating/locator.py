"""The consumer between ingestion and the outputs: batches reports, solves them off the event
loop, stores the fixes and hands them to the bus.

One locator per process: it is the engine's only caller, so per-tag state needs no lock, and
reports are solved in arrival order.

Every acknowledged report gets its fix, once:

- A report is stored (and acknowledged) before it is queued here; its fix is stored in the
  transaction that marks the report located (:class:`ReportStore`), and only for reports that
  were still unmarked, so nothing is stored twice even when two processes locate one report.
- At start, the reports left unlocated by a crash are located first, oldest first, from the
  database (up to the newest id at start: what arrives later comes through the queue).
- When the database fails while fixes are being stored, the batch is kept and stored again
  with backoff until it goes through, so nothing between the outage and the recovery is lost
  and the order per tag is kept.
- Every ``sweep_s``, reports that have waited unlocated for longer than ``stale_after_s`` (a
  worker that died, a batch that failed) are located.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Awaitable, Callable, Sequence
from typing import Protocol

from app import metrics
from app.locating.engine import Engine, LocateResult
from app.locating.reports import Report

log = logging.getLogger("locus.locator")


class ReportStore(Protocol):
    """Where located reports go (the server's database; see ``app.positions.repository``)."""

    def store(self, batch: Sequence[Report], result: LocateResult) -> LocateResult:
        """Mark the batch's reports located and store the fixes of those that were not yet;
        returns the part of ``result`` stored. Raises ``DatabaseUnavailable`` when it cannot."""

    def newest_ids(self) -> dict[str, int]:
        """The newest stored report id per kind ("uwb", "wifi")."""

    def unlocated(self, *, up_to: dict[str, int] | None, older_than_s: float | None, limit: int) -> list[Report]:
        """Stored reports not yet located, oldest first: with ids up to ``up_to`` per kind, or
        received more than ``older_than_s`` ago."""

    def zone_states(self, tag_ids: set[str]) -> dict[str, tuple[str, str | None, str | None]]:
        """Each tag's last stored zone state, ``{tag_id: (site_id, zone_id, floor)}``."""


class Locator:
    def __init__(
        self,
        engine: Engine,
        *,
        reports: ReportStore,
        publish: Callable[[list[dict], list[dict]], Awaitable[None]],
        batch_max: int = 2048,
        queue_reports: int = 200_000,
        sweep_s: float = 60.0,
        stale_after_s: float = 30.0,
        unavailable: tuple[type[BaseException], ...] = (),
        source=None,
    ):
        """``source``: where reports come from when not from :meth:`submit`, the partitions of
        a durable log (``app.broker.nats.PartitionSource``): batches come with the
        acknowledgements to send once their fixes are stored."""
        self.engine = engine
        self.source = source
        self._reports = reports
        self._publish = publish
        self._batch_max = batch_max
        self._sweep_s = sweep_s
        self._stale_after_s = stale_after_s
        self._unavailable = unavailable
        self._queue: asyncio.Queue[Sequence[Report]] = asyncio.Queue(maxsize=max(1, queue_reports // 64))
        self._submitted_at: deque[float] = deque()
        self._task: asyncio.Task | None = None
        self._recovered = asyncio.Event()
        self.fixes_total = 0
        self.reports_total = 0
        self.recovered_total = 0
        # Set while a batch waits for the database to come back (monotonic seconds).
        self.stalled_since: float | None = None

    async def submit(self, reports: Sequence[Report]) -> None:
        """Queue a request's reports; waits (back-pressure) when the locator is far behind."""
        if reports:
            await self._queue.put(reports)
            self._submitted_at.append(time.monotonic())
            metrics.queue_depth.inc(len(reports))

    def start(self) -> None:
        self._task = asyncio.create_task(self._run(), name="locus-locator")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass

    async def drain(self) -> None:
        """Wait until the reports left from before the start, and everything queued so far,
        have been located, stored and published."""
        await self._recovered.wait()
        await self._queue.join()

    @property
    def lag_s(self) -> float:
        """How long the oldest report still waiting here has waited."""
        return time.monotonic() - self._submitted_at[0] if self._submitted_at else 0.0

    @property
    def recovering(self) -> bool:
        return not self._recovered.is_set()

    async def _run(self) -> None:
        if self.source is not None:
            await self._run_partitions()
            return
        await self._recover_from_before_start()
        next_sweep = time.monotonic() + self._sweep_s
        while True:
            try:
                first = await asyncio.wait_for(self._queue.get(), timeout=max(0.0, next_sweep - time.monotonic()))
            except asyncio.TimeoutError:
                await self._sweep(up_to=None, older_than_s=self._stale_after_s)
                next_sweep = time.monotonic() + self._sweep_s
                continue
            chunks = [first]
            size = len(first)
            while size < self._batch_max and not self._queue.empty():
                chunks.append(self._queue.get_nowait())
                size += len(chunks[-1])
            batch = [report for chunk in chunks for report in chunk]
            submitted_at = self._submitted_at[0] if self._submitted_at else time.monotonic()
            try:
                await self._process(batch, submitted_at=submitted_at)
            finally:
                for _ in chunks:
                    self._queue.task_done()
                    self._submitted_at.popleft()
                metrics.queue_depth.dec(len(batch))
                metrics.locator_lag.set(self.lag_s)

    async def _run_partitions(self) -> None:
        """Brokered: the log holds every report until its fixes are stored, so nothing needs
        recovering at start; reports the log never got (an ingester died between storing and
        publishing) are found by the sweep, each by the holder of its tag's partition."""
        self._recovered.set()
        next_sweep = time.monotonic() + self._sweep_s
        while True:
            try:
                batch, acks = await asyncio.wait_for(self.source.next_batch(),
                                                     timeout=max(0.0, next_sweep - time.monotonic()))
            except asyncio.TimeoutError:
                await self._sweep_held()
                next_sweep = time.monotonic() + self._sweep_s
                continue
            if await self._process(batch, submitted_at=time.monotonic()):
                for ack in acks:
                    try:
                        await ack()
                    except Exception as error:  # the broker sends it again; the store keeps it single
                        log.warning("acknowledging a batch failed (%s)", error)

    async def _sweep_held(self) -> None:
        """One pass over the oldest stale unlocated reports, locating those of partitions held here."""
        try:
            stale = await self._with_database(self._reports.unlocated, up_to=None, older_than_s=self._stale_after_s,
                                              limit=self._batch_max)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("looking for unlocated reports failed")
            return
        mine = [report for report in stale if self.source.holds(report.tag_id)]
        if mine and await self._process(mine):
            self.recovered_total += len(mine)
            metrics.reports_recovered.inc(len(mine))

    async def _recover_from_before_start(self) -> None:
        try:
            up_to = await self._with_database(self._reports.newest_ids)
            n = await self._sweep(up_to=up_to, older_than_s=None)
            if n:
                log.warning("located %d stored reports that had no fix (left by a crash or an outage)", n)
        finally:
            self._recovered.set()

    async def _sweep(self, *, up_to: dict[str, int] | None, older_than_s: float | None) -> int:
        """Locate stored reports that were never located, oldest first, batch by batch."""
        total = 0
        while True:
            try:
                batch = await self._with_database(self._reports.unlocated, up_to=up_to, older_than_s=older_than_s,
                                                  limit=self._batch_max)
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("looking for unlocated reports failed")
                return total
            if not batch or not await self._process(batch):
                return total
            total += len(batch)
            self.recovered_total += len(batch)
            metrics.reports_recovered.inc(len(batch))

    def _locate(self, batch: list[Report]) -> LocateResult:
        """The engine's fixes for ``batch``, after starting tags it does not know in their last
        stored zone (so a restart or a takeover makes no second "enter")."""
        unknown = {report.tag_id for report in batch if not self.engine.knows(report.tag_id)}
        if unknown:
            try:
                self.engine.seed_zones(self._reports.zone_states(unknown))
            except self._unavailable:
                pass  # not worth holding the batch for: at worst one repeated "enter"
        return self.engine.locate(batch)

    async def _process(self, batch: list[Report], *, submitted_at: float | None = None) -> bool:
        """Locate, store and publish ``batch``; False when its fixes could not be stored.
        ``submitted_at``: when its oldest part was queued (monotonic), for the latency metric."""
        try:
            result = await asyncio.to_thread(self._locate, batch)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("locating a batch of %d reports failed; they are marked located without a fix", len(batch))
            result = LocateResult(reasons=["engine_error"] * len(batch))
        try:
            stored = await self._with_database(self._reports.store, batch, result)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("storing the fixes of %d reports failed; the sweep will locate them again", len(batch))
            return False
        self.reports_total += len(batch)
        self.fixes_total += len(stored.fixes)
        stored_at = time.monotonic()
        _count(batch, stored)
        if submitted_at is not None:
            metrics.measurement_to_fix.observe(stored_at - submitted_at)
        try:
            await self._publish([f.to_dict() for f in stored.fixes], [e.to_dict() for e in stored.events])
            metrics.fix_to_publish.observe(time.monotonic() - stored_at)
        except asyncio.CancelledError:
            raise
        except Exception:  # the fixes are stored; a broker hiccup must not stop locating
            log.exception("publishing %d fixes failed", len(stored.fixes))
        return True

    async def _with_database(self, work, *args, **kwargs):
        """``work`` in a thread, retried with backoff while the database is unavailable."""
        delay_s = 0.25
        while True:
            try:
                result = await asyncio.to_thread(work, *args, **kwargs)
            except self._unavailable as error:
                if self.stalled_since is None:
                    self.stalled_since = time.monotonic()
                    log.warning("locator waiting for the database (%s); nothing is lost meanwhile", error)
                await asyncio.sleep(delay_s)
                delay_s = min(delay_s * 2, 5.0)
                continue
            if self.stalled_since is not None:
                log.warning("locator resumed after %.1f s", time.monotonic() - self.stalled_since)
                self.stalled_since = None
            return result


def _count(batch: Sequence[Report], stored: LocateResult) -> None:
    metrics.reports_located.inc(len(batch))
    metrics.batch_size.observe(len(batch))
    methods: dict[str, int] = {}
    for fix in stored.fixes:
        methods[fix.method] = methods.get(fix.method, 0) + 1
    for method, n in methods.items():
        metrics.fixes.labels(method).inc(n)
    for reason, n in stored.unfixed.items():
        metrics.unfixed.labels(reason).inc(n)
