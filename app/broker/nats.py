"""Locus on NATS JetStream (LOCUS_BROKER_URL=nats://host:4222): the durable log between
ingestion and locating, the partition leases, and the fan-out of fixes.

- **Reports** go to the stream ``LOCUS_<NS>_REPORTS`` on subjects ``<ns>.reports.p<k>``
  (k = :func:`~app.broker.partitions.partition_of` the tag), one message per request and
  partition, published with JetStream's acknowledgement before the request gets its 202 (so
  reports that one client posted in order, to any ingestion process, are in the log in order).
  Messages expire after a day: a report's fix is in the database long before.
- **Partitions** are read through one durable pull consumer each (``p<k>``, acknowledging all
  up to a message at once); whoever holds the lease ``p<k>`` in the key-value bucket
  ``LOCUS_<NS>_LEASES`` reads it. A message not acknowledged (its locator died before storing
  the fixes) comes again after ``ack_wait`` to the next holder; storing a fix marks its report
  located in the same transaction, so it is never stored twice.
- **Fixes** of every locator go out on the core subject ``<ns>.fixes``; every process relays
  them to its websocket clients.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections import defaultdict
from collections.abc import Awaitable, Callable, Sequence

import nats
from nats.errors import TimeoutError as NatsTimeout
from nats.js.api import AckPolicy, ConsumerConfig, DeliverPolicy, KeyValueConfig, StreamConfig
from nats.js.errors import BadRequestError, KeyNotFoundError, KeyWrongLastSequenceError, NotFoundError

from app.broker.partitions import partition_of
from app.locating.reports import RangeReading, Report, UwbReport, WifiScanReport

log = logging.getLogger("locus.broker")
REPORT_MAX_AGE_S = 86_400
ACK_WAIT_S = 10.0


def encode_reports(reports: Sequence[Report]) -> bytes:
    """Reports in the engine's form, as compact JSON (the locator needs no database read)."""
    out = []
    for r in reports:
        if isinstance(r, UwbReport):
            out.append({"k": "uwb", "id": r.id, "s": r.site_id, "t": r.tag_id, "ts": r.timestamp_s, "h": r.height_m,
                        "r": [[g.anchor_id, g.distance_m, g.rx_power_dbm, g.fp_power_dbm,
                               list(g.samples_m) if g.samples_m else None] for g in r.ranges]})
        else:
            out.append({"k": "wifi", "id": r.id, "s": r.site_id, "t": r.tag_id, "ts": r.timestamp_s,
                        "rss": r.rss_dbm})
    return json.dumps(out, separators=(",", ":")).encode()


def decode_reports(data: bytes) -> list[Report]:
    out: list[Report] = []
    for d in json.loads(data):
        if d["k"] == "uwb":
            out.append(UwbReport(d["s"], d["t"], d["ts"], tuple(
                RangeReading(a, dist, rx, fp, tuple(samples) if samples else None)
                for a, dist, rx, fp, samples in d["r"]), id=d["id"], height_m=d.get("h")))
        else:
            out.append(WifiScanReport(d["s"], d["t"], d["ts"], d["rss"], id=d["id"]))
    return out


class NatsLeases:
    """:class:`~app.broker.partitions.LeaseStore` over a JetStream key-value bucket whose
    entries expire one lease time after their last write."""

    def __init__(self, kv):
        self._kv = kv

    async def create(self, key: str, owner: str) -> int | None:
        try:
            return await self._kv.create(key, owner.encode())
        except KeyWrongLastSequenceError:
            return None

    async def renew(self, key: str, owner: str, revision: int) -> int | None:
        try:
            return await self._kv.update(key, owner.encode(), last=revision)
        except (KeyWrongLastSequenceError, KeyNotFoundError):
            return None

    async def release(self, key: str) -> None:
        try:
            await self._kv.delete(key)
        except KeyNotFoundError:
            pass

    async def keys(self, prefix: str) -> list[str]:
        try:
            return [k for k in await self._kv.keys() if k.startswith(prefix)]
        except (NotFoundError, KeyNotFoundError):
            return []
        except Exception as error:  # nats-py raises NoKeysError when the bucket is empty
            if type(error).__name__ == "NoKeysError":
                return []
            raise


