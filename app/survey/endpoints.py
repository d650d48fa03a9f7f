"""Survey upload: training lines (CONTRACT §5) as a JSON array or JSON Lines."""

from __future__ import annotations

import threading
from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Request, Response
from fastapi.responses import StreamingResponse
from pydantic import TypeAdapter
from starlette.concurrency import run_in_threadpool

from app.auth.dependencies import AdminKey, ReadKey
from app.bodies import JSON, JSON_LINES, read_json, require_media_type
from app.dependencies import ServicesDep, SessionDep
from app.deployment.schemas import ENTITY_ID_PATTERN
from app.deployment.service import export_document, require_site
from app.errors import LocusError
from app.openapi import body_of, errors_for
from app.survey import formats, repository, service, sessions
from app.survey.schemas import SurveySessionOut, SurveyStart, SurveySummary, UwbFingerprintIn, WifiFingerprintIn

router = APIRouter(prefix="/api/v1/sites/{site_id}/fingerprints", tags=["survey"])
SiteId = Annotated[str, Path(pattern=ENTITY_ID_PATTERN, max_length=64)]
# A survey import is one transaction: it may take longer than a request.
IMPORT_TIMEOUT_S = 600.0
CSV = "text/csv"
Origin = Annotated[str | None, Query(pattern=r"^-?\d+(\.\d+)?,-?\d+(\.\d+)?$", max_length=64,
                                     description="E,N: what UJIIndoorLoc coordinates are measured from "
                                                 "(default: the origin in the site's name, else 0,0)")]


def _origin(text: str | None) -> tuple[float, float] | None:
    return None if text is None else tuple(float(v) for v in text.split(","))  # type: ignore[return-value]


_IMPORT_BODY = body_of((WifiFingerprintIn, UwbFingerprintIn), array_only=True, json_lines=True,
                       description="wifi_fingerprint and uwb_fingerprint lines as JSON or JSON Lines, or a CSV "
                                   "(text/csv) in Locus' layout or UJIIndoorLoc's")
_IMPORT_BODY["requestBody"]["content"][CSV] = {"schema": {"type": "string", "description": "CSV with a header row"}}


@router.post("", response_model=SurveySummary, responses=errors_for(400, 401, 403, 404, 413, 415, 422, 503),
             openapi_extra=_IMPORT_BODY)
async def add_fingerprints(site_id: SiteId, request: Request, services: ServicesDep, principal: AdminKey,
                           format: Annotated[Literal["csv", "uji"] | None, Query(
                               description="for text/csv: Locus' CSV or UJIIndoorLoc's layout (default: from the "
                                           "header)")] = None,
                           origin: Origin = None):
    """Add fingerprints; all are stored or none. Errors name the line or row and column."""
    media = require_media_type(request, (JSON, *JSON_LINES, CSV))
    body = await request.body()
    if not body.strip():
        raise LocusError("empty body", field="body")

    def store() -> SurveySummary:
        # A survey can be tens of thousands of lines: parse them off the event loop.
        with services.db.unit_of_work(timeout_s=IMPORT_TIMEOUT_S) as session:
            if media == CSV:
                fmt = format or formats.detect_format("upload.csv", body[:65536])
                if fmt == "jsonl":
                    raise LocusError("a text/csv body that is not CSV", status=400, field="body")
                survey = formats.read(body, fmt, export_document(session, site_id), origin=_origin(origin))
            else:
                survey = formats.read_jsonl(body)
            return service.import_file(session, site_id, survey)

    result = await run_in_threadpool(store)
    services.sites.invalidate(site_id)
    return result


@router.get("", response_model=SurveySummary, responses=errors_for(401, 403, 404, 422, 503))
def fingerprint_summary(site_id: SiteId, session: SessionDep, principal: ReadKey):
    require_site(session, site_id)
    return service.summary(session, site_id)


@router.get("/export", responses={**errors_for(401, 403, 404, 422, 503), 200: {
    "description": "the site's fingerprints as a file", "content": {"application/x-ndjson": {}, CSV: {}}}},
    response_class=StreamingResponse)
def export_fingerprints(site_id: SiteId, services: ServicesDep, principal: ReadKey,
                        format: Annotated[Literal["jsonl", "csv", "uji"], Query(
                            description="jsonl (lossless), csv (Locus' layout, both kinds) or uji (UJIIndoorLoc's "
                                        "layout, WiFi only)")] = "jsonl",
                        origin: Origin = None):
    """Every fingerprint of the site as a file that ``POST .../fingerprints`` (or ``locus
    fingerprints import``) reads back."""
    with services.db.unit_of_work() as session:
        doc = export_document(session, site_id)
        wifi = repository.wifi_fingerprints(session, site_id)
        uwb = repository.uwb_fingerprints(session, site_id) if format != "uji" else []
    name = f"{site_id}-fingerprints{formats.SUFFIXES[format]}"
    return StreamingResponse(formats.write(format, wifi, uwb, doc, origin=_origin(origin)),
                             media_type=formats.MEDIA_TYPES[format],
                             headers={"Content-Disposition": f'attachment; filename="{name}"'})


