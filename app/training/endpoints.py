"""``GET /api/v1/sites/{site_id}/models``: the site's survey models, trained beside locating."""

from __future__ import annotations

from fastapi import APIRouter
from starlette.concurrency import run_in_threadpool

from app.dependencies import ServicesDep
from app.errors import NotFound

router = APIRouter(prefix="/api/v1/sites", tags=["models"])


@router.get("/{site_id}/models")
async def site_models(site_id: str, services: ServicesDep) -> dict:
    """``status``: ``training`` (a fit runs; the previous models serve meanwhile), ``ready``,
    ``failed`` (with ``reason``; the previous models, or the survey-free methods, still
    serve) or ``none``; ``fitted_at``, ``survey_lines`` ({"wifi", "uwb"}) and ``methods``
    of the models that serve; ``version`` being trained, ``serving_version`` trained on."""
    status = await run_in_threadpool(services.sites.status, site_id)
    if status is None:
        raise NotFound(f"site {site_id!r} not found")
    return status
