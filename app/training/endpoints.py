"""``GET /api/v1/sites/{site_id}/models``: the site's survey models, trained beside locating."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path
from starlette.concurrency import run_in_threadpool

from app.auth.dependencies import ReadKey
from app.dependencies import ServicesDep
from app.deployment.schemas import ENTITY_ID_PATTERN
from app.errors import NotFound
from app.openapi import errors_for

router = APIRouter(prefix="/api/v1/sites", tags=["models"])


@router.get("/{site_id}/models", responses=errors_for(401, 403, 404, 422, 503))
async def site_models(site_id: Annotated[str, Path(pattern=ENTITY_ID_PATTERN, max_length=64)], services: ServicesDep,
                      principal: ReadKey) -> dict:
    """``status``: ``training`` (a fit runs; the previous models serve meanwhile), ``ready``,
    ``failed`` (with ``reason``; the previous models, or the survey-free methods, still
    serve) or ``none``; ``fitted_at``, ``survey_lines`` ({"wifi", "uwb"}) and ``methods``
    of the models that serve; ``version`` being trained, ``serving_version`` trained on;
    ``ranging``: per floor, the ranging sigma this process estimated from the site's own
    redundant fixes (``sigma_m``, ``n_residuals``, ``source``: ``residuals``, ``survey``
    (the located survey's range errors, until the fixes' are enough) or null)."""
    status = await run_in_threadpool(services.sites.status, site_id)
    if status is None:
        raise NotFound(f"site {site_id!r} not found")
    return status
