"""REST for the deployment: whole documents, sites, and each collection item by item."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Request, Response
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from app.dependencies import ServicesDep, SessionDep
from app.deployment import repository, service
from app.deployment.schemas import COLLECTIONS, DeploymentDocument, EntityId, ImportResult, SiteSummary
from app.errors import LocusError, NotFound
from app.config import NLOS_CLASSIFIERS
from app.estimation.methods import METHODS

router = APIRouter(prefix="/api/v1/sites", tags=["deployment"])
MAX_FLOORPLAN_BYTES = 20 * 1024 * 1024
IMAGE_TYPES = {"image/png", "image/jpeg", "image/svg+xml", "image/webp", "image/gif"}


class SiteCreate(BaseModel):
    id: EntityId
    name: str = Field(default="", max_length=200)


class SiteRename(BaseModel):
    name: str = Field(max_length=200)


@router.get("", response_model=list[SiteSummary])
def list_sites(session: SessionDep):
    return [SiteSummary(id=s.id, name=s.name, version=s.version) for s in repository.list_sites(session)]


@router.post("", response_model=ImportResult, status_code=201)
def create_site(body: SiteCreate, session: SessionDep, services: ServicesDep):
    result = service.create_site(session, body.id, body.name)
    services.sites.invalidate(body.id)
    return result


@router.get("/{site_id}", response_model=SiteSummary)
def get_site(site_id: str, session: SessionDep):
    site = service.require_site(session, site_id)
    return SiteSummary(id=site.id, name=site.name, version=site.version)


@router.patch("/{site_id}", response_model=ImportResult)
def rename_site(site_id: str, body: SiteRename, session: SessionDep, services: ServicesDep):
    result = service.rename_site(session, site_id, body.name)
    services.sites.invalidate(site_id)
    return result


@router.delete("/{site_id}", status_code=204)
def delete_site(site_id: str, session: SessionDep, services: ServicesDep):
    service.delete_site(session, site_id)
    services.sites.invalidate(site_id)
    return Response(status_code=204)


class SiteSettingsIn(BaseModel):
    model_config = {"extra": "forbid"}
    method: str | None = Field(default=None, description="Estimation method for this site; null = LOCUS_METHOD.")
    nlos_classifier: str | None = Field(
        default=None, description="How this site's ranges are judged LOS/NLOS; null = LOCUS_NLOS_CLASSIFIER.")


def _defaults(services) -> dict:
    return {"method": services.settings.method, "nlos_classifier": services.settings.nlos_classifier}


@router.get("/{site_id}/settings")
def get_site_settings(site_id: str, session: SessionDep, services: ServicesDep) -> dict:
    """Per-site settings the deployment file does not carry: the estimation method and the
    NLOS classifier."""
    return service.site_settings(session, site_id, defaults=_defaults(services))


@router.put("/{site_id}/settings")
def put_site_settings(site_id: str, body: SiteSettingsIn, session: SessionDep, services: ServicesDep) -> dict:
    result = service.put_site_settings(session, site_id, method=body.method, nlos_classifier=body.nlos_classifier,
                                       methods=METHODS, classifiers=NLOS_CLASSIFIERS, defaults=_defaults(services))
    services.sites.invalidate(site_id)
    return result


@router.get("/{site_id}/deployment")
def export_deployment(site_id: str, session: SessionDep) -> dict:
    """The site's deployment file (CONTRACT §2)."""
    return service.export_document(session, site_id).dump()


@router.put("/{site_id}/deployment", response_model=ImportResult)
def import_deployment(site_id: str, doc: DeploymentDocument, session: SessionDep, services: ServicesDep):
    """Create or replace the site's deployment; importing the same file twice changes nothing."""
    result = service.import_document(session, doc, site_id=site_id)
    services.sites.invalidate(site_id)
    return result


@router.get("/{site_id}/floors/{floor_id}/floorplan")
def get_floorplan(site_id: str, floor_id: str, session: SessionDep):
    image = repository.get_floorplan(session, site_id, floor_id)
    if image is None:
        raise NotFound(f"floor {floor_id!r} of site {site_id!r} has no floorplan image")
    return Response(content=image.data, media_type=image.content_type, headers={"Cache-Control": "max-age=60"})


@router.put("/{site_id}/floors/{floor_id}/floorplan", status_code=204)
async def put_floorplan(site_id: str, floor_id: str, request: Request, services: ServicesDep):
    """Upload the floor's image (raw body, Content-Type image/png, image/jpeg, ...)."""
    content_type = request.headers.get("content-type", "").split(";")[0].strip()
    if content_type not in IMAGE_TYPES:
        raise LocusError(f"Content-Type must be one of {sorted(IMAGE_TYPES)}, got {content_type!r}",
                         status=415, field="content-type")
    data = await request.body()
    if not data:
        raise LocusError("empty image", field="body")
    if len(data) > MAX_FLOORPLAN_BYTES:
        raise LocusError(f"image of {len(data)} bytes exceeds {MAX_FLOORPLAN_BYTES}", status=413, field="body")

    def store() -> None:
        with services.db.unit_of_work() as session:
            service.attach_floorplan(session, site_id, floor_id, content_type, data)

    await run_in_threadpool(store)
    services.sites.invalidate(site_id)
    return Response(status_code=204)


def _collection(collection: str) -> str:
    if collection not in COLLECTIONS:
        raise NotFound(f"unknown collection {collection!r}; expected one of {sorted(COLLECTIONS)}")
    return collection


@router.get("/{site_id}/{collection}")
def list_items(site_id: str, collection: str, session: SessionDep) -> list[dict]:
    """Items of one collection: floors, anchors, wifi_aps, zones, reference_points or tags."""
    return service.list_items(session, site_id, _collection(collection))


@router.post("/{site_id}/{collection}", status_code=201)
def create_item(site_id: str, collection: str, item: Annotated[dict, Body()], session: SessionDep, services: ServicesDep) -> dict:
    stored, _ = service.put_item(session, site_id, _collection(collection), item, item_id=None)
    services.sites.invalidate(site_id)
    return stored


@router.get("/{site_id}/{collection}/{item_id}")
def get_item(site_id: str, collection: str, item_id: str, session: SessionDep) -> dict:
    return service.get_item(session, site_id, _collection(collection), item_id)


@router.put("/{site_id}/{collection}/{item_id}")
def replace_item(site_id: str, collection: str, item_id: str, item: Annotated[dict, Body()],
                 session: SessionDep, services: ServicesDep, response: Response) -> dict:
    stored, created = service.put_item(session, site_id, _collection(collection), item, item_id=item_id)
    services.sites.invalidate(site_id)
    response.status_code = 201 if created else 200
    return stored


@router.delete("/{site_id}/{collection}/{item_id}", status_code=204)
def delete_item(site_id: str, collection: str, item_id: str, session: SessionDep, services: ServicesDep):
    service.delete_item(session, site_id, _collection(collection), item_id)
    services.sites.invalidate(site_id)
    return Response(status_code=204)
