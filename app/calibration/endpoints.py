"""REST for anchor self-calibration (CONTRACT §10): ranges in, a proposal out, apply it."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Request, Response
from pydantic import TypeAdapter
from starlette.concurrency import run_in_threadpool

from app.auth.dependencies import AdminKey, IngestKey, ReadKey
from app.bodies import parse_json, read_json, require_media_type

from app.calibration import service
from app.calibration.schemas import (
    AnchorRangeIn,
    AnchorRangesAccepted,
    AnchorRangesIn,
    AnchorRangesSummary,
    ApplyIn,
    ApplyResult,
    CalibrateIn,
    Proposal,
)
from app.dependencies import ServicesDep, SessionDep
from app.deployment.schemas import ENTITY_ID_PATTERN
from app.openapi import body_of, errors_for

router = APIRouter(prefix="/api/v1/sites/{site_id}", tags=["calibration"])
SiteId = Annotated[str, Path(pattern=ENTITY_ID_PATTERN, max_length=64)]
_OBJECT = TypeAdapter(dict[str, Any])
_CALIBRATE, _APPLY = TypeAdapter(CalibrateIn), TypeAdapter(ApplyIn)
READ = errors_for(401, 403, 404, 422, 503)
WRITE = errors_for(400, 401, 403, 404, 409, 413, 415, 422, 503)

# The body is read by hand (to validate it off the event loop), so its schema is given here.
_RANGES_BODY = {"requestBody": {"required": True, "content": {"application/json": {"schema": {
    "type": "object", "required": ["ranges"], "additionalProperties": False,
    "properties": {"ranges": {"type": "array", "items": AnchorRangeIn.model_json_schema(),
                              "description": AnchorRangesIn.model_fields["ranges"].description}}}}}}}


@router.post("/anchor-ranges", status_code=202, response_model=AnchorRangesAccepted, openapi_extra=_RANGES_BODY,
             responses=WRITE)
async def post_anchor_ranges(site_id: SiteId, request: Request, services: ServicesDep, principal: IngestKey):
    """Anchor-to-anchor range samples (many per pair welcome), validated like UWB
    measurements; stored before the 202, and nothing of a request with any error."""
    require_media_type(request)
    body = await request.body()

    def store() -> int:
        payload = parse_json(body, _OBJECT)  # parsing thousands of samples is CPU work: off the loop
        with services.db.unit_of_work() as session:
            return service.add_ranges(session, site_id, payload, max_distance_m=services.settings.max_distance_m,
                                      max_samples=services.settings.max_reports_per_request)

    return Response(status_code=202, media_type="application/json",
                    content=AnchorRangesAccepted(accepted=await run_in_threadpool(store)).model_dump_json())


@router.get("/anchor-ranges", response_model=AnchorRangesSummary, responses=READ)
def get_anchor_ranges(site_id: SiteId, session: SessionDep, principal: ReadKey):
    """What has been ranged: samples per pair of anchors and their median distance."""
    return service.ranges_summary(session, site_id)


@router.delete("/anchor-ranges", status_code=204, responses=READ)
def delete_anchor_ranges(site_id: SiteId, session: SessionDep, principal: AdminKey):
    """Forget the site's anchor ranges (after moving anchors, before ranging again)."""
    service.clear_ranges(session, site_id)
    return Response(status_code=204)


@router.post("/anchors/calibrate", response_model=Proposal, responses=WRITE, openapi_extra=body_of(CalibrateIn))
async def calibrate(site_id: SiteId, request: Request, services: ServicesDep, principal: AdminKey):
    """A proposal for every anchor's position on the pins' floor, from the stored anchor
    ranges: positions with their 1-sigma, the links that disagree, the fit's RMSE. Nothing
    changes until it is applied."""
    body: CalibrateIn = await read_json(request, _CALIBRATE)

    def work() -> Proposal:
        with services.db.unit_of_work(timeout_s=120.0) as session:
            return service.calibrate(session, site_id, body,
                                     power_threshold_db=services.settings.nlos_power_threshold_db)

    return await run_in_threadpool(work)


@router.post("/anchors/calibrate/apply", response_model=ApplyResult, responses=WRITE, openapi_extra=body_of(ApplyIn))
async def apply(site_id: SiteId, request: Request, services: ServicesDep, principal: AdminKey):
    """Write a proposal (calibrate's answer, as it came or with anchors taken out) into the
    deployment: a new version. 409 when the site's anchors changed since it was computed."""
    body: ApplyIn = await read_json(request, _APPLY)

    def work() -> ApplyResult:
        with services.db.unit_of_work() as session:
            return service.apply(session, site_id, body)

    result = await run_in_threadpool(work)
    services.sites.invalidate(site_id)
    return result
