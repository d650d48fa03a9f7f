"""REST for the deployment: whole documents, sites, and each collection item by item.

Reads need a ``read`` key, edits an ``admin`` key. Every answer about a site carries its
version as the ``ETag``; an edit sent with ``If-Match`` is refused with 412 when the site has
changed since (so two operators editing at once never lose an edit without knowing).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Header, Path, Request, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter
from starlette.concurrency import run_in_threadpool

from app.auth.dependencies import AdminKey, ReadKey
from app.bodies import parse_json, read_json, require_media_type
from app.config import NLOS_CLASSIFIERS
from app.dependencies import ServicesDep, SessionDep
from app.deployment import repository, service
from app.deployment.floorplans import MEDIA_TYPES, check_image
from app.deployment.schemas import (
    COLLECTIONS,
    ENTITY_ID_PATTERN,
    DeploymentDocument,
    EntityId,
    ImportResult,
    PlainText,
    SiteSummary,
)
from app.deployment.validation import DeploymentLimits
from app.errors import NotFound
from app.estimation.methods import METHODS
from app.openapi import body_of, errors_for
from app.positions import repository as positions_repository
from app.storage.types import datetime_to_epoch

router = APIRouter(prefix="/api/v1/sites", tags=["deployment"])
SiteId = Annotated[str, Path(pattern=ENTITY_ID_PATTERN, max_length=64, description="The site's id.")]
ItemId = Annotated[str, Path(min_length=1, max_length=64, pattern=r"^[^\x00-\x1f\x7f]+$")]
IfMatch = Annotated[str | None, Header(alias="If-Match", description="The ETag (site version) the edit is based on; "
                                                                      "412 when the site has moved on since.")]
READ = errors_for(401, 403, 404, 422, 503)
WRITE = errors_for(400, 401, 403, 404, 409, 412, 413, 415, 422, 503)


async def _collection(collection: Annotated[str, Path(
        alias="collection", max_length=64, json_schema_extra={"enum": list(COLLECTIONS)},
        description="floors, anchors, wifi_aps, zones, reference_points or tags")]) -> str:
    if collection not in COLLECTIONS:
        raise NotFound(f"unknown collection {collection[:64]!r}; expected one of {sorted(COLLECTIONS)}",
                       field="collection")
    return collection


CollectionName = Annotated[str, Depends(_collection)]


class SiteCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    id: EntityId
    name: PlainText = Field(default="", max_length=200)


class SiteRename(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    name: PlainText = Field(max_length=200)


class SiteSettingsIn(BaseModel):
    """The site's own settings; each left out or null is the server's."""

    model_config = ConfigDict(extra="forbid", strict=True)
    method: str | None = Field(default=None, max_length=32, description="Estimation method for this site; null = LOCUS_METHOD.")
    nlos_classifier: str | None = Field(
        default=None, max_length=32, description="How this site's ranges are judged LOS/NLOS; null = LOCUS_NLOS_CLASSIFIER.")
    zone_margin_m: float | None = Field(
        default=None, ge=0.0, le=50.0, allow_inf_nan=False,
        description="Zone events: how far past a zone's edge a tag must be to leave it; null = LOCUS_ZONE_MARGIN_M.")
    zone_dwell_s: float | None = Field(
        default=None, ge=0.0, le=3600.0, allow_inf_nan=False,
        description="Zone events: how long a tag must stay for an enter or exit to count; null = LOCUS_ZONE_DWELL_S.")
    faul_online_updates: bool | None = Field(
        default=None, description="FAUL online updates (seed 000 §4.3) for this site; null = LOCUS_FAUL_ONLINE_UPDATES "
                                  "(off by default).")
    faul_online_max_per_zone: int | None = Field(
        default=None, ge=1, le=1_000_000,
        description="Online fingerprints kept per zone; null = LOCUS_FAUL_ONLINE_MAX_PER_ZONE.")


class SiteSettingsOut(BaseModel):
    method: str | None
    nlos_classifier: str | None
    zone_margin_m: float | None
    zone_dwell_s: float | None
    faul_online_updates: bool | None
    faul_online_max_per_zone: int | None
    effective_method: str
    effective_nlos_classifier: str
    effective_zone_margin_m: float
    effective_zone_dwell_s: float
    effective_faul_online_updates: bool
    effective_faul_online_max_per_zone: int


_ADAPTERS = {name: TypeAdapter(model) for name, (model, _) in COLLECTIONS.items()}
# The body of an item route is the item model of its collection.
ITEM_MODELS = tuple(model for model, _ in COLLECTIONS.values())
_DOCUMENT = TypeAdapter(DeploymentDocument)
_SITE_CREATE, _SITE_RENAME, _SETTINGS = TypeAdapter(SiteCreate), TypeAdapter(SiteRename), TypeAdapter(SiteSettingsIn)


def etag(version: int) -> str:
    return f'"{version}"'


def expected_version(if_match: str | None) -> int | None:
    """The version an ``If-Match`` names (None: none given, or ``*``); one that is not a
    version this server issued can never match: 412."""
    if if_match is None or if_match.strip() == "*":
        return None
    value = if_match.strip().removeprefix("W/").strip('"')
    if not value.isdigit() or len(value) > 18:
        raise service.PreconditionFailed(f"If-Match {if_match!r} is not an ETag this server issued (expected \"<n>\")")
    return int(value)


def _limits(services) -> DeploymentLimits:
    return DeploymentLimits.from_settings(services.settings)


def _json(content, *, status: int = 200, version: int | None = None) -> JSONResponse:
    return JSONResponse(content=content, status_code=status, headers={"ETag": etag(version)} if version else None)


async def _edit(services, site_id: str | None, work, *, status: int = 200, timeout_s: float | None = None):
    """Run ``work(session)`` in one unit of work off the event loop; answer its result with the
    site's new version as the ETag."""

    def run():
        with services.db.unit_of_work(timeout_s=timeout_s) as session:
            result = work(session)
            version = repository.site_version(session, site_id) if site_id is not None else None
        return result, version

    result, version = await run_in_threadpool(run)
    if site_id is not None:
        services.sites.invalidate(site_id)
    if isinstance(result, Response):
        if version:
            result.headers["ETag"] = etag(version)
        return result
    content = result.model_dump(mode="json") if isinstance(result, BaseModel) else result
    return _json(content, status=status, version=version)


