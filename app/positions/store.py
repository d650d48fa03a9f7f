"""The locator's view of the database: which reports still need a fix, and storing fixes so
that each report gets exactly one (``app.locating.locator.ReportStore``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from datetime import datetime, timedelta, timezone

from sqlalchemy import func, select, update

from app.ingestion.service import uwb_report_from_row, wifi_report_from_row
from app.locating.engine import LocateResult
from app.locating.reports import Report
from app.locating.site_model import SiteModel
from app.positions import repository
from app.storage.db import Database
from app.storage.writer import GroupWriter
from app.storage.models import LatestPosition, UwbMeasurement, WifiScan
from app.survey import repository as survey_repository

#: FAUL online updates added to a site before its models are refitted with them.
ONLINE_REFIT_ROWS = 100

TABLES = {"uwb": UwbMeasurement, "wifi": WifiScan}
_FROM_ROW = {"uwb": uwb_report_from_row, "wifi": wifi_report_from_row}
_COLUMNS = {
    "uwb": (UwbMeasurement.id, UwbMeasurement.site_id, UwbMeasurement.tag_id, UwbMeasurement.timestamp,
            UwbMeasurement.ranges, UwbMeasurement.distances_m, UwbMeasurement.height_m),
    "wifi": (WifiScan.id, WifiScan.site_id, WifiScan.tag_id, WifiScan.timestamp, WifiScan.rss),
}


class DatabaseReportStore:
    def __init__(self, db: Database, site_models: Callable[[str], SiteModel | None], writer: GroupWriter):
        """``writer``: the process's group writer (fixes commit together with new reports)."""
        self._db = db
        self._site_models = site_models
        self._writer = writer
        self._online_added: dict[str, int] = {}  # online fingerprints since the site's last refit

    def store(self, batch: Sequence[Report], result: LocateResult) -> LocateResult:
        return self._writer.write(lambda connection: self._store(connection, batch, result), size=len(batch))

    def _store(self, connection, batch: Sequence[Report], result: LocateResult) -> LocateResult:
        now = datetime.now(timezone.utc)
        claimed: dict[str, set[int]] = {}
        for kind, table in TABLES.items():
            ids = [r.id for r in batch if r.kind == kind and r.id is not None]
            claimed[kind] = set()
            for start in range(0, len(ids), 1000):
                chunk = ids[start : start + 1000]
                claimed[kind].update(connection.execute(
                    update(table.__table__).where(table.id.in_(chunk), table.located_at.is_(None))
                    .values(located_at=now).returning(table.id)).scalars())
        kept = LocateResult(unfixed=dict(result.unfixed), reasons=list(result.reasons))
        refs: list[tuple[str, int] | None] = []
        dropped: set[tuple[str, float]] = set()
        for fix, index in zip(result.fixes, result.report_indices):
            report = batch[index]
            if report.id is not None:
                if report.id not in claimed[report.kind]:
                    dropped.add((fix.tag_id, fix.timestamp))  # located elsewhere, or twice here
                    continue
                claimed[report.kind].discard(report.id)  # a second fix for it is a duplicate
            kept.fixes.append(fix)
            kept.report_indices.append(index)
            refs.append((report.kind, report.id) if report.id is not None else None)
        kept.events = [e for e in result.events if (e.tag_id, e.timestamp) not in dropped]
        repository.insert_fixes(connection, kept.fixes, refs)
        if result.online_fingerprints:
            self._store_online(connection, result, set(kept.report_indices))
        return kept

    def _store_online(self, connection, result: LocateResult, kept: set[int]) -> None:
        """FAUL online updates (seed 000 §4.3) of the reports whose fixes were stored here, in
        the same transaction (a report located twice adds nothing twice). Every
        :data:`ONLINE_REFIT_ROWS` additions to a site bump its version, so that its models are
        refitted with them and the next model version counts them."""
        groups: dict[tuple[str, str, int], list[dict]] = {}
        for f in result.online_fingerprints:
            if f.report_index in kept:
                groups.setdefault((f.site_id, f.zone_id, f.max_per_zone), []).append(
                    {"distances_m": f.distances_m, "x_m": f.x_m, "y_m": f.y_m})
        for (site_id, zone_id, capacity), rows in groups.items():
            added = survey_repository.add_online(connection, site_id, zone_id, rows, capacity)
            total = self._online_added.get(site_id, 0) + added
            if total >= ONLINE_REFIT_ROWS:
                survey_repository.bump_site_version(connection, site_id)
                total = 0
            self._online_added[site_id] = total

    def zone_states(self, tag_ids: set[str]) -> dict[str, tuple[str, str | None, str | None]]:
        """Each tag's last stored zone state: {tag_id: (site_id, occupied zone, floor)}."""
        if not tag_ids:
            return {}
        with self._db.transaction() as connection:
            rows = connection.execute(select(LatestPosition.tag_id, LatestPosition.site_id,
                                             LatestPosition.occupied_zone_id, LatestPosition.fix)
                                      .where(LatestPosition.tag_id.in_(tag_ids))).all()
        return {tag: (site, zone, (fix or {}).get("floor")) for tag, site, zone, fix in rows}

    def newest_ids(self) -> dict[str, int]:
        with self._db.unit_of_work() as session:
            return {kind: session.scalar(select(func.max(table.id))) or 0 for kind, table in TABLES.items()}

    def unlocated(self, *, up_to: dict[str, int] | None, older_than_s: float | None, limit: int) -> list[Report]:
        while True:
            rows = self._unlocated_rows(up_to=up_to, older_than_s=older_than_s, limit=limit)
            reports: list[Report] = []
            gone: dict[str, list[int]] = {"uwb": [], "wifi": []}
            for kind, row in rows:
                model = self._site_models(row["site_id"])
                if model is None:  # its site was deleted since: nothing to locate it on
                    gone[kind].append(row["id"])
                    continue
                reports.append(_FROM_ROW[kind](row, model))
            if any(gone.values()):
                self._mark(gone)
            if reports or len(rows) < limit:
                return reports

    def _unlocated_rows(self, *, up_to, older_than_s, limit) -> list[tuple[str, dict]]:
        rows: list[tuple[str, dict]] = []
        with self._db.unit_of_work(timeout_s=120.0) as session:
            for kind, table in TABLES.items():
                query = select(*_COLUMNS[kind]).where(table.located_at.is_(None))
                if up_to is not None:
                    query = query.where(table.id <= up_to.get(kind, 0))
                if older_than_s is not None:
                    query = query.where(table.received_at < datetime.now(timezone.utc) - timedelta(seconds=older_than_s))
                query = query.order_by(table.timestamp, table.id).limit(limit)
                rows += [(kind, dict(row._mapping)) for row in session.execute(query)]
        rows.sort(key=lambda item: (item[1]["timestamp"], item[0], item[1]["id"]))
        return rows[:limit]

    def _mark(self, ids: dict[str, list[int]]) -> None:
        now = datetime.now(timezone.utc)
        with self._db.unit_of_work() as session:
            for kind, table in TABLES.items():
                if ids[kind]:
                    session.execute(update(table).where(table.id.in_(ids[kind])).values(located_at=now))

