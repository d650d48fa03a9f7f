"""Retention: rows older than the settings are deleted, a small batch at a time.

Raw reports (UWB measurements, WiFi scans) and fixes are deleted by when they were *stored*
(``received_at``, ``computed_at``), not by the time the report claims, so a replay of old
recordings is not deleted the moment it arrives. A report is never deleted before it was
located. Each tag's latest fix (``latest_positions``) stays. Small batches in their own
transactions keep every lock short, so ingestion does not wait behind a deletion; on
PostgreSQL one worker at a time deletes (an advisory transaction lock), the others skip.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

from sqlalchemy import delete, select, text

from app.storage.db import Database
from app.storage.models import Position, UwbMeasurement, WifiScan

log = logging.getLogger("locus.retention")
_LOCK_KEY = 74210002


@dataclass(frozen=True)
class RetentionPolicy:
    measurements_days: float = 30.0
    positions_days: float = 90.0
    batch_rows: int = 5000
    pause_s: float = 0.05  # between batches, so ingestion gets the database in between

    @classmethod
    def from_settings(cls, settings) -> RetentionPolicy:
        return cls(measurements_days=settings.retention_measurements_days,
                   positions_days=settings.retention_positions_days)


def _targets(policy: RetentionPolicy):
    if policy.measurements_days > 0:
        for model in (UwbMeasurement, WifiScan):
            yield model, model.received_at, policy.measurements_days, model.located_at.is_not(None)
    if policy.positions_days > 0:
        yield Position, Position.computed_at, policy.positions_days, None


def purge(db: Database, policy: RetentionPolicy, *, now: datetime | None = None) -> dict[str, int]:
    """Delete what the policy no longer keeps; returns rows deleted per table."""
    from app import metrics

    now = now or datetime.now(timezone.utc)
    deleted: dict[str, int] = {}
    for model, stored_at, days, extra in _targets(policy):
        cutoff = now - timedelta(days=days)
        table = model.__tablename__
        deleted[table] = 0
        while True:
            with db.unit_of_work() as session:
                if session.get_bind().dialect.name == "postgresql":
                    if not session.execute(text(f"SELECT pg_try_advisory_xact_lock({_LOCK_KEY})")).scalar():
                        return deleted  # another worker is deleting now
                old = select(model.id).where(stored_at < cutoff)
                if extra is not None:
                    old = old.where(extra)
                ids = list(session.scalars(old.order_by(model.id).limit(policy.batch_rows)))
                if ids:
                    session.execute(delete(model).where(model.id.in_(ids)))
            deleted[table] += len(ids)
            if ids:
                metrics.retention_deleted.labels(table).inc(len(ids))
            if len(ids) < policy.batch_rows:
                break
            time.sleep(policy.pause_s)
    if any(deleted.values()):
        log.info("retention deleted %s", ", ".join(f"{n} {t}" for t, n in deleted.items() if n))
    return deleted
