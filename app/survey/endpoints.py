"""Survey upload: training lines (CONTRACT §5) as a JSON array or JSON Lines."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Request, Response
from pydantic import TypeAdapter, ValidationError
from starlette.concurrency import run_in_threadpool

from app.auth.dependencies import AdminKey, ReadKey
from app.bodies import JSON, JSON_LINES, parse_json, read_json, require_media_type
from app.dependencies import ServicesDep, SessionDep
from app.deployment.schemas import ENTITY_ID_PATTERN
from app.deployment.service import require_site
from app.errors import LocusError
from app.openapi import body_of, errors_for
from app.survey import service, sessions
from app.survey.schemas import SurveySessionOut, SurveyStart, SurveySummary, UwbFingerprintIn, WifiFingerprintIn

router = APIRouter(prefix="/api/v1/sites/{site_id}/fingerprints", tags=["survey"])
SiteId = Annotated[str, Path(pattern=ENTITY_ID_PATTERN, max_length=64)]
_LINES = TypeAdapter(list[dict[str, Any]])
_LINE = TypeAdapter(dict[str, Any])
# A survey import is one transaction: it may take longer than a request.
IMPORT_TIMEOUT_S = 600.0


def parse_lines(body: bytes, media: str) -> list[dict]:
    """A JSON array of line objects, or JSON Lines (one object per line, blank lines skipped);
    a line that is not a JSON object is a 400 naming its number."""
    if media == JSON and body.lstrip()[:1] == b"[":
        return parse_json(body, _LINES)
    lines = []
    for number, line in enumerate(body.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            lines.append(_LINE.validate_json(line))
        except ValidationError as exc:
            message = exc.errors()[0].get("msg", "invalid")
            raise LocusError(f"not a JSON object ({message})", status=400, field=f"line {number}") from None
    return lines


@router.post("", response_model=SurveySummary, responses=errors_for(400, 401, 403, 404, 413, 415, 422, 503),
             openapi_extra=body_of((WifiFingerprintIn, UwbFingerprintIn), array_only=True, json_lines=True,
                                   description="wifi_fingerprint and uwb_fingerprint lines"))
async def add_fingerprints(site_id: SiteId, request: Request, services: ServicesDep, principal: AdminKey):
    """Add ``wifi_fingerprint`` and ``uwb_fingerprint`` lines; all are stored or none."""
    media = require_media_type(request, (JSON, *JSON_LINES))
    body = await request.body()

    def store() -> SurveySummary:
        # A survey can be tens of thousands of lines: parse them off the event loop.
        lines = parse_lines(body, media)
        with services.db.unit_of_work(timeout_s=IMPORT_TIMEOUT_S) as session:
            return service.import_lines(session, site_id, lines)

    result = await run_in_threadpool(store)
    services.sites.invalidate(site_id)
    return result


@router.get("", response_model=SurveySummary, responses=errors_for(401, 403, 404, 422, 503))
def fingerprint_summary(site_id: SiteId, session: SessionDep, principal: ReadKey):
    require_site(session, site_id)
    return service.summary(session, site_id)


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
