"""Every query on deployment tables. Services call these; nothing here commits."""

from __future__ import annotations

from collections.abc import Iterable

from sqlalchemy import UniqueConstraint, delete, select, update
from sqlalchemy.orm import Session

from app.deployment.schemas import (
    AnchorIn,
    DeploymentDocument,
    FloorIn,
    Floorplan,
    ReferencePointIn,
    SiteIn,
    TagIn,
    WifiApIn,
    Wall,
    ZoneIn,
)
from app.storage.models import (
    SiteSettings,
    Anchor,
    Base,
    Floor,
    FloorplanImage,
    ReferencePoint,
    Site,
    Tag,
    WifiAp,
    Zone,
)


def get_site(session: Session, site_id: str) -> Site | None:
    return session.get(Site, site_id)


def list_sites(session: Session) -> list[Site]:
    return list(session.scalars(select(Site).order_by(Site.id)))


def site_version(session: Session, site_id: str) -> int | None:
    return session.scalar(select(Site.version).where(Site.id == site_id))


def lock_site(session: Session, site_id: str) -> int | None:
    """The site's version, with its row locked until the transaction ends (a no-op update: on
    PostgreSQL a row lock, on SQLite the database's write lock, taken before anything is read,
    so the version read stays true until commit). None for an unknown site."""
    return session.execute(
        update(Site).where(Site.id == site_id)
        .values(version=Site.version, updated_at=Site.updated_at).returning(Site.version)
    ).scalar()


def bump_version(session: Session, site_id: str) -> None:
    session.execute(update(Site).where(Site.id == site_id).values(version=Site.version + 1))


def delete_site(session: Session, site_id: str) -> bool:
    return session.execute(delete(Site).where(Site.id == site_id)).rowcount > 0


# Row <-> document conversion -------------------------------------------------------------

def floor_row(site_id: str, floor: FloorIn) -> dict:
    plan = floor.floorplan
    return {
        "site_id": site_id,
        "id": floor.id,
        "level": floor.level,
        "building": floor.building,
        "name": floor.name,
        "floorplan_image": plan.image if plan else None,
        "width_m": plan.width_m if plan else None,
        "height_m": plan.height_m if plan else None,
        "walls": [wall.model_dump(by_alias=True) for wall in floor.walls],
    }


def document_rows(doc: DeploymentDocument) -> dict[type[Base], list[dict]]:
    """The rows that store ``doc``, by model (tags excluded: they are synced apart)."""
    site_id = doc.site.id
    return {
        Floor: [floor_row(site_id, f) for f in doc.floors],
        Anchor: [
            {"site_id": site_id, "id": a.id, "index": a.index, "floor_id": a.floor,
             "x_m": a.x_m, "y_m": a.y_m, "z_m": a.z_m, "role": a.role}
            for a in doc.anchors
        ],
        WifiAp: [
            {"site_id": site_id, "bssid": ap.bssid, "floor_id": ap.floor,
             "x_m": ap.x_m, "y_m": ap.y_m, "z_m": ap.z_m}
            for ap in doc.wifi_aps
        ],
        Zone: [
            {"site_id": site_id, "id": z.id, "floor_id": z.floor, "name": z.name,
             "polygon": [list(p) for p in z.polygon], "los_set": z.los_set}
            for z in doc.zones
        ],
        ReferencePoint: [
            {"site_id": site_id, "id": r.id, "floor_id": r.floor, "x_m": r.x_m, "y_m": r.y_m}
            for r in doc.reference_points
        ],
    }


