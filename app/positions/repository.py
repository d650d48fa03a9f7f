"""Every query on positions."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import Connection, and_, func, or_, select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from app.locating.reports import Fix
from app.storage.models import LatestPosition, Position
from app.storage.types import epoch_to_datetime


def insert_fixes(connection: Connection, fixes: list[Fix], reports: list[tuple[str, int] | None] | None = None) -> None:
    """Append ``fixes`` to the history and move each tag's latest fix forward (never back).
    ``reports``: each fix's report as (kind, id), parallel to ``fixes``. On a Core connection
    (the locator's hot path)."""
    if not fixes:
        return
    reports = reports or [None] * len(fixes)
    connection.execute(
        Position.__table__.insert(),
        [
            {
                "site_id": f.site_id, "tag_id": f.tag_id, "floor_id": f.floor,
                "report_kind": ref[0] if ref else None, "report_id": ref[1] if ref else None,
                "x_m": f.x_m, "y_m": f.y_m, "z_m": f.z_m, "accuracy_m": f.accuracy_m,
                "method": f.method, "anchors_used": f.anchors_used, "nlos_anchors": f.nlos_anchors,
                "zone_id": f.zone_id, "timestamp": epoch_to_datetime(f.timestamp),
                "computed_at": epoch_to_datetime(f.computed_at), "quality": f.quality,
            }
            for f, ref in zip(fixes, reports)
        ],
    )
    newest: dict[str, Fix] = {}
    for f in fixes:
        if f.tag_id not in newest or f.timestamp >= newest[f.tag_id].timestamp:
            newest[f.tag_id] = f
    insert = postgresql.insert if connection.dialect.name == "postgresql" else sqlite.insert
    statement = insert(LatestPosition)
    statement = statement.on_conflict_do_update(
        index_elements=["tag_id"],
        set_={"site_id": statement.excluded.site_id, "timestamp": statement.excluded.timestamp,
              "fix": statement.excluded.fix, "occupied_zone_id": statement.excluded.occupied_zone_id},
        where=statement.excluded.timestamp >= LatestPosition.timestamp,
    )
    connection.execute(
        statement,
        [{"tag_id": f.tag_id, "site_id": f.site_id, "timestamp": epoch_to_datetime(f.timestamp),
          "fix": f.to_dict(), "occupied_zone_id": f.occupied_zone_id} for f in newest.values()],
    )


def latest(session: Session, tag_id: str) -> dict | None:
    return session.scalar(select(LatestPosition.fix).where(LatestPosition.tag_id == tag_id))


def latest_for_site(session: Session, site_id: str) -> list[dict]:
    return list(
        session.scalars(
            select(LatestPosition.fix).where(LatestPosition.site_id == site_id).order_by(LatestPosition.tag_id)
        )
    )


def last_fix_by_site(session: Session, site_id: str | None = None) -> dict[str, datetime]:
    """When each site's (or the one ``site_id``'s) newest fix was taken; sites without fixes
    are left out."""
    query = select(LatestPosition.site_id, func.max(LatestPosition.timestamp)).group_by(LatestPosition.site_id)
    if site_id is not None:
        query = query.where(LatestPosition.site_id == site_id)
    rows = session.execute(query)
    return {site_id: when for site_id, when in rows if when is not None}


def history(
    session: Session,
    *,
    tag_id: str | None,
    site_id: str | None,
    start: datetime | None,
    end: datetime | None,
    after: tuple[datetime, int] | None,
    limit: int,
) -> list[Position]:
    """Oldest first by (timestamp, id); ``after`` is the keyset cursor of the last row seen."""
    query = select(Position)
    if tag_id is not None:
        query = query.where(Position.tag_id == tag_id)
    if site_id is not None:
        query = query.where(Position.site_id == site_id)
    if start is not None:
        query = query.where(Position.timestamp >= start)
    if end is not None:
        query = query.where(Position.timestamp <= end)
    if after is not None:
        ts, row_id = after
        query = query.where(or_(Position.timestamp > ts, and_(Position.timestamp == ts, Position.id > row_id)))
    return list(session.scalars(query.order_by(Position.timestamp, Position.id).limit(limit)))


def occupancy(session: Session, site_id: str, *, since: datetime) -> dict[str, list[str]]:
    """Tags per zone they occupy (as the zone events tell it), of tags with a fix since ``since``."""
    rows = session.execute(
        select(LatestPosition.occupied_zone_id, LatestPosition.tag_id)
        .where(LatestPosition.site_id == site_id, LatestPosition.occupied_zone_id.is_not(None),
               LatestPosition.timestamp >= since)
        .order_by(LatestPosition.occupied_zone_id, LatestPosition.tag_id)
    )
    out: dict[str, list[str]] = {}
    for zone_id, tag_id in rows:
        out.setdefault(zone_id, []).append(tag_id)
    return out
