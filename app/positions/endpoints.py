"""GET the latest fix of a tag, the latest of every tag of a site, and paged history."""

from __future__ import annotations

import json
import time
from typing import Annotated

from fastapi import APIRouter, Path, Query, Request, Response
from pydantic import BaseModel, Field

from app.auth.dependencies import ReadKey
from app.dependencies import ServicesDep, SessionDep
from app.deployment.schemas import ENTITY_ID_PATTERN
from app.deployment.service import require_site
from app.openapi import errors_for
from app.positions import repository, service

router = APIRouter(prefix="/api/v1", tags=["positions"])
EntityPath = Annotated[str, Path(pattern=ENTITY_ID_PATTERN, max_length=64)]
READ = errors_for(401, 403, 404, 422, 503)


class Position(BaseModel):
    """A fix (CONTRACT §4)."""

    tag_id: str
    site_id: str
    floor: str | None
    x_m: float
    y_m: float
    z_m: float
    accuracy_m: float | None = Field(description="1-sigma horizontal radius the estimator believes, metres.")
    method: str
    anchors_used: list[str]
    nlos_anchors: list[str]
    zone_id: str | None
    timestamp: float
    computed_at: float
    quality: dict | None = Field(default=None, description="With quality=true: covariance_m2, gdop, residual_rms_m, "
                                                           "z_sigma_m (1-sigma of z_m where it was solved "
                                                           "or its height uncertain), tracking flags.")


class PositionsPage(BaseModel):
    positions: list[Position]
    next_cursor: str | None = None


@router.get("/tags/{tag_id}/position", response_model=Position, response_model_exclude_unset=True, responses=READ)
def latest_position(tag_id: EntityPath, session: SessionDep, principal: ReadKey):
    """The tag's newest fix (CONTRACT §4 shape)."""
    fix = service.latest(session, tag_id)
    principal.require_site(fix["site_id"], field="tag_id")
    return fix


@router.get("/sites/{site_id}/positions/latest", response_model=PositionsPage, response_model_exclude_unset=True,
            responses=READ)
def latest_positions(site_id: EntityPath, session: SessionDep, principal: ReadKey):
    require_site(session, site_id)
    return PositionsPage(positions=repository.latest_for_site(session, site_id))


class ZoneOccupancy(BaseModel):
    zone_id: str
    name: str | None
    floor: str
    count: int
    tags: list[str]


class Occupancy(BaseModel):
    site_id: str
    as_of: float = Field(description="Epoch seconds the counts are for.")
    stale_after_s: float = Field(description="Tags without a fix for this long are not counted (LOCUS_OCCUPANCY_STALE_S).")
    zones: list[ZoneOccupancy]


@router.get("/sites/{site_id}/occupancy", response_model=Occupancy, responses=READ)
def zone_occupancy(site_id: EntityPath, session: SessionDep, services: ServicesDep, principal: ReadKey):
    """How many tags are in each zone now, and which: by the zone events (with their
    hysteresis and dwell), so the counts agree with the enter and exit events."""
    return service.occupancy(session, site_id, stale_s=services.settings.occupancy_stale_s, now_s=time.time())


@router.get("/positions", response_model=PositionsPage, responses={
    200: {"content": {"text/csv": {"schema": {"type": "string"}}}, "description": "A page of history.",
          "headers": {"X-Next-Cursor": {"description": "The next page's cursor, when there is one.",
                                        "schema": {"type": "string"}}}},
    **READ})
def positions(
    request: Request,
    session: SessionDep,
    principal: ReadKey,
    tag_id: Annotated[str | None, Query(pattern=ENTITY_ID_PATTERN, max_length=64)] = None,
    site_id: Annotated[str | None, Query(pattern=ENTITY_ID_PATTERN, max_length=64)] = None,
    from_: Annotated[str | None, Query(alias="from", max_length=64, description="epoch seconds or ISO 8601")] = None,
    to: Annotated[str | None, Query(max_length=64, description="epoch seconds or ISO 8601")] = None,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
    cursor: Annotated[str | None, Query(max_length=200)] = None,
    quality: Annotated[bool, Query(description="add each fix's covariance_m2, GDOP, residual RMS")] = False,
):
    """History, oldest first. ``next_cursor`` (also the ``X-Next-Cursor`` header) fetches the
    next page; ``Accept: text/csv`` returns CSV; ``quality=true`` adds a ``quality`` object.
    A key bound to one site reads that site's history only."""
    if principal.site_id is not None:
        principal.require_site(site_id if site_id is not None else principal.site_id)
        site_id = principal.site_id
    page, next_cursor = service.history_page(
        session, tag_id=tag_id, site_id=site_id, start=from_, end=to, cursor=cursor, limit=limit,
        with_quality=quality,
    )
    headers = {"X-Next-Cursor": next_cursor} if next_cursor else {}
    if "text/csv" in request.headers.get("accept", ""):
        return Response(service.to_csv(page, with_quality=quality), media_type="text/csv", headers=headers)
    return Response(json.dumps({"positions": page, "next_cursor": next_cursor}), media_type="application/json",
                    headers=headers)
