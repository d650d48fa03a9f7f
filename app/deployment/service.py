"""Deployment logic: import/export of whole documents and per-item edits.

Every change goes through one path: build the new document, validate it as a whole, then
sync the tables to it. So an edit through the item API obeys the same rules as an import,
and nothing is half-stored. Services never commit; the caller's unit of work does.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from app.deployment import repository
from app.deployment.floorplans import SUFFIXES
from app.deployment.schemas import COLLECTIONS, DeploymentDocument, ImportResult, TagIn
from app.deployment.validation import DeploymentLimits, validate_deployment
from app.errors import Conflict, LocusError, NotFound
from app.storage.models import Site, Tag


class PreconditionFailed(LocusError):
    def __init__(self, message: str):
        super().__init__(message, status=412, field="if-match")


def check_version(session: Session, site_id: str, expected: int | None) -> int | None:
    """Lock the site's row for this transaction and return its version; with ``expected`` (the
    ``If-Match`` of an edit), refuse with 412 unless the site is still at that version, so of
    two operators editing at once the second is told instead of silently overwriting."""
    version = repository.lock_site(session, site_id)
    if expected is not None and version != expected:
        if version is None:
            raise PreconditionFailed(f"If-Match names version {expected} of site {site_id!r}, which does not exist")
        raise PreconditionFailed(
            f"site {site_id!r} is at version {version}, not {expected}: someone changed it since you read it; "
            "reload it, apply your edit again and resend"
        )
    return version


def require_site(session: Session, site_id: str) -> Site:
    site = repository.get_site(session, site_id)
    if site is None:
        raise NotFound(f"unknown site {site_id!r}", field="site_id")
    return site


def export_document(session: Session, site_id: str) -> DeploymentDocument:
    return repository.load_document(session, require_site(session, site_id))


def _sync_tags(session: Session, site_id: str, tags: list[TagIn]) -> bool:
    """Upsert the document's tags. Tags the document leaves out stay: they are registered by
    traffic as well as by files, and their history must keep its owner."""
    existing = repository.tags_by_id(session, [t.id for t in tags])
    changed = False
    for i, tag in enumerate(tags):
        row = existing.get(tag.id)
        if row is None:
            session.add(Tag(id=tag.id, site_id=site_id, name=tag.name, height_m=tag.height_m))
            changed = True
        elif row.site_id != site_id:
            raise Conflict(f"tag {tag.id!r} belongs to site {row.site_id!r}", field=f"tags[{i}].id")
        elif (row.name, row.height_m) != (tag.name, tag.height_m):
            row.name, row.height_m = tag.name, tag.height_m
            changed = True
    return changed


def import_document(session: Session, doc: DeploymentDocument, *, site_id: str | None = None,
                    expected_version: int | None = None, limits: DeploymentLimits | None = None) -> ImportResult:
    """Create or replace a site's deployment with ``doc``; importing twice changes nothing.
    ``expected_version``: refuse (412) unless the site is at that version."""
    if site_id is not None and doc.site.id != site_id:
        raise LocusError(
            f"document is for site {doc.site.id!r}, not {site_id!r}", field="site.id"
        )
    validate_deployment(doc, limits)
    check_version(session, doc.site.id, expected_version)
    site = repository.get_site(session, doc.site.id)
    changed = False
    if site is None:
        site = Site(id=doc.site.id, name=doc.site.name, version=1)
        session.add(site)
        session.flush()
        changed = True
    elif site.name != doc.site.name:
        site.name = doc.site.name
        changed = True
    for model, rows in repository.document_rows(doc).items():
        changed |= repository.sync_rows(session, model, site.id, rows)
    changed |= _sync_tags(session, site.id, doc.tags)
    if changed:
        repository.bump_version(session, site.id)
    session.flush()
    session.refresh(site)
    counts = {name: len(getattr(doc, name)) for name in COLLECTIONS}
    return ImportResult(site_id=site.id, changed=changed, version=site.version, counts=counts)


def _item_key(collection: str) -> str:
    if collection not in COLLECTIONS:
        raise NotFound(f"unknown collection {collection!r}; expected one of {sorted(COLLECTIONS)}")
    return COLLECTIONS[collection][1]


def list_items(session: Session, site_id: str, collection: str) -> list[dict]:
    _item_key(collection)
    doc = export_document(session, site_id)
    return [item.model_dump(mode="json", by_alias=True, exclude_none=True) for item in getattr(doc, collection)]


def get_item(session: Session, site_id: str, collection: str, item_id: str) -> dict:
    key = _item_key(collection)
    doc = export_document(session, site_id)
    for item in getattr(doc, collection):
        if getattr(item, key) == item_id:
            return item.model_dump(mode="json", by_alias=True, exclude_none=True)
    raise NotFound(f"no {collection[:-1].replace('_', ' ')} {item_id!r} on site {site_id!r}")


def put_item(session: Session, site_id: str, collection: str, parsed, *, item_id: str | None,
             expected_version: int | None = None, limits: DeploymentLimits | None = None) -> tuple[dict, bool]:
    """Create or replace one item (already validated as the collection's model); returns the
    stored item and whether it was new."""
    key = _item_key(collection)
    if item_id is not None and getattr(parsed, key) != item_id:
        raise LocusError(f"body says {getattr(parsed, key)!r}, path says {item_id!r}", field=key)
    check_version(session, site_id, expected_version)
    doc = export_document(session, site_id)
    items = list(getattr(doc, collection))
    position = next((i for i, old in enumerate(items) if getattr(old, key) == getattr(parsed, key)), None)
    created = position is None
    if created:
        items.append(parsed)
    elif item_id is None:
        raise Conflict(f"{key} {getattr(parsed, key)!r} exists already; PUT it to replace it", field=key)
    else:
        items[position] = parsed
    import_document(session, doc.model_copy(update={collection: items}), limits=limits)
    return parsed.model_dump(mode="json", by_alias=True, exclude_none=True), created


def delete_item(session: Session, site_id: str, collection: str, item_id: str, *,
                expected_version: int | None = None) -> None:
    key = _item_key(collection)
    check_version(session, site_id, expected_version)
    doc = export_document(session, site_id)
    items = [item for item in getattr(doc, collection) if getattr(item, key) != item_id]
    if len(items) == len(getattr(doc, collection)):
        raise NotFound(f"no {collection[:-1].replace('_', ' ')} {item_id!r} on site {site_id!r}")
    if collection == "tags":
        session.delete(session.get(Tag, item_id))
        repository.bump_version(session, site_id)
        return
    import_document(session, doc.model_copy(update={collection: items}))


def create_site(session: Session, site_id: str, name: str) -> ImportResult:
    if repository.get_site(session, site_id) is not None:
        raise Conflict(f"site {site_id!r} exists already", field="id")
    return import_document(session, DeploymentDocument.model_validate({"site": {"id": site_id, "name": name}}))


def rename_site(session: Session, site_id: str, name: str, *, expected_version: int | None = None) -> ImportResult:
    check_version(session, site_id, expected_version)
    doc = export_document(session, site_id)
    return import_document(session, doc.model_copy(update={"site": doc.site.model_copy(update={"name": name})}))


def delete_site(session: Session, site_id: str, *, expected_version: int | None = None) -> None:
    check_version(session, site_id, expected_version)
    if not repository.delete_site(session, site_id):
        raise NotFound(f"unknown site {site_id!r}")


def attach_floorplan(session: Session, site_id: str, floor_id: str, content_type: str, data: bytes, *,
                     expected_version: int | None = None) -> None:
    """Store a floor's image (checked already: :func:`app.deployment.floorplans.check_image`);
    a floor that names no image file gets one, so clients fetch it."""
    check_version(session, site_id, expected_version)
    doc = export_document(session, site_id)
    floors = {f.id: f for f in doc.floors}
    floor = floors.get(floor_id)
    if floor is None:
        raise NotFound(f"unknown floor {floor_id!r} on site {site_id!r}", field="floor_id")
    if floor.floorplan is None:
        raise LocusError(
            f"floor {floor_id!r} has no floorplan size: set floorplan.width_m and height_m first, "
            "so the image can be placed in metres",
            field="floorplan",
        )
    repository.put_floorplan(session, site_id, floor_id, content_type, data)
    if floor.floorplan.image is None:
        named = floor.model_copy(update={"floorplan": floor.floorplan.model_copy(
            update={"image": f"{floor_id}.{SUFFIXES.get(content_type, 'img')}"})})
        import_document(session, doc.model_copy(update={"floors": [named if f.id == floor_id else f for f in doc.floors]}))
    else:
        repository.bump_version(session, site_id)


def _settings_view(own: dict, defaults: dict) -> dict:
    return {**own, **{f"effective_{name}": defaults[name] if value is None else value for name, value in own.items()}}


def site_settings(session: Session, site_id: str, *, defaults: dict) -> dict:
    """The site's settings (None = the server's) and what is in effect; ``defaults``: the
    server's value of each (``repository.SITE_SETTINGS``)."""
    require_site(session, site_id)
    return _settings_view(repository.site_settings(session, site_id), defaults)


def put_site_settings(session: Session, site_id: str, values: dict, *, methods, classifiers: tuple[str, ...],
                      defaults: dict, expected_version: int | None = None) -> dict:
    """Replace the site's settings (each None: the server's LOCUS_<NAME>); ``values`` holds
    every name of ``repository.SITE_SETTINGS``, already checked for type and range."""
    check_version(session, site_id, expected_version)
    require_site(session, site_id)
    method, classifier = values["method"], values["nlos_classifier"]
    if method is not None and method not in methods:
        raise LocusError(f"unknown method {method!r}; expected one of {sorted(methods)}", field="method")
    if classifier is not None and classifier not in classifiers:
        raise LocusError(f"unknown NLOS classifier {classifier!r}; expected one of {list(classifiers)}",
                         field="nlos_classifier")
    repository.put_site_settings(session, site_id, values)
    repository.bump_version(session, site_id)
    return _settings_view(dict(values), defaults)
