"""The process-wide parts wired together: database, caches, engine, locator, stream."""

from __future__ import annotations

from dataclasses import dataclass

from app.config import Settings
from app.locating.engine import Engine, EngineSettings, LocateResult
from app.locating.locator import Locator
from app.locating.site_cache import SiteCache
from app.positions import repository as positions_repository
from app.storage.db import Database, migrate_to_head
from app.streaming.bus import LocalBus, RedisBus
from app.streaming.hub import Hub
from app.training.service import DatabaseSource


@dataclass
class Services:
    settings: Settings
    db: Database
    sites: SiteCache
    hub: Hub
    bus: LocalBus | RedisBus
    locator: Locator

    @classmethod
    def create(cls, settings: Settings) -> Services:
        db = Database(settings.database_url)
        migrate_to_head(db.engine)
        # One EngineSettings for the engine and the survey models it trains: every setting reaches both.
        engine_settings = EngineSettings.from_settings(settings)
        sites = SiteCache(DatabaseSource(db), settings=engine_settings, recheck_s=settings.site_cache_recheck_s)
        hub = Hub(
            queue_frames=settings.stream_queue_frames,
            max_fixes_per_frame=settings.stream_max_fixes_per_frame,
            max_pending_fixes=settings.stream_max_pending_fixes,
        )
        bus = RedisBus(hub, settings.redis_url) if settings.redis_url else LocalBus(hub)

        def store(result: LocateResult) -> None:
            with db.unit_of_work() as session:
                positions_repository.insert_fixes(session, result.fixes)

        locator = Locator(
            Engine(sites.get, engine_settings),
            store=store,
            publish=bus.publish,
            batch_max=settings.locate_batch_max,
        )
        return cls(settings=settings, db=db, sites=sites, hub=hub, bus=bus, locator=locator)

    async def start(self) -> None:
        await self.bus.start()
        self.locator.start()

    async def stop(self) -> None:
        await self.locator.stop()
        self.sites.close()
        await self.bus.close()
        self.db.dispose()
