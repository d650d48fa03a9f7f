"""Every query on the survey tables."""

from __future__ import annotations

import numpy as np
from sqlalchemy import delete, func, insert, select, update
from sqlalchemy.engine import Connection
from sqlalchemy.orm import Session

from app.storage.models import Site, UwbFingerprint, WifiFingerprint

#: Online fingerprints are counted in square cells of this side when one must make room.
COVERAGE_CELL_M = 0.5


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
               UwbFingerprint.ranges, UwbFingerprint.source)
        .where(UwbFingerprint.site_id == site_id)
        .order_by(UwbFingerprint.id)
    )
    return [{"zone": zone, "distances_m": d, "x_m": x, "y_m": y, "ranges": r, "source": source}
            for zone, d, x, y, r, source in rows]


def make_room(existing_xy_m: np.ndarray, new_xy_m: np.ndarray, capacity: int, *,
              cell_m: float = COVERAGE_CELL_M) -> tuple[np.ndarray, np.ndarray]:
    """Which online fingerprints of one zone to keep within ``capacity`` so that coverage
    stays even: while there are too many, the oldest member of the most crowded cell goes
    (existing rows are older than new ones, and older first within each). Returns
    (existing rows to delete, new rows to insert) as boolean masks."""
    xy = np.vstack([existing_xy_m.reshape(-1, 2), new_xy_m.reshape(-1, 2)])
    n_old = existing_xy_m.reshape(-1, 2).shape[0]
    alive = np.ones(xy.shape[0], dtype=bool)
    excess = xy.shape[0] - capacity
    if excess > 0:
        cells = np.floor(np.nan_to_num(xy, nan=0.0) / cell_m).astype(np.int64)
        _, cell = np.unique(cells, axis=0, return_inverse=True)
        cell = cell.ravel()
        counts = np.bincount(cell)
        members = {c: list(np.flatnonzero(cell == c)) for c in np.flatnonzero(counts)}  # oldest first
        for _ in range(excess):
            crowded = int(np.argmax(counts))  # ties: the lowest cell index
            victim = members[crowded].pop(0)
            alive[victim] = False
            counts[crowded] -= 1
    return ~alive[:n_old], alive[n_old:]


def add_online(connection: Connection, site_id: str, zone_id: str, rows: list[dict], capacity: int) -> int:
    """Seed 000 §4.3's online update, bounded: ``rows`` ({"distances_m", "x_m", "y_m"}) join
    the zone's online fingerprints, at most ``capacity`` of which are kept (:func:`make_room`;
    surveyed fingerprints are never replaced). Returns how many were inserted."""
    source = UwbFingerprint.__table__
    where = (source.c.site_id == site_id) & (source.c.zone_id == zone_id) & (source.c.source == "online")
    count = connection.execute(select(func.count()).select_from(source).where(where)).scalar_one()
    new_xy = np.array([[r["x_m"], r["y_m"]] for r in rows], dtype=float).reshape(-1, 2)
    if count + len(rows) > capacity:
        existing = connection.execute(select(source.c.id, source.c.x_m, source.c.y_m).where(where)
                                      .order_by(source.c.id)).all()
        old_xy = np.array([[np.nan if x is None else x, np.nan if y is None else y] for _, x, y in existing],
                          dtype=float).reshape(-1, 2)
        drop, keep = make_room(old_xy, new_xy, capacity)
        doomed = [existing[i][0] for i in np.flatnonzero(drop)]
        for start in range(0, len(doomed), 1000):
            connection.execute(delete(source).where(source.c.id.in_(doomed[start:start + 1000])))
        rows = [r for r, k in zip(rows, keep) if k]
    if rows:
        connection.execute(insert(source), [{"site_id": site_id, "zone_id": zone_id, "distances_m": r["distances_m"],
                                             "x_m": r["x_m"], "y_m": r["y_m"], "source": "online"} for r in rows])
    return len(rows)


def bump_site_version(connection: Connection, site_id: str) -> None:
    connection.execute(update(Site.__table__).where(Site.__table__.c.id == site_id)
                       .values(version=Site.__table__.c.version + 1))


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