def _summary(site, last_fix: dict) -> SiteSummary:
    when = last_fix.get(site.id)
    return SiteSummary(id=site.id, name=site.name, version=site.version,
                       last_fix_at=datetime_to_epoch(when) if when is not None else None)


@router.get("", response_model=list[SiteSummary], responses=READ)
def list_sites(session: SessionDep, principal: ReadKey):
    """Every site (a key bound to one site sees that one), by id, each with when its newest
    fix was taken (``last_fix_at``)."""
    last_fix = positions_repository.last_fix_by_site(session)
    return [_summary(s, last_fix) for s in repository.list_sites(session) if principal.may_use(s.id)]


@router.post("", response_model=ImportResult, status_code=201, responses=WRITE, openapi_extra=body_of(SiteCreate))
async def create_site(request: Request, services: ServicesDep, principal: AdminKey):
    body: SiteCreate = await read_json(request, _SITE_CREATE)
    principal.require_site(body.id, field="id")
    return await _edit(services, body.id, lambda s: service.create_site(s, body.id, body.name), status=201)


@router.get("/{site_id}", response_model=SiteSummary, responses=READ)
def get_site(site_id: SiteId, session: SessionDep, principal: ReadKey):
    site = service.require_site(session, site_id)
    summary = _summary(site, positions_repository.last_fix_by_site(session, site_id))
    return _json(summary.model_dump(), version=site.version)


