"""REST for anchor self-calibration (CONTRACT §10): ranges in, a proposal out, apply it."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from starlette.concurrency import run_in_threadpool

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
from app.ingestion.endpoints import parse_json

router = APIRouter(prefix="/api/v1/sites/{site_id}", tags=["calibration"])

# The body is read by hand (to validate it off the event loop), so its schema is given here.
_RANGES_BODY = {"requestBody": {"required": True, "content": {"application/json": {"schema": {
    "type": "object", "required": ["ranges"], "additionalProperties": False,
    "properties": {"ranges": {"type": "array", "items": AnchorRangeIn.model_json_schema(),
                              "description": AnchorRangesIn.model_fields["ranges"].description}}}}}}}


@router.post("/anchor-ranges", status_code=202, response_model=AnchorRangesAccepted, openapi_extra=_RANGES_BODY)
async def post_anchor_ranges(site_id: str, request: Request, services: ServicesDep):
    """Anchor-to-anchor range samples (many per pair welcome), validated like UWB
    measurements; stored before the 202, and nothing of a request with any error."""
    body = await request.body()

    def store() -> int:
        payload = parse_json(body)  # parsing thousands of samples is CPU work: off the loop
        with services.db.unit_of_work() as session:
            return service.add_ranges(session, site_id, payload, max_distance_m=services.settings.max_distance_m,
                                      max_samples=services.settings.max_reports_per_request)

    return Response(status_code=202, media_type="application/json",
                    content=AnchorRangesAccepted(accepted=await run_in_threadpool(store)).model_dump_json())


@router.get("/anchor-ranges", response_model=AnchorRangesSummary)
def get_anchor_ranges(site_id: str, session: SessionDep):
    """What has been ranged: samples per pair of anchors and their median distance."""
    return service.ranges_summary(session, site_id)


@router.delete("/anchor-ranges", status_code=204)
def delete_anchor_ranges(site_id: str, session: SessionDep):
    """Forget the site's anchor ranges (after moving anchors, before ranging again)."""
    service.clear_ranges(session, site_id)
    return Response(status_code=204)


@router.post("/anchors/calibrate", response_model=Proposal)
def calibrate(site_id: str, body: CalibrateIn, session: SessionDep, services: ServicesDep):
    """A proposal for every anchor's position on the pins' floor, from the stored anchor
    ranges: positions with their 1-sigma, the links that disagree, the fit's RMSE. Nothing
    changes until it is applied."""
    return service.calibrate(session, site_id, body, power_threshold_db=services.settings.nlos_power_threshold_db)


@router.post("/anchors/calibrate/apply", response_model=ApplyResult)
def apply(site_id: str, body: ApplyIn, session: SessionDep, services: ServicesDep):
    """Write a proposal (calibrate's answer, as it came or with anchors taken out) into the
    deployment: a new version. 409 when the site's anchors changed since it was computed."""
    result = service.apply(session, site_id, body)
    services.sites.invalidate(site_id)
    return result
