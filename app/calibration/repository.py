"""Every query of anchor self-calibration: the stored anchor-to-anchor range samples."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

import numpy as np
from sqlalchemy import delete, insert, select
from sqlalchemy.orm import Session

from app.storage.models import AnchorRange


@dataclass(frozen=True)
class RangeSamples:
    """Samples as plain arrays: (k,) anchor ids on both ends, distances and powers (NaN
    where not reported)."""

    from_anchor: np.ndarray
    to_anchor: np.ndarray
    distance_m: np.ndarray
    rx_power_dbm: np.ndarray
    fp_power_dbm: np.ndarray

    @classmethod
    def from_rows(cls, rows) -> RangeSamples:
        rows = list(rows)
        if not rows:
            empty = np.zeros(0)
            return cls(np.zeros(0, dtype=object), np.zeros(0, dtype=object), empty, empty, empty)
        f, t, d, rx, fp = zip(*rows)
        nan = float("nan")
        return cls(np.array(f, dtype=object), np.array(t, dtype=object), np.array(d, float),
                   np.array([nan if v is None else v for v in rx], float),
                   np.array([nan if v is None else v for v in fp], float))


def insert_ranges(session: Session, rows: list[dict]) -> None:
    if rows:
        session.execute(insert(AnchorRange), rows)


def load_ranges(session: Session, site_id: str, *, since: datetime | None = None) -> RangeSamples:
    query = select(AnchorRange.from_anchor, AnchorRange.to_anchor, AnchorRange.distance_m,
                   AnchorRange.rx_power_dbm, AnchorRange.fp_power_dbm).where(AnchorRange.site_id == site_id)
    if since is not None:
        query = query.where(AnchorRange.timestamp >= since)
    return RangeSamples.from_rows(session.execute(query).all())


def delete_ranges(session: Session, site_id: str) -> int:
    return session.execute(delete(AnchorRange).where(AnchorRange.site_id == site_id)).rowcount or 0