@router.patch("/{site_id}", response_model=ImportResult, responses=WRITE, openapi_extra=body_of(SiteRename))
async def rename_site(site_id: SiteId, request: Request, services: ServicesDep, principal: AdminKey,
                      if_match: IfMatch = None):
    body: SiteRename = await read_json(request, _SITE_RENAME)
    expected = expected_version(if_match)
    return await _edit(services, site_id, lambda s: service.rename_site(s, site_id, body.name, expected_version=expected))


@router.delete("/{site_id}", status_code=204, responses=WRITE)
async def delete_site(site_id: SiteId, services: ServicesDep, principal: AdminKey, if_match: IfMatch = None):
    """The site and everything of it: deployment, survey, measurements, positions, tags."""
    expected = expected_version(if_match)

    def work(session):
        service.delete_site(session, site_id, expected_version=expected)
        return Response(status_code=204)

    return await _edit(services, None, work)


def _defaults(services) -> dict:
    return {name: getattr(services.settings, name) for name in repository.SITE_SETTINGS}


@router.get("/{site_id}/settings", response_model=SiteSettingsOut, responses=READ)
def get_site_settings(site_id: SiteId, session: SessionDep, services: ServicesDep, principal: ReadKey):
    """Per-site settings the deployment file does not carry: the estimation method and the
    NLOS classifier."""
    result = service.site_settings(session, site_id, defaults=_defaults(services))
    return _json(result, version=repository.site_version(session, site_id))


@router.put("/{site_id}/settings", response_model=SiteSettingsOut, responses=WRITE, openapi_extra=body_of(SiteSettingsIn))
async def put_site_settings(site_id: SiteId, request: Request, services: ServicesDep, principal: AdminKey,
                            if_match: IfMatch = None):
    body: SiteSettingsIn = await read_json(request, _SETTINGS)
    expected = expected_version(if_match)
    return await _edit(services, site_id, lambda s: service.put_site_settings(
        s, site_id, body.model_dump(), methods=METHODS, classifiers=NLOS_CLASSIFIERS, defaults=_defaults(services),
        expected_version=expected))


@router.get("/{site_id}/deployment", response_model=DeploymentDocument, responses=READ)
def export_deployment(site_id: SiteId, session: SessionDep, principal: ReadKey):
    """The site's deployment file (CONTRACT §2)."""
    site = service.require_site(session, site_id)
    return _json(repository.load_document(session, site).dump(), version=site.version)


@router.put("/{site_id}/deployment", response_model=ImportResult, responses=WRITE,
            openapi_extra=body_of(DeploymentDocument))
async def import_deployment(site_id: SiteId, request: Request, services: ServicesDep, principal: AdminKey,
                            if_match: IfMatch = None):
    """Create or replace the site's deployment; importing the same file twice changes nothing."""
    require_media_type(request)
    body = await request.body()
    doc: DeploymentDocument = await run_in_threadpool(parse_json, body, _DOCUMENT)
    expected = expected_version(if_match)
    return await _edit(services, site_id, lambda s: service.import_document(
        s, doc, site_id=site_id, expected_version=expected, limits=_limits(services)))


@router.get("/{site_id}/floors/{floor_id}/floorplan", responses={
    200: {"content": {media: {"schema": {"type": "string", "format": "binary"}} for media in MEDIA_TYPES.values()},
          "description": "The image."}, **READ})
def get_floorplan(site_id: SiteId, floor_id: ItemId, session: SessionDep, principal: ReadKey):
    image = repository.get_floorplan(session, site_id, floor_id)
    if image is None:
        raise NotFound(f"floor {floor_id!r} of site {site_id!r} has no floorplan image")
    # Images stored by older releases may be SVG: served inert (sandboxed, never as a page).
    return Response(content=image.data, media_type=image.content_type, headers={
        "Cache-Control": "private, max-age=60", "Content-Security-Policy": "default-src 'none'; sandbox",
        "Content-Disposition": "inline"})


