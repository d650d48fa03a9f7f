"""Every query on the survey tables."""

from __future__ import annotations

from sqlalchemy import delete, func, insert, select
from sqlalchemy.orm import Session

from app.storage.models import UwbFingerprint, WifiFingerprint


def add_wifi(session: Session, site_id: str, rows: list[dict]) -> None:
    if rows:
        session.execute(insert(WifiFingerprint), [{"site_id": site_id, **row} for row in rows])


def add_uwb(session: Session, site_id: str, rows: list[dict]) -> None:
    if rows:
        session.execute(insert(UwbFingerprint), [{"site_id": site_id, **row} for row in rows])


def wifi_fingerprints(session: Session, site_id: str) -> list[dict]:
    rows = session.execute(
        select(WifiFingerprint.floor_id, WifiFingerprint.x_m, WifiFingerprint.y_m,
               WifiFingerprint.rp_id, WifiFingerprint.rss)
        .where(WifiFingerprint.site_id == site_id)
        .order_by(WifiFingerprint.id)
    )
    return [{"floor": f, "x_m": x, "y_m": y, "rp_id": rp, "rss": rss} for f, x, y, rp, rss in rows]


def uwb_fingerprints(session: Session, site_id: str) -> list[dict]:
    rows = session.execute(
        select(UwbFingerprint.zone_id, UwbFingerprint.distances_m, UwbFingerprint.x_m, UwbFingerprint.y_m,
               UwbFingerprint.ranges)
        .where(UwbFingerprint.site_id == site_id)
        .order_by(UwbFingerprint.id)
    )
    return [{"zone": zone, "distances_m": d, "x_m": x, "y_m": y, "ranges": r} for zone, d, x, y, r in rows]


def counts(session: Session, site_id: str) -> tuple[dict[str, int], dict[str, int]]:
    wifi = dict(
        session.execute(
            select(WifiFingerprint.floor_id, func.count())
            .where(WifiFingerprint.site_id == site_id)
            .group_by(WifiFingerprint.floor_id)
        ).all()
    )
    uwb = dict(
        session.execute(
            select(UwbFingerprint.zone_id, func.count())
            .where(UwbFingerprint.site_id == site_id)
            .group_by(UwbFingerprint.zone_id)
        ).all()
    )
    return wifi, uwb


def clear(session: Session, site_id: str) -> int:
    n = session.execute(delete(WifiFingerprint).where(WifiFingerprint.site_id == site_id)).rowcount
    return n + session.execute(delete(UwbFingerprint).where(UwbFingerprint.site_id == site_id)).rowcount
