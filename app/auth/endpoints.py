"""/api/v1/keys: an admin key lists, creates and revokes keys (as ``locus auth`` does).

A key bound to one site manages that site's keys only, and cannot make a key for every site.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Request, Response
from pydantic import TypeAdapter
from starlette.concurrency import run_in_threadpool

from app.auth import service
from app.auth.dependencies import AdminKey, IngestKey
from app.auth.schemas import KeyCreate, KeyCreated, KeyOut, WhoAmI
from app.bodies import read_json
from app.dependencies import ServicesDep, SessionDep
from app.deployment.schemas import ENTITY_ID_PATTERN
from app.openapi import body_of, errors_for

router = APIRouter(prefix="/api/v1/keys", tags=["keys"])
_CREATE = TypeAdapter(KeyCreate)


@router.get("", response_model=list[KeyOut], responses=errors_for(401, 403, 503))
def list_keys(session: SessionDep, principal: AdminKey):
    return service.list_keys(session, site_id=principal.site_id)


@router.get("/me", response_model=WhoAmI, responses=errors_for(401, 503))
def who_am_i(principal: IngestKey, services: ServicesDep):
    """The key this request was sent with: its name, scope and site, so a client (the dashboard)
    can offer only what the key may do. With LOCUS_AUTH=off: scope admin, no name."""
    return WhoAmI(name=principal.name, scope=principal.scope, site_id=principal.site_id,
                  auth=services.settings.auth)


@router.post("", status_code=201, response_model=KeyCreated, responses=errors_for(400, 401, 403, 409, 413, 415, 422, 503),
             openapi_extra=body_of(KeyCreate))
async def create_key(request: Request, services: ServicesDep, principal: AdminKey):
    """A new key; the answer holds its secret, which is never shown again."""
    body: KeyCreate = await read_json(request, _CREATE)
    site_id = body.site_id
    if principal.site_id is not None:
        principal.require_site(site_id, field="site_id")

    def work() -> KeyCreated:
        with services.db.unit_of_work() as session:
            return service.create_key(session, name=body.name, scope=body.scope, site_id=site_id)

    return await run_in_threadpool(work)


@router.delete("/{name}", status_code=204, responses=errors_for(401, 403, 404, 422, 503))
async def revoke_key(name: Annotated[str, Path(pattern=ENTITY_ID_PATTERN, max_length=64)], services: ServicesDep,
                     principal: AdminKey):
    """Revoke a key: at once in this process, within LOCUS_KEY_CACHE_S in the others."""

    def work() -> None:
        with services.db.unit_of_work() as session:
            service.revoke_key(session, name, site_id=principal.site_id)

    await run_in_threadpool(work)
    services.keys.invalidate()  # after the commit, so no lookup can cache the key as still valid
    return Response(status_code=204)