@router.put("/{site_id}/floors/{floor_id}/floorplan", status_code=204, responses=WRITE, openapi_extra={
    "requestBody": {"required": True, "content": {media: {"schema": {"type": "string", "format": "binary"}}
                                                  for media in MEDIA_TYPES.values()}}})
async def put_floorplan(site_id: SiteId, floor_id: ItemId, request: Request, services: ServicesDep,
                        principal: AdminKey, if_match: IfMatch = None):
    """Upload the floor's image: PNG, JPEG or WebP, checked by content (the raw bytes as the
    body, with their Content-Type)."""
    declared = require_media_type(request, MEDIA_TYPES.values())
    data = await request.body()
    settings = services.settings
    media = await run_in_threadpool(check_image, data, declared=declared, max_bytes=settings.max_floorplan_bytes,
                                    max_pixels=settings.max_floorplan_pixels)
    expected = expected_version(if_match)

    def work(session):
        service.attach_floorplan(session, site_id, floor_id, media, data, expected_version=expected)
        return Response(status_code=204)

    return await _edit(services, site_id, work)


@router.get("/{site_id}/{collection}", response_model=list[dict], responses=READ)
def list_items(site_id: SiteId, collection: CollectionName, session: SessionDep, principal: ReadKey):
    """Items of one collection: floors, anchors, wifi_aps, zones, reference_points or tags."""
    items = service.list_items(session, site_id, collection)
    return _json(items, version=repository.site_version(session, site_id))


@router.post("/{site_id}/{collection}", status_code=201, response_model=dict, responses=WRITE,
             openapi_extra=body_of(ITEM_MODELS, description="One item of the collection, as in the deployment file."))
async def create_item(site_id: SiteId, collection: CollectionName, request: Request, services: ServicesDep,
                      principal: AdminKey, if_match: IfMatch = None):
    item = await read_json(request, _ADAPTERS[collection])
    expected = expected_version(if_match)
    return await _edit(services, site_id, lambda s: service.put_item(
        s, site_id, collection, item, item_id=None, expected_version=expected, limits=_limits(services))[0],
        status=201)


@router.get("/{site_id}/{collection}/{item_id}", response_model=dict, responses=READ)
def get_item(site_id: SiteId, collection: CollectionName, item_id: ItemId, session: SessionDep, principal: ReadKey):
    item = service.get_item(session, site_id, collection, item_id)
    return _json(item, version=repository.site_version(session, site_id))


@router.put("/{site_id}/{collection}/{item_id}", response_model=dict, responses={
    201: {"description": "Created", "content": {"application/json": {"schema": {"type": "object"}}}}, **WRITE},
    openapi_extra=body_of(ITEM_MODELS, description="The item, as in the deployment file."))
async def replace_item(site_id: SiteId, collection: CollectionName, item_id: ItemId, request: Request,
                       services: ServicesDep, principal: AdminKey, if_match: IfMatch = None):
    item = await read_json(request, _ADAPTERS[collection])
    expected = expected_version(if_match)
    outcome: dict = {}

    def work(session):
        stored, outcome["created"] = service.put_item(session, site_id, collection, item, item_id=item_id,
                                                      expected_version=expected, limits=_limits(services))
        return stored

    response = await _edit(services, site_id, work)
    if outcome.get("created"):
        response.status_code = 201
    return response


@router.delete("/{site_id}/{collection}/{item_id}", status_code=204, responses=WRITE)
async def delete_item(site_id: SiteId, collection: CollectionName, item_id: ItemId, services: ServicesDep,
                      principal: AdminKey, if_match: IfMatch = None):
    expected = expected_version(if_match)

    def work(session):
        service.delete_item(session, site_id, collection, item_id, expected_version=expected)
        return Response(status_code=204)

    return await _edit(services, site_id, work)
