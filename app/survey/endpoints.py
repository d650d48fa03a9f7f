"""Survey upload: training lines (CONTRACT §5) as a JSON array or JSON Lines."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Request, Response
from pydantic import TypeAdapter, ValidationError
from starlette.concurrency import run_in_threadpool

from app.auth.dependencies import AdminKey, ReadKey
from app.bodies import JSON, JSON_LINES, parse_json, require_media_type
from app.dependencies import ServicesDep, SessionDep
from app.deployment.schemas import ENTITY_ID_PATTERN
from app.deployment.service import require_site
from app.errors import LocusError
from app.openapi import body_of, errors_for
from app.survey import service
from app.survey.schemas import SurveySummary, UwbFingerprintIn, WifiFingerprintIn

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

