"""``GET /api/v1/sites/{site_id}/status`` (read key)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query

from app.auth.dependencies import ReadKey
from app.dependencies import ServicesDep, SessionDep
from app.deployment.schemas import ENTITY_ID_PATTERN
from app.openapi import errors_for
from app.status.service import site_status

router = APIRouter(prefix="/api/v1/sites", tags=["status"])


@router.get("/{site_id}/status", responses=errors_for(401, 403, 404, 422, 503))
def get_site_status(site_id: Annotated[str, Path(pattern=ENTITY_ID_PATTERN, max_length=64)], session: SessionDep,
                    services: ServicesDep, principal: ReadKey,
                    window_s: Annotated[float, Query(gt=0, le=3600, description="the rates' window, seconds")] = 60.0
                    ) -> dict:
    """The site as an operator checks it: each anchor's last range, ranges and median distance
    in the window and its health (``ok`` heard in the window, ``quiet`` heard earlier in the last
    hour, ``silent`` not in it); reports and fixes per second (for the whole installation: read
    from the database), fixes by method; this process's websocket clients of the site; the
    site's models (``GET .../models``)."""
    status = site_status(session, site_id, window_s=window_s)
    status["websocket_clients"] = sum(1 for s in services.hub.subscriptions if s.site_id in (site_id, None))
    status["models"] = services.sites.status(site_id)
    return status