class NatsBroker:
    def __init__(self, url: str, *, namespace: str, partitions: int, lease_s: float):
        self.url = url
        self.partitions = partitions
        self.lease_s = lease_s
        safe = namespace.replace(".", "_").replace("-", "_").upper()
        self.subject = namespace.replace(".", "_")
        self.stream = f"LOCUS_{safe}_REPORTS"
        self.bucket = f"LOCUS_{safe}_LEASES"
        self.nc = None
        self.js = None
        self.leases: NatsLeases | None = None
        self._subs: dict[int, object] = {}
        self._fix_handlers: list[Callable[[list[dict], list[dict]], None]] = []

    async def start(self) -> None:
        self.nc = await nats.connect(self.url, max_reconnect_attempts=-1, reconnect_time_wait=1,
                                     name=f"locus-{self.subject}")
        self.js = self.nc.jetstream()
        config = StreamConfig(name=self.stream, subjects=[f"{self.subject}.reports.>"], max_age=REPORT_MAX_AGE_S)
        try:
            await self.js.add_stream(config)
        except BadRequestError:
            await self.js.update_stream(config)
        for k in range(self.partitions):
            try:
                await self.js.add_consumer(self.stream, ConsumerConfig(
                    durable_name=f"p{k}", filter_subject=f"{self.subject}.reports.p{k}", ack_policy=AckPolicy.ALL,
                    ack_wait=ACK_WAIT_S, deliver_policy=DeliverPolicy.ALL, max_ack_pending=20_000))
            except BadRequestError:
                pass  # exists already (another process made it)
        kv = await self.js.create_key_value(KeyValueConfig(bucket=self.bucket, ttl=self.lease_s))
        self.leases = NatsLeases(kv)
        await self.nc.subscribe(f"{self.subject}.fixes", cb=self._on_fixes)

    # Reports in ---------------------------------------------------------------------------

    async def publish_reports(self, reports: Sequence[Report]) -> None:
        """One message per partition the reports fall in; returns once JetStream has them."""
        by_partition: dict[int, list[Report]] = defaultdict(list)
        for report in reports:
            by_partition[partition_of(report.tag_id, self.partitions)].append(report)
        await asyncio.gather(*(self.js.publish(f"{self.subject}.reports.p{k}", encode_reports(batch))
                               for k, batch in by_partition.items()))

    async def fetch(self, partition: int, *, max_messages: int, timeout_s: float):
        """Waiting messages of a partition, oldest first: ``(reports, acknowledge)``."""
        sub = self._subs.get(partition)
        if sub is None:
            sub = self._subs[partition] = await self.js.pull_subscribe_bind(f"p{partition}", stream=self.stream)
        try:
            messages = await sub.fetch(max_messages, timeout=timeout_s)
        except (NatsTimeout, asyncio.TimeoutError):
            return [], None
        reports = [report for message in messages for report in decode_reports(message.data)]
        last = messages[-1]
        return reports, last.ack  # AckAll: the last acknowledges every earlier one

    async def drop_partition(self, partition: int) -> None:
        sub = self._subs.pop(partition, None)
        if sub is not None:
            try:
                await sub.unsubscribe()
            except Exception:
                pass

    # Fixes out ------------------------------------------------------------------------------

    def on_fixes(self, handler: Callable[[list[dict], list[dict]], None]) -> None:
        self._fix_handlers.append(handler)

    async def _on_fixes(self, message) -> None:
        body = json.loads(message.data)
        for handler in self._fix_handlers:
            handler(body["positions"], body["events"])

    async def publish_fixes(self, positions: list[dict], events: list[dict]) -> None:
        if positions or events:
            await self.nc.publish(f"{self.subject}.fixes",
                                  json.dumps({"positions": positions, "events": events}).encode())

    async def problem(self) -> str | None:
        if self.nc is None or not self.nc.is_connected:
            return f"nats: not connected to {self.url}"
        return None

    async def close(self) -> None:
        if self.nc is not None:
            # Everything worth keeping is acknowledged or in the log: no need to drain pending
            # pull requests (a drain waits out their expiry, up to 30 s).
            try:
                await asyncio.wait_for(self.nc.close(), timeout=5)
            except Exception:
                pass