def load_document(session: Session, site: Site) -> DeploymentDocument:
    site_id = site.id

    def rows(model):
        return session.scalars(select(model).where(model.site_id == site_id)).all()

    floors = [
        FloorIn(
            id=f.id, level=f.level, building=f.building, name=f.name,
            floorplan=(Floorplan(image=f.floorplan_image, width_m=f.width_m, height_m=f.height_m)
                       if f.width_m is not None else None),
            walls=[Wall.model_validate(w) for w in (f.walls or [])],
        )
        for f in sorted(rows(Floor), key=lambda f: (f.level, f.id))
    ]
    anchors = [
        AnchorIn(id=a.id, index=a.index, floor=a.floor_id, x_m=a.x_m, y_m=a.y_m, z_m=a.z_m, role=a.role)
        for a in sorted(rows(Anchor), key=lambda a: a.index)
    ]
    aps = [
        WifiApIn(bssid=ap.bssid, floor=ap.floor_id, x_m=ap.x_m, y_m=ap.y_m, z_m=ap.z_m)
        for ap in sorted(rows(WifiAp), key=lambda ap: ap.bssid)
    ]
    zones = [
        ZoneIn(id=z.id, floor=z.floor_id, name=z.name, polygon=z.polygon, los_set=z.los_set)
        for z in sorted(rows(Zone), key=lambda z: z.id)
    ]
    points = [
        ReferencePointIn(id=r.id, floor=r.floor_id, x_m=r.x_m, y_m=r.y_m)
        for r in sorted(rows(ReferencePoint), key=lambda r: r.id)
    ]
    tags = [
        TagIn(id=t.id, name=t.name, height_m=t.height_m)
        for t in session.scalars(select(Tag).where(Tag.site_id == site_id).order_by(Tag.id))
    ]
    return DeploymentDocument(
        site=SiteIn(id=site.id, name=site.name), floors=floors, anchors=anchors, wifi_aps=aps,
        zones=zones, reference_points=points, tags=tags,
    )


def _key_columns(model: type[Base]) -> list[str]:
    return [column.key for column in model.__table__.primary_key.columns]


def sync_rows(session: Session, model: type[Base], site_id: str, wanted: Iterable[dict]) -> bool:
    """Make the site's rows of ``model`` exactly ``wanted``; True when anything changed."""
    keys = _key_columns(model)
    existing = {
        tuple(getattr(row, k) for k in keys): row
        for row in session.scalars(select(model).where(model.site_id == site_id))
    }
    wanted = {tuple(values[k] for k in keys): values for values in wanted}
    removed = [row for key, row in existing.items() if key not in wanted]
    added = [values for key, values in wanted.items() if key not in existing]
    updated = [
        (existing[key], values)
        for key, values in wanted.items()
        if key in existing
        and any(getattr(existing[key], c) != v for c, v in values.items())
    ]
    if not (removed or added or updated):
        return False
    has_unique = any(isinstance(c, UniqueConstraint) for c in model.__table__.constraints)
    if has_unique and (updated or removed):
        # Renumbering (say, two anchors swapping indexes) would trip the unique constraint
        # half-way through; replacing the site's rows at once cannot.
        session.execute(delete(model).where(model.site_id == site_id))
        session.flush()
        session.add_all(model(**values) for values in wanted.values())
        return True
    for row in removed:
        session.delete(row)
    session.flush()
    for row, values in updated:
        for column, value in values.items():
            setattr(row, column, value)
    session.add_all(model(**values) for values in added)
    return True


def tags_by_id(session: Session, tag_ids: Iterable[str]) -> dict[str, Tag]:
    ids = list(set(tag_ids))
    if not ids:
        return {}
    return {t.id: t for t in session.scalars(select(Tag).where(Tag.id.in_(ids)))}


def get_floorplan(session: Session, site_id: str, floor_id: str) -> FloorplanImage | None:
    return session.get(FloorplanImage, (site_id, floor_id))


def put_floorplan(session: Session, site_id: str, floor_id: str, content_type: str, data: bytes) -> None:
    image = session.get(FloorplanImage, (site_id, floor_id))
    if image is None:
        session.add(FloorplanImage(site_id=site_id, floor_id=floor_id, content_type=content_type, data=data))
    else:
        image.content_type, image.data = content_type, data


#: The per-site settings (each None = the server's LOCUS_<NAME>).
SITE_SETTINGS = ("method", "nlos_classifier", "zone_margin_m", "zone_dwell_s", "faul_online_updates",
                 "faul_online_max_per_zone")


def site_settings(session: Session, site_id: str) -> dict:
    """The site's own settings (:data:`SITE_SETTINGS`; None = the server's)."""
    row = session.execute(select(*(getattr(SiteSettings, name) for name in SITE_SETTINGS))
                          .where(SiteSettings.site_id == site_id)).first()
    return {name: (row[i] if row else None) for i, name in enumerate(SITE_SETTINGS)}


def put_site_settings(session: Session, site_id: str, values: dict) -> None:
    """Replace the site's settings with ``values`` (every name of :data:`SITE_SETTINGS`)."""
    row = session.get(SiteSettings, site_id)
    if row is None:
        session.add(SiteSettings(site_id=site_id, **values))
    else:
        for name, value in values.items():
            setattr(row, name, value)
