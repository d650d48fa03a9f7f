"""The FastAPI application: routers, error handlers, the dashboard, start-up and shutdown."""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from app import __version__
from app.calibration.endpoints import router as calibration_router
from app.config import Settings, get_settings
from app.deployment.endpoints import router as deployment_router
from app.errors import install_error_handlers
from app.ingestion.endpoints import router as ingestion_router
from app.positions.endpoints import router as positions_router
from app.services import Services
from app.streaming.endpoints import router as stream_router
from app.survey.endpoints import router as survey_router

STATIC_DIR = Path(__file__).resolve().parents[1] / "static"
log = logging.getLogger("locus")


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        services = Services.create(settings)
        app.state.services = services
        await services.start()
        log.info("locus serving on %s", settings.database_url.split("@")[-1])
        try:
            yield
        finally:
            await services.stop()

    app = FastAPI(
        title="Locus",
        version=__version__,
        summary="Indoor location server: UWB trilateration with NLOS screening, FAUL, WiFi fingerprinting.",
        lifespan=lifespan,
    )
    install_error_handlers(app)
    # The deployment router ends in catch-all /sites/{site_id}/{collection} routes: it goes last.
    for router in (ingestion_router, positions_router, survey_router, stream_router, calibration_router, deployment_router):
        app.include_router(router)

    @app.get("/api/v1/health", tags=["health"])
    async def health() -> dict:
        services: Services = app.state.services
        return {
            "status": "ok",
            "version": __version__,
            "database": services.db.dialect,
            "reports_located": services.locator.reports_total,
            "fixes": services.locator.fixes_total,
            "stream_clients": len(services.hub.subscriptions),
        }

    if STATIC_DIR.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

        @app.get("/", include_in_schema=False)
        async def dashboard() -> FileResponse:
            return FileResponse(STATIC_DIR / "index.html")

    return app