class BrokerBus:
    """The hub's view of the broker (as LocalBus / RedisBus): fixes published through it
    reach every process's websocket clients."""

    def __init__(self, hub, broker: NatsBroker):
        self.hub = hub
        self.broker = broker
        broker.on_fixes(hub.publish)

    async def start(self) -> None:
        return None  # the broker is started by the services, before anything publishes

    async def publish(self, positions: list[dict], events: list[dict]) -> None:
        await self.broker.publish_fixes(positions, events)

    async def problem(self) -> str | None:
        return await self.broker.problem()

    async def close(self) -> None:
        return None


class PartitionSource:
    """What a locator locates in brokered mode: the partitions it holds, each read in order by
    a task of its own into one queue, batch by batch. Leases are renewed and rebalanced every
    third of a lease time; a partition lost stops being read, and what of it waits unlocated
    here is left for its next holder (unacknowledged, the broker sends it again)."""

    def __init__(self, broker: NatsBroker, *, owner: str, batch_max: int,
                 on_lost: Callable[[set[int]], None] | None = None):
        from app.broker.partitions import Assignment

        self.broker = broker
        self.assignment = Assignment(owner=owner, partitions=broker.partitions)
        self.batch_max = batch_max
        self._on_lost = on_lost
        self._queue: asyncio.Queue = asyncio.Queue(maxsize=256)
        self._readers: dict[int, asyncio.Task] = {}
        self._leases: asyncio.Task | None = None

    @property
    def held(self) -> set[int]:
        return set(self.assignment.held)

    def holds(self, tag_id: str) -> bool:
        return partition_of(tag_id, self.broker.partitions) in self.assignment.held

    def start(self) -> None:
        self._leases = asyncio.create_task(self._keep_leases(), name="locus-partition-leases")

    async def _keep_leases(self) -> None:
        while True:
            try:
                gained, lost = await self.assignment.rebalance(self.broker.leases)
            except asyncio.CancelledError:
                raise
            except Exception as error:  # the broker is away: try again next tick
                log.warning("partition leases not renewed (%s)", error)
                gained, lost = set(), set()
            for partition in lost:
                task = self._readers.pop(partition, None)
                if task is not None:
                    task.cancel()
                await self.broker.drop_partition(partition)
            for partition in gained:
                self._readers[partition] = asyncio.create_task(self._read(partition), name=f"locus-partition-{partition}")
            if gained or lost:
                log.info("partitions held: %s (gained %s, lost %s)", sorted(self.assignment.held), sorted(gained),
                         sorted(lost))
                if lost and self._on_lost is not None:
                    self._on_lost(lost)
            await asyncio.sleep(self.broker.lease_s / 3)

    async def _read(self, partition: int) -> None:
        while True:
            try:
                reports, ack = await self.broker.fetch(partition, max_messages=256, timeout_s=1.0)
            except asyncio.CancelledError:
                raise
            except Exception as error:
                log.warning("reading partition %d failed (%s); retrying", partition, error)
                await asyncio.sleep(1.0)
                continue
            if reports:
                await self._queue.put((partition, reports, ack))

    async def next_batch(self) -> tuple[list[Report], list[Callable[[], Awaitable[None]]]]:
        """The next batch (up to ``batch_max`` reports, from any held partitions, each in its
        order) and the acknowledgements to send once its fixes are stored."""
        while True:
            partition, reports, ack = await self._queue.get()
            if partition not in self.assignment.held:
                continue  # lost meanwhile: its next holder gets these again
            batch, acks = list(reports), [ack]
            while len(batch) < self.batch_max and not self._queue.empty():
                partition, reports, ack = self._queue.get_nowait()
                if partition in self.assignment.held:
                    batch += reports
                    acks.append(ack)
            return batch, acks

    async def close(self) -> None:
        for task in [self._leases, *self._readers.values()]:
            if task is not None:
                task.cancel()
        try:
            await self.assignment.release_all(self.broker.leases)
        except Exception:
            pass
