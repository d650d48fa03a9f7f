"""Retention deletes what is older than the settings, in small batches, and nothing else."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

from sqlalchemy import func, select

from app.storage.db import Database, migrate_to_head
from app.storage.models import LatestPosition, Position, Site, UwbMeasurement, WifiScan
from app.storage.retention import RetentionPolicy, purge

NOW = datetime(2026, 12, 15, tzinfo=timezone.utc)


def _row(model, **values):
    return model(site_id="kept", tag_id="t", timestamp=datetime(1970, 1, 1, tzinfo=timezone.utc), **values)


def test_old_rows_go_in_batches_and_the_rest_stays(fresh_database_url):
    db = Database(fresh_database_url)
    migrate_to_head(db.engine)
    old, recent = NOW - timedelta(days=40), NOW - timedelta(days=5)
    ancient = NOW - timedelta(days=200)
    with db.unit_of_work() as session:
        session.add(Site(id="kept", name="", version=1))
        session.flush()
        for i in range(23):  # old and located: deleted
            session.add(_row(UwbMeasurement, received_at=old, located_at=old, ranges=[], seq=i, gateway_id="g"))
        session.add(_row(UwbMeasurement, received_at=old, located_at=None, ranges=[]))  # never located: kept
        session.add(_row(UwbMeasurement, received_at=recent, located_at=recent, ranges=[]))  # recent: kept
        session.add(_row(WifiScan, received_at=old, located_at=old, rss={}))
        for computed in (ancient, ancient, recent):
            session.add(_row(Position, floor_id="f0", x_m=0, y_m=0, z_m=0, method="uwb", anchors_used=[],
                             nlos_anchors=[], computed_at=computed))
        session.add(LatestPosition(tag_id="t", site_id="kept", timestamp=ancient, fix={}))
    deleted = purge(db, RetentionPolicy(measurements_days=30, positions_days=90, batch_rows=5, pause_s=0),
                    now=NOW)
    assert deleted == {"uwb_measurements": 23, "wifi_scans": 1, "positions": 2}
    with db.unit_of_work() as session:
        count = lambda model: session.scalar(select(func.count()).select_from(model))  # noqa: E731
        assert count(UwbMeasurement) == 2 and count(WifiScan) == 0 and count(Position) == 1
        assert count(LatestPosition) == 1  # the tag's latest fix stays whatever its age
    assert purge(db, RetentionPolicy(measurements_days=0, positions_days=0), now=NOW) == {}  # 0 keeps for ever
    db.dispose()