@router.delete("", status_code=204, responses=errors_for(401, 403, 404, 422, 503))
def clear_fingerprints(site_id: SiteId, session: SessionDep, services: ServicesDep, principal: AdminKey):
    service.clear(session, site_id)
    services.sites.invalidate(site_id)
    return Response(status_code=204)



surveys = APIRouter(prefix="/api/v1/sites/{site_id}/surveys", tags=["survey"])
_START = TypeAdapter(SurveyStart)
SessionId = Annotated[int, Path(ge=1, le=2**31 - 1)]


@surveys.post("", status_code=201, response_model=SurveySessionOut,
              responses=errors_for(400, 401, 403, 404, 409, 413, 415, 422, 503), openapi_extra=body_of(SurveyStart))
async def start_survey(site_id: SiteId, request: Request, services: ServicesDep, principal: AdminKey):
    """Put the site in collection mode for one tag: its reports become fingerprints until the
    session has ``count`` of them or ``duration_s`` of collecting, or is stopped."""
    body: SurveyStart = await read_json(request, _START)

    def work() -> dict:
        with services.db.unit_of_work() as session:
            return sessions.start(session, site_id, body)

    result = await run_in_threadpool(work)
    services.ingestion.surveys.forget(site_id)
    return result


@surveys.get("", response_model=list[SurveySessionOut], responses=errors_for(401, 403, 404, 422, 503))
def list_surveys(site_id: SiteId, session: SessionDep, principal: ReadKey):
    return sessions.list_sessions(session, site_id)


@surveys.get("/{session_id}", response_model=SurveySessionOut, responses=errors_for(401, 403, 404, 422, 503))
def get_survey(site_id: SiteId, session_id: SessionId, session: SessionDep, principal: ReadKey):
    """A session's progress: fingerprints so far, their density per square metre of the zone,
    time collecting, what is left."""
    return sessions.get(session, site_id, session_id)


def _action(action: str):
    async def act(site_id: SiteId, session_id: SessionId, services: ServicesDep, principal: AdminKey):
        def work() -> dict:
            with services.db.unit_of_work() as session:
                return sessions.change(session, site_id, session_id, action)

        result = await run_in_threadpool(work)
        services.ingestion.surveys.forget(site_id)
        if action == "stop":
            services.sites.invalidate(site_id)  # the new fingerprints train the site's models
        return result

    act.__name__ = f"{action}_survey"
    act.__doc__ = {"pause": "Stop collecting for now; resume later.", "resume": "Collect again after a pause.",
                   "stop": "End the session (its fingerprints stay); the site's models train on them."}[action]
    return act


for _name in ("pause", "resume", "stop"):
    surveys.add_api_route(f"/{{session_id}}/{_name}", _action(_name), methods=["POST"], response_model=SurveySessionOut,
                          responses=errors_for(401, 403, 404, 409, 422, 503))


# Efficacy (issue 12 item 4) -------------------------------------------------------------------

efficacy_router = APIRouter(prefix="/api/v1/sites/{site_id}/efficacy", tags=["survey"])
_EFFICACY_CACHE: dict[str, tuple[int, dict]] = {}  # site id -> (site version, figures), per worker
_EFFICACY_LOCK = threading.Lock()


def _efficacy(services, site_id: str) -> dict:
    from app.survey.efficacy import site_efficacy

    with services.db.unit_of_work(timeout_s=IMPORT_TIMEOUT_S) as session:
        version = require_site(session, site_id).version
        cached = _EFFICACY_CACHE.get(site_id)
        if cached is not None and cached[0] == version:
            return cached[1]
        doc = export_document(session, site_id).dump()
        wifi = repository.wifi_fingerprints(session, site_id)
        uwb = repository.uwb_fingerprints(session, site_id)
    with _EFFICACY_LOCK:  # one evaluation at a time per worker: it is CPU work
        figures = site_efficacy(doc, wifi, uwb, settings=services.settings)
        figures["site_version"] = version
        _EFFICACY_CACHE[site_id] = (version, figures)
    return figures


@efficacy_router.get("", responses=errors_for(401, 403, 404, 422, 503))
async def site_efficacy_figures(site_id: SiteId, services: ServicesDep, principal: ReadKey) -> dict:
    """How good the site's survey is: ``wifi_holdout`` (a fifth of the surveyed positions kept
    out and replayed), ``rp_accuracy`` per reference point (seed 001 eq. 1),
    ``zone_identification`` against fingerprint density (seed 000 Fig. 7), ``zone_density``
    per zone, and ``warnings``. Computed once per site version (seconds for a large survey)."""
    return await run_in_threadpool(_efficacy, services, site_id)


@efficacy_router.get("/{plot}.png", responses={**errors_for(401, 403, 404, 422, 503),
                                               200: {"content": {"image/png": {}}, "description": "the plot"}})
async def site_efficacy_plot(site_id: SiteId, plot: Literal["holdout_cdf", "rp_accuracy", "zone_identification",
                                                           "zone_density"],
                             services: ServicesDep, principal: ReadKey) -> Response:
    from app.survey.efficacy_plots import plot as draw

    figures = await run_in_threadpool(_efficacy, services, site_id)
    png = await run_in_threadpool(draw, figures, plot)
    return Response(content=png, media_type="image/png")
