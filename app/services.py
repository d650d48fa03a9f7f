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
    locator: Locator
    ingestion: Ingestion
    writer: GroupWriter
    mqtt: object | None = None  # app.mqtt.bridge.MqttBridge when LOCUS_MQTT_URL is set
    retention_task: asyncio.Task | None = None

    @classmethod
    def create(cls, settings: Settings) -> Services:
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
        bus = (RedisBus(hub, settings.redis_url, channel=channel_for(settings.namespace)) if settings.redis_url
               else LocalBus(hub))
        outputs: list = [bus.publish]

        async def publish(positions: list[dict], events: list[dict]) -> None:
            for output in outputs:
                await output(positions, events)

        locator = Locator(
            Engine(sites.get, engine_settings),
            reports=DatabaseReportStore(db, sites.get, writer),
            publish=publish,
            batch_max=settings.locate_batch_max,
            sweep_s=settings.recovery_sweep_s,
            unavailable=(DatabaseUnavailable,),
        )
        services = cls(settings=settings, db=db, keys=KeyStore(db, cache_s=settings.key_cache_s), sites=sites,
                       hub=hub, bus=bus, locator=locator, ingestion=Ingestion(db, sites.get, settings, writer),
                       writer=writer)
        if settings.mqtt_url:
            from app.mqtt.bridge import MqttBridge

            services.mqtt = bridge = MqttBridge(services)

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

    async def start(self) -> None:
        self.announce_access()
        await self.bus.start()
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
        await self.locator.stop()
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
        metrics.locator_lag.set(locator.lag_s)
        lag_s = metrics.total("locus_locator_lag_seconds") if metrics.MULTIPROCESS else locator.lag_s
        if locator.stalled_since is not None:
            reasons.append("locator: waiting for the database to store fixes")
        elif locator.recovering:
            reasons.append("locator: locating reports stored before the start that have no fix yet")
        elif lag_s > self.settings.ready_max_lag_s:
            reasons.append(f"locator: {lag_s:.0f} s behind (LOCUS_READY_MAX_LAG_S={self.settings.ready_max_lag_s:g})")
        return reasons
