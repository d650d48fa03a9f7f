"""The process-wide parts wired together: database, keys, caches, engine, locator, stream."""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

from app import metrics
from app.auth import repository as keys_repository
from app.auth.service import KeyStore
from app.config import Settings
from app.ingestion.service import Ingestion
from app.locating.engine import Engine, EngineSettings
from app.locating.locator import Locator
from app.locating.site_cache import SiteCache
from app.positions.store import DatabaseReportStore
from app.storage.db import Database, DatabaseUnavailable, migrate_to_head
from app.storage.retention import RetentionPolicy, purge
from app.storage.writer import GroupWriter
from app.streaming.bus import LocalBus, RedisBus, channel_for
from app.streaming.hub import Hub
from app.training.service import DatabaseSource

log = logging.getLogger("locus")
READY_CHECK_TIMEOUT_S = 3.0


@dataclass
class Services:
    settings: Settings
    db: Database
    keys: KeyStore
    sites: SiteCache
    hub: Hub
    bus: LocalBus | RedisBus
    ingestion: Ingestion
    writer: GroupWriter
    locator: Locator | None = None  # None in the ingest role
    broker: object | None = None  # app.broker.nats.NatsBroker when LOCUS_BROKER_URL is set
    mqtt: object | None = None  # app.mqtt.bridge.MqttBridge when LOCUS_MQTT_URL is set
    retention_task: asyncio.Task | None = None

    @classmethod
    def create(cls, settings: Settings) -> Services:
        """The parts this process's role needs (LOCUS_ROLE: all, ingest or locate)."""
        if settings.role != "all" and not settings.broker_url:
            raise ValueError(f"the {settings.role} role needs LOCUS_BROKER_URL: without a broker one process must "
                             "both take reports and locate them (role all)")
        db = Database(settings.database_url, connect_timeout_s=settings.db_connect_timeout_s,
                      statement_timeout_s=settings.db_statement_timeout_s, retry_after_s=settings.db_retry_after_s)
        migrate_to_head(db.engine)
        writer = GroupWriter(db)  # one writer thread: reports and fixes commit together
        # One EngineSettings for the engine and the survey models it trains: every setting reaches both.
        engine_settings = EngineSettings.from_settings(settings)
        sites = SiteCache(DatabaseSource(db), settings=engine_settings, recheck_s=settings.site_cache_recheck_s,
                          unavailable=(DatabaseUnavailable,))
        hub = Hub(
            queue_frames=settings.stream_queue_frames,
            max_fixes_per_frame=settings.stream_max_fixes_per_frame,
            max_pending_fixes=settings.stream_max_pending_fixes,
        )
        broker = None
        if settings.broker_url:
            from app.broker.nats import BrokerBus, NatsBroker

            if not settings.broker_url.startswith("nats://"):
                raise ValueError(f"LOCUS_BROKER_URL must be nats://host:4222, got {settings.broker_url!r}")
            broker = NatsBroker(settings.broker_url, namespace=settings.namespace, partitions=settings.partitions,
                                lease_s=settings.partition_lease_s)
            bus = BrokerBus(hub, broker)
        elif settings.redis_url:
            bus = RedisBus(hub, settings.redis_url, channel=channel_for(settings.namespace))
        else:
            bus = LocalBus(hub)
        outputs: list = [bus.publish]

        async def publish(positions: list[dict], events: list[dict]) -> None:
            for output in outputs:
                await output(positions, events)

        locator = None
        if settings.role in ("all", "locate"):
            engine = Engine(sites.get, engine_settings)
            source = None
            if broker is not None:
                import os
                import socket

                from app.broker.nats import PartitionSource

                source = PartitionSource(broker, owner=f"{socket.gethostname()}-{os.getpid()}",
                                         batch_max=settings.locate_batch_max,
                                         on_lost=lambda lost: _forget_partitions(engine, lost, settings.partitions))
            locator = Locator(
                engine,
                reports=DatabaseReportStore(db, sites.get, writer),
                publish=publish,
                batch_max=settings.locate_batch_max,
                sweep_s=settings.recovery_sweep_s,
                unavailable=(DatabaseUnavailable,),
                source=source,
            )
        services = cls(settings=settings, db=db, keys=KeyStore(db, cache_s=settings.key_cache_s), sites=sites,
                       hub=hub, bus=bus, locator=locator, ingestion=Ingestion(db, sites.get, settings, writer),
                       writer=writer, broker=broker)
        if settings.mqtt_url:
            from app.mqtt.bridge import MqttBridge

            # Locators only publish; the processes that take reports also hold the subscription.
            services.mqtt = bridge = MqttBridge(services, ingest=settings.role != "locate")

            async def to_mqtt(positions: list[dict], events: list[dict]) -> None:
                bridge.publish(positions, events)

            outputs.append(to_mqtt)
        return services

    def announce_access(self) -> None:
        """Say at start who can get in: loudly when nobody needs a key, helpfully when no key exists."""
        if self.settings.auth == "off":
            log.warning("LOCUS_AUTH=off: NO AUTHENTICATION. Anyone who reaches this port can read, post, edit and "
                        "delete everything. Use it on a trusted network only.")
            return
        with self.db.unit_of_work() as session:
            active = keys_repository.count_active(session)
        if active == 0:
            log.warning("no API keys exist yet, so every request will get a 401: create one with "
                        "`locus auth create-key --name admin --scope admin`")

    async def dispatch(self, reports) -> None:
        """Stored reports to their locator: the broker's log, or this process's locator."""
        if not reports:
            return
        if self.broker is None:
            await self.locator.submit(reports)
            return
        try:
            await self.broker.publish_reports(reports)
        except Exception as error:  # stored already: the partition holder's sweep locates them
            log.warning("reports stored but not published to the broker (%s); the sweep will locate them", error)

    async def start(self) -> None:
        self.announce_access()
        if self.broker is not None:
            await self.broker.start()
        await self.bus.start()
        if self.locator is not None:
            if self.locator.source is not None:
                self.locator.source.start()
            self.locator.start()
        if self.mqtt is not None:
            self.mqtt.start(asyncio.get_running_loop())
        self.retention_task = asyncio.create_task(self._retention(), name="locus-retention")

    async def _retention(self) -> None:
        """Delete what the retention settings no longer keep, every LOCUS_RETENTION_INTERVAL_S."""
        policy = RetentionPolicy.from_settings(self.settings)
        while True:
            try:
                await asyncio.to_thread(purge, self.db, policy)
            except asyncio.CancelledError:
                raise
            except DatabaseUnavailable:
                pass  # the next round tries again
            except Exception:
                log.exception("retention failed; the next round tries again")
            await asyncio.sleep(self.settings.retention_interval_s)

    async def stop(self) -> None:
        if self.retention_task is not None:
            self.retention_task.cancel()
        if self.mqtt is not None:
            await asyncio.to_thread(self.mqtt.close)
        if self.locator is not None:
            await self.locator.stop()
            if self.locator.source is not None:
                await self.locator.source.close()
        if self.broker is not None:
            await self.broker.close()
        self.ingestion.close()
        self.writer.close()
        self.sites.close()
        await self.bus.close()
        self.keys.close()
        self.db.dispose()

    async def readiness(self) -> list[str]:
        """Why this process should not get traffic now (empty: ready). CONTRACT §9."""
        reasons: list[str] = []
        try:
            await asyncio.wait_for(asyncio.to_thread(self.db.check), timeout=READY_CHECK_TIMEOUT_S)
        except DatabaseUnavailable as error:
            reasons.append(f"database: {error.reason}")
        except asyncio.TimeoutError:
            reasons.append(f"database: no answer within {READY_CHECK_TIMEOUT_S:g} s")
        except Exception as error:  # an unexpected failure of the check is a reason too
            reasons.append(f"database: {type(error).__name__}: {error}")
        broker = await self.bus.problem()
        if broker:
            reasons.append(f"broker: {broker}")
        if self.mqtt is not None and (problem := self.mqtt.problem()):
            reasons.append(f"broker: {problem}")
        locator = self.locator
        if locator is None:
            return reasons
        metrics.locator_lag.set(locator.lag_s)
        lag_s = metrics.total("locus_locator_lag_seconds") if metrics.MULTIPROCESS else locator.lag_s
        if locator.stalled_since is not None:
            reasons.append("locator: waiting for the database to store fixes")
        elif locator.recovering:
            reasons.append("locator: locating reports stored before the start that have no fix yet")
        elif lag_s > self.settings.ready_max_lag_s:
            reasons.append(f"locator: {lag_s:.0f} s behind (LOCUS_READY_MAX_LAG_S={self.settings.ready_max_lag_s:g})")
        return reasons


def _forget_partitions(engine: Engine, lost: set[int], partitions: int) -> None:
    """A partition gone to another locator takes its tags' state with it (if it comes back,
    they start again from their stored zone)."""
    from app.broker.partitions import partition_of

    for tag_id in [t for e in engine._engines.values() for t in list(e._tags)]:
        if partition_of(tag_id, partitions) in lost:
            engine.forget_tag(tag_id)
