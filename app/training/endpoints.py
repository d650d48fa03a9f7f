"""``GET /api/v1/sites/{site_id}/models``: the site's survey models, trained beside locating."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query
from starlette.concurrency import run_in_threadpool

from app.auth.dependencies import AdminKey, ReadKey
from app.dependencies import ServicesDep, SessionDep
from app.deployment.schemas import ENTITY_ID_PATTERN
from app.errors import NotFound
from app.locating.training import geometry_digest
from app.openapi import errors_for
from app.training import versions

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


# Model versions (issue 12) -------------------------------------------------------------------

SiteId = Annotated[str, Path(pattern=ENTITY_ID_PATTERN, max_length=64)]
VersionNumber = Annotated[int, Path(ge=1, le=2**31 - 1)]


@router.get("/{site_id}/models/versions", responses=errors_for(401, 403, 404, 422, 503))
def model_versions(site_id: SiteId, session: SessionDep, principal: ReadKey) -> list[dict]:
    """Every fit of the site's survey models, newest first: ``number``, ``live``, the
    ``site_version`` and ``survey_lines`` it was fitted on, its cross-validated ``figures``
    per estimator, and whether it can still be ``restorable``."""
    return versions.list_versions(session, site_id)


@router.get("/{site_id}/models/versions/{number}", responses=errors_for(401, 403, 404, 422, 503))
def model_version(site_id: SiteId, number: VersionNumber, session: SessionDep, principal: ReadKey) -> dict:
    return versions.get_version(session, site_id, number)


@router.get("/{site_id}/models/compare", responses=errors_for(401, 403, 404, 422, 503))
def compare_model_versions(site_id: SiteId, session: SessionDep, principal: ReadKey,
                           a: Annotated[int, Query(ge=1, le=2**31 - 1)],
                           b: Annotated[int, Query(ge=1, le=2**31 - 1)]) -> dict:
    """Versions ``a`` and ``b`` side by side: every numeric figure with ``change`` = b - a."""
    return versions.compare(session, site_id, a, b)


@router.post("/{site_id}/models/versions/{number}/restore", responses=errors_for(401, 403, 404, 409, 422, 503))
def restore_model_version(site_id: SiteId, number: VersionNumber, session: SessionDep, services: ServicesDep,
                          principal: AdminKey) -> dict:
    """Make an earlier version live again, at once and in every worker; it serves until the
    survey or the deployment next changes. 409 when it was fitted for another anchor layout
    or its models were not kept."""
    model = services.sites.get(site_id)
    if model is None:
        raise NotFound(f"site {site_id!r} not found")
    restored = versions.restore(session, site_id, number, geometry_digest(model.geometry_key()))
    session.commit()
    services.sites.invalidate(site_id)
    return restored
