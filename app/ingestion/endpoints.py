"""POST /api/v1/measurements/uwb and /wifi: one report or an array (CONTRACT §3)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from app import metrics
from app.auth.dependencies import authorize, bearer_token
from app.bodies import require_media_type
from app.errors import LocusError
from app.ingestion import service
from app.ingestion.schemas import Accepted, UwbReportIn, WifiScanIn
from app.openapi import body_of, errors_for

router = APIRouter(prefix="/api/v1/measurements", tags=["ingestion"])
ANSWERS = errors_for(400, 401, 403, 413, 415, 422, 503)


async def _ingest(request: Request, model, kind: str) -> JSONResponse:
    """The hot path, kept lean (FastAPI's dependency resolution cost more than the rest of a
    one-report request): the key is checked as ``require("ingest")`` checks it, the body is
    parsed and validated, and stored, on the ingestion threads."""
    services = request.app.state.services
    settings = services.settings
    ingest = services.ingestion.uwb if kind == "uwb" else services.ingestion.wifi

    def store() -> service.IngestResult:
        # Parsing and validating thousands of reports is CPU work: off the event loop too.
        items, many = service.parse_reports(body, model, max_reports=settings.max_reports_per_request)
        return ingest(items, many=many, principal=principal)

    principal = await authorize(request, "ingest", bearer_token(request))
    try:
        require_media_type(request)
        body = await request.body()
        result = await services.ingestion.run(store)  # committed: the reports are stored
    except LocusError as error:
        metrics.reports_refused.labels(kind, "http", metrics.refusal_reason(error.status)).inc()
        raise
    metrics.reports_received.labels(kind, "http").inc(result.accepted)
    if result.duplicates:
        metrics.reports_duplicate.labels(kind, "http").inc(result.duplicates)
    await services.dispatch(result.reports)
    body = Accepted(accepted=result.accepted, duplicates=result.duplicates, ignored_aps=result.ignored_aps)
    return JSONResponse(status_code=202, content=body.model_dump())


@router.post("/uwb", status_code=202, response_model=Accepted, responses=ANSWERS,
             openapi_extra=body_of(UwbReportIn, array=True))
async def post_uwb(request: Request):
    """UWB ranging reports: ``ranges`` with optional diagnostics, or a FAUL ``distances_m``
    vector. Stored before the 202; a repeated (gateway_id, seq) is accepted once. Needs an
    ``ingest`` key."""
    return await _ingest(request, UwbReportIn, "uwb")


@router.post("/wifi", status_code=202, response_model=Accepted, responses=ANSWERS,
             openapi_extra=body_of(WifiScanIn, array=True))
async def post_wifi(request: Request):
    """WiFi scans. APs the deployment does not list are ignored and counted in ``ignored_aps``.
    Needs an ``ingest`` key."""
    return await _ingest(request, WifiScanIn, "wifi")
