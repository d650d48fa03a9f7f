"""The FastAPI application: routers, error handlers, the dashboard, start-up and shutdown."""

from __future__ import annotations

import asyncio
import logging
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request, Response
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from app import __version__, metrics
from app.auth.dependencies import bearer, require
from app.auth.endpoints import router as keys_router
from app.calibration.endpoints import router as calibration_router
from app.config import Settings, get_settings
from app.deployment.endpoints import router as deployment_router
from app.errors import install_error_handlers
from app.ingestion.endpoints import router as ingestion_router
from app.middleware import RequestContext, install_log_filters
from app.openapi import errors_for, install_openapi
from app.positions.endpoints import router as positions_router
from app.services import Services
from app.streaming.endpoints import router as stream_router
from app.survey.endpoints import router as survey_router
from app.survey.endpoints import surveys as surveys_router
from app.survey.endpoints import efficacy_router
from app.status.endpoints import router as status_router
from app.resources import STATIC_DIR
from app.training.endpoints import router as models_router

log = logging.getLogger("locus")


class Health(BaseModel):
    status: str = Field(description="`ok` while the process serves (liveness; see /api/v1/ready for readiness).")
    version: str
    auth: str = Field(description="`on`, or `off` when LOCUS_AUTH=off opens everything.")
    database: str
    reports_located: int
    fixes: int
    stream_clients: int


class Ready(BaseModel):
    status: str = Field(description="`ready`, or `unavailable` with the reasons.")
    reasons: list[str] = Field(default_factory=list)


def body_limit_for(settings: Settings):
    def limit(method: str, path: str) -> int:
        if path.endswith("/fingerprints"):
            return settings.max_upload_bytes
        if path.endswith("/floorplan"):
            return settings.max_floorplan_bytes
        return settings.max_body_bytes

    return limit


def install_docs(app: FastAPI) -> None:
    """Swagger UI at /docs and ReDoc at /redoc from the assets fastapi-offline ships, so the
    interactive docs work on a site with no internet."""
    import fastapi_offline
    from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html

    assets = Path(fastapi_offline.__file__).resolve().parent / "static"
    app.mount("/docs-assets", StaticFiles(directory=assets), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui():
        return get_swagger_ui_html(openapi_url=app.openapi_url, title=f"{app.title} API",
                                   swagger_js_url="/docs-assets/swagger-ui-bundle.js",
                                   swagger_css_url="/docs-assets/swagger-ui.css",
                                   swagger_favicon_url="/docs-assets/favicon.png")

    @app.get("/redoc", include_in_schema=False)
    async def redoc():
        return get_redoc_html(openapi_url=app.openapi_url, title=f"{app.title} API",
                              redoc_js_url="/docs-assets/redoc.standalone.js",
                              redoc_favicon_url="/docs-assets/favicon.png", with_google_fonts=False)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    install_log_filters()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        metrics.forget_dead_processes()
        services = Services.create(settings)
        app.state.services = services
        await services.start()
        log.info("locus serving on %s", services.db.safe_url)
        try:
            yield
        finally:
            await services.stop()

    app = FastAPI(
        docs_url=None, redoc_url=None,  # served below from local files: /docs works offline
        title="Locus",
        version=__version__,
        summary="Indoor location server: UWB trilateration with NLOS screening, FAUL, WiFi fingerprinting.",
        description="Every route but health, readiness and the dashboard needs an API key as "
                    "`Authorization: Bearer <key>` (scopes: ingest < read < admin), unless the server runs with "
                    "LOCUS_AUTH=off. Errors have one shape, `ErrorBody`.",
        lifespan=lifespan,
    )
    install_error_handlers(app)
    install_openapi(app)
    app.add_middleware(RequestContext, body_limit=body_limit_for(settings))
    # The deployment router ends in catch-all /sites/{site_id}/{collection} routes: it goes last.
    for router in (ingestion_router, positions_router, survey_router, surveys_router, efficacy_router, status_router,
                   stream_router, keys_router, models_router,
                   calibration_router, deployment_router):
        app.include_router(router)

    @app.get("/api/v1/health", tags=["health"], response_model=Health)
    async def health() -> Health:
        """Liveness: 200 while the process serves, whatever the database is doing. The counts
        are the installation's, summed over its worker processes."""
        services: Services = app.state.services
        return Health(status="ok", version=__version__, auth=settings.auth, database=services.db.dialect,
                      reports_located=int(metrics.total("locus_reports_located")),
                      fixes=int(metrics.total("locus_fixes")), stream_clients=int(metrics.total("locus_stream_clients")))

    @app.get("/metrics", tags=["health"], response_class=PlainTextResponse, responses={
        200: {"content": {"text/plain": {"schema": {"type": "string"}}}, "description": "Prometheus text format"},
        **errors_for(401, 403)})
    async def prometheus_metrics(request: Request):
        """Prometheus metrics of the whole installation (every worker). Needs a read key unless
        LOCUS_METRICS_PUBLIC=true."""
        if not settings.metrics_public:
            await require("read")(request, await bearer(request))
        body, media_type = await asyncio.to_thread(metrics.exposition)
        return Response(content=body, media_type=media_type)

    @app.get("/api/v1/ready", tags=["health"], response_model=Ready, responses={
        503: {"model": Ready, "description": "Not ready; `reasons` says why.",
              "headers": errors_for(503)[503]["headers"]}})
    async def ready():
        """Readiness: 200 only while the database (and the broker, where configured) answers and
        the locator keeps up; 503 with the reasons otherwise."""
        reasons = await app.state.services.readiness()
        if reasons:
            return JSONResponse(status_code=503, content=Ready(status="unavailable", reasons=reasons).model_dump(),
                                headers={"Retry-After": str(settings.db_retry_after_s)})
        return Ready(status="ready")

    install_docs(app)

    if not STATIC_DIR.is_dir():
        log.error("the dashboard's files are missing (looked for %s): / will answer 404", STATIC_DIR)
    else:
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

        @app.get("/", include_in_schema=False)
        async def dashboard() -> FileResponse:
            return FileResponse(STATIC_DIR / "index.html")

    return app
