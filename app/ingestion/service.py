"""Ingestion: validate a whole request against the deployment, then store it at once.

Nothing of a request is stored unless every report in it is valid. Validation runs in the
request's thread against the cached site model and tag registry (:class:`TagSites`); the
writes go to the :class:`~app.storage.writer.GroupWriter`, which commits concurrent requests
(and the locator's fixes) together. The reports come back in the engine's plain form, each with the id it was
stored under, for the locator. The engine form is built from the stored row
(:func:`uwb_report_from_row`), so a report located after a restart is exactly the report
located live.
"""

from __future__ import annotations

import asyncio
import contextvars
import functools
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from pydantic import BaseModel, TypeAdapter

from app.auth.service import OPEN, Principal
from app.bodies import parse_json
from app.config import Settings
from app.errors import LocusError, TooLarge
from app.ingestion import repository
from app.ingestion.schemas import UwbReportIn, WifiScanIn, to_epoch_s
from app.locating.reports import RangeReading, UwbReport, WifiScanReport
from app.locating.site_model import SiteModel
from app.storage.types import datetime_to_epoch, epoch_to_datetime

SiteModels = Callable[[str], SiteModel | None]
_ADAPTERS: dict[type[BaseModel], tuple[TypeAdapter, TypeAdapter]] = {
    model: (TypeAdapter(model), TypeAdapter(list[model])) for model in (UwbReportIn, WifiScanIn)
}


@dataclass
class IngestResult:
    accepted: int
    duplicates: int
    ignored_aps: int
    reports: list[UwbReport | WifiScanReport]


def parse_reports(body: bytes, model: type[BaseModel], *, max_reports: int) -> tuple[list, bool]:
    """A single report or an array of them from a JSON body: (items, whether it was an array).
    400 for a body that is not JSON, 422 naming each bad field, 413 past ``max_reports``."""
    one, many = _ADAPTERS[model]
    is_array = body.lstrip()[:1] == b"["
    items = parse_json(body, many if is_array else one)
    if not is_array:
        return [items], False
    if not items:
        raise LocusError("empty array: send at least one report", field="body")
    if len(items) > max_reports:
        raise TooLarge(f"{len(items)} reports in one request; at most {max_reports} (LOCUS_MAX_REPORTS_PER_REQUEST)",
                       field="body")
    return items, True


def _where(i: int, many: bool, field: str) -> str:
    return f"[{i}].{field}" if many else field


class TagSites:
    """Which site each tag is registered on, cached per process.

    A tag stays on the site it was registered on, so the answer hardly ever changes; an entry
    is trusted while its site's model has the version it was cached under (any deployment edit,
    such as deleting the tag, bumps it). Misses are read in one query. Bounded: past
    ``max_entries`` the cache starts over."""

    def __init__(self, db, site_models: SiteModels, *, max_entries: int = 200_000):
        self._db = db
        self._site_models = site_models
        self._max_entries = max_entries
        self._cache: dict[str, tuple[str, int]] = {}
        self._lock = threading.Lock()

    def lookup(self, tag_ids: set[str]) -> dict[str, str]:
        known: dict[str, str] = {}
        missing = set()
        for tag_id in tag_ids:
            entry = self._cache.get(tag_id)
            model = self._site_models(entry[0]) if entry is not None else None
            if model is not None and model.version == entry[1]:
                known[tag_id] = entry[0]
            else:
                missing.add(tag_id)
        if missing:
            with self._db.transaction() as connection:
                found = repository.tag_sites(connection, missing)
            self.remember(found)
            known.update(found)
        return known

    def remember(self, tags: dict[str, str]) -> None:
        with self._lock:
            if len(self._cache) + len(tags) > self._max_entries:
                self._cache.clear()
            for tag_id, site_id in tags.items():
                model = self._site_models(site_id)
                if model is not None:
                    self._cache[tag_id] = (site_id, model.version)


def resolve_sites(
    known: dict[str, str],
    items: list,
    site_models: SiteModels,
    settings: Settings,
    *,
    many: bool,
    principal: Principal = OPEN,
) -> tuple[list[SiteModel | None], dict[str, str], list[dict]]:
    """The site of each report (given, or implied by its tag as ``known`` says), tags to
    register, errors. A key bound to one site may post for that site only (403)."""
    new_tags: dict[str, str] = {}
    models: list[SiteModel | None] = []
    errors: list[dict] = []
    for i, item in enumerate(items):
        tag_site = known.get(item.tag_id) or new_tags.get(item.tag_id)
        site_id = item.site_id or tag_site
        model = None
        if site_id is not None and not principal.may_use(site_id):
            principal.require_site(site_id, field=_where(i, many, "site_id"))
        if site_id is None:
            errors.append({"field": _where(i, many, "site_id"),
                           "message": f"unknown tag {item.tag_id!r}: name its site_id to register it"})
        elif tag_site is not None and tag_site != site_id:
            errors.append({"field": _where(i, many, "site_id"),
                           "message": f"tag {item.tag_id!r} belongs to site {tag_site!r}, not {site_id!r}"})
        elif (model := site_models(site_id)) is None:
            errors.append({"field": _where(i, many, "site_id"), "message": f"unknown site {site_id!r}"})
        elif tag_site is None:
            if not settings.auto_register_tags:
                errors.append({"field": _where(i, many, "tag_id"),
                               "message": f"unknown tag {item.tag_id!r} (LOCUS_AUTO_REGISTER_TAGS=false)"})
            else:
                new_tags[item.tag_id] = site_id
        models.append(model)
    if len(new_tags) > settings.max_new_tags_per_request:
        raise TooLarge(f"this request would register {len(new_tags)} new tags; at most "
                       f"{settings.max_new_tags_per_request} (LOCUS_MAX_NEW_TAGS_PER_REQUEST): register tags in the "
                       "deployment, or send fewer at once", field="tag_id")
    return models, new_tags, errors


def readings_from_stored(ranges: list[dict] | None, distances_m: list[float] | None,
                         model: SiteModel) -> tuple[RangeReading, ...]:
    """A stored report's ranges in the engine's form: the ``ranges`` form as given, or the
    distance vector's measured (non-zero) elements by anchor index. Anchors the deployment no
    longer has (an edit after the report came in) are left out."""
    if ranges is not None:
        return tuple(
            RangeReading(r["anchor_id"], r["distance_m"], r.get("rx_power_dbm"), r.get("fp_power_dbm"),
                         tuple(r["samples_m"]) if r.get("samples_m") else None)
            for r in ranges if r["anchor_id"] in model.anchor_floor
        )
    readings = []
    for index, distance_m in enumerate(distances_m or ()):
        anchor_id = model.anchor_by_index.get(index) if distance_m else None
        if anchor_id is not None:
            readings.append(RangeReading(anchor_id, distance_m))
    return tuple(readings)


def uwb_report_from_row(row: dict, model: SiteModel) -> UwbReport:
    """The engine's report for a stored ``uwb_measurements`` row (as a dict of its columns)."""
    return UwbReport(model.site_id, row["tag_id"], datetime_to_epoch(row["timestamp"]),
                     readings_from_stored(row["ranges"], row["distances_m"], model), id=row.get("id"),
                     height_m=row.get("height_m"))


def wifi_report_from_row(row: dict, model: SiteModel) -> WifiScanReport:
    known = {b: v for b, v in row["rss"].items() if b in model.ap_columns}
    return WifiScanReport(model.site_id, row["tag_id"], datetime_to_epoch(row["timestamp"]), known, id=row.get("id"))


def uwb_reports(
    items: list[UwbReportIn], models: list[SiteModel | None], settings: Settings, *, many: bool, now_s: float
) -> tuple[list[dict], list[UwbReport], list[dict]]:
    """Check reports against their sites: (rows to store, engine reports, errors).

    Reports whose site is None (already reported as an error) are skipped.
    """
    rows: list[dict] = []
    reports: list[UwbReport] = []
    errors: list[dict] = []
    limit_m = settings.max_distance_m
    for i, (item, model) in enumerate(zip(items, models)):
        if model is None:
            continue
        anchors: list[str] = []
        if item.ranges is not None:
            for j, r in enumerate(item.ranges):
                where = _where(i, many, f"ranges[{j}]")
                if r.anchor_id not in model.anchor_floor:
                    errors.append({"field": f"{where}.anchor_id",
                                   "message": f"unknown anchor {r.anchor_id!r} on site {model.site_id!r}"})
                elif r.distance_m > limit_m:
                    errors.append({"field": f"{where}.distance_m",
                                   "message": f"{r.distance_m} m exceeds the {limit_m} m limit (LOCUS_MAX_DISTANCE_M)"})
                else:
                    anchors.append(r.anchor_id)
            stored_ranges = [r.model_dump(exclude_none=True) for r in item.ranges]
        else:
            for index, distance_m in enumerate(item.distances_m):
                if distance_m == 0:
                    continue
                where = _where(i, many, f"distances_m[{index}]")
                anchor_id = model.anchor_by_index.get(index)
                if anchor_id is None:
                    errors.append({"field": where, "message": f"no anchor with index {index} on site {model.site_id!r}"})
                elif distance_m > limit_m:
                    errors.append({"field": where,
                                   "message": f"{distance_m} m exceeds the {limit_m} m limit (LOCUS_MAX_DISTANCE_M)"})
                else:
                    anchors.append(anchor_id)
            stored_ranges = None
        if len(set(anchors)) != len(anchors):
            errors.append({"field": _where(i, many, "ranges"), "message": "an anchor appears twice in one report"})
        timestamp_s = to_epoch_s(item.timestamp, now_s=now_s)
        row = {
            "site_id": model.site_id, "tag_id": item.tag_id, "timestamp": epoch_to_datetime(timestamp_s),
            "gateway_id": item.gateway_id, "seq": item.seq, "ranges": stored_ranges,
            "distances_m": item.distances_m, "height_m": item.height_m,
        }
        rows.append(row)
        reports.append(UwbReport(model.site_id, item.tag_id, timestamp_s,
                                 readings_from_stored(stored_ranges, item.distances_m, model), height_m=item.height_m))
    return rows, reports, errors


def wifi_reports(
    items: list[WifiScanIn], models: list[SiteModel], *, now_s: float, max_aps: int | None = None, many: bool = False
) -> tuple[list[dict], list[WifiScanReport], int]:
    """(rows to store, engine reports, how many AP entries were unknown and ignored)."""
    rows: list[dict] = []
    reports: list[WifiScanReport] = []
    ignored = 0
    for i, (item, model) in enumerate(zip(items, models)):
        if max_aps is not None and len(item.rss) > max_aps:
            raise TooLarge(f"scan names {len(item.rss)} APs; at most {max_aps} (LOCUS_MAX_APS_PER_SCAN)",
                           field=_where(i, many, "rss"))
        # APs the deployment does not list (a neighbour's router) are ignored and counted; only
        # the known ones are stored, so a scan full of strangers costs nothing to keep.
        known = {b: v for b, v in item.rss.items() if b in model.ap_columns}
        ignored += len(item.rss) - len(known)
        timestamp_s = to_epoch_s(item.timestamp, now_s=now_s)
        rows.append({"site_id": model.site_id, "tag_id": item.tag_id,
                     "timestamp": epoch_to_datetime(timestamp_s), "rss": known})
        reports.append(WifiScanReport(model.site_id, item.tag_id, timestamp_s, known))
    return rows, reports, ignored


def _store_reports(table: str, connection, payloads: list[tuple[list[dict], dict[str, str], list]]) -> list:
    """Several requests' reports of one ``table`` in one statement: (rows, new tags, captured
    survey fingerprints) each; returns each request's row ids (None for a duplicate, also of
    a report an earlier request of the same group carried)."""
    from app.survey.sessions import store_fingerprints

    new_tags: dict[str, str] = {}
    rows: list[dict] = []
    captured: list = []
    for request_rows, request_tags, request_captured in payloads:
        for tag_id, site_id in request_tags.items():
            new_tags.setdefault(tag_id, site_id)  # the first registration wins, as it would alone
        rows += request_rows
        captured += request_captured
    repository.register_tags(connection, new_tags)
    ids = (repository.insert_uwb if table == "uwb" else repository.insert_wifi)(connection, rows)
    fresh = [c for c, report_id in zip(captured, ids) if c is not None and report_id is not None]
    if fresh:
        store_fingerprints(connection, fresh)
    out, start = [], 0
    for request_rows, _, _ in payloads:
        out.append(ids[start : start + len(request_rows)])
        start += len(request_rows)
    return out


class Ingestion:
    """A request's reports validated and stored: ``uwb`` and ``wifi`` (from HTTP and MQTT)."""

    def __init__(self, db, site_models: SiteModels, settings: Settings, writer):
        """``writer``: the process's :class:`~app.storage.writer.GroupWriter`."""
        from app.survey.sessions import SurveyCapture

        self.site_models = site_models
        self.settings = settings
        self.tags = TagSites(db, site_models)
        self.writer = writer
        self.surveys = SurveyCapture(db)
        for table in ("uwb", "wifi"):
            writer.merging(f"reports:{table}", functools.partial(_store_reports, table))
        # Requests wait here for their group commit; their own threads, so a burst of posts
        # never holds up the locator's (the event loop's default executor).
        self._executor = ThreadPoolExecutor(max_workers=32, thread_name_prefix="locus-ingest")

    async def run(self, work: Callable[[], IngestResult]) -> IngestResult:
        """``work`` on an ingestion thread, in the caller's context (its request id)."""
        context = contextvars.copy_context()
        return await asyncio.get_running_loop().run_in_executor(self._executor, context.run, work)

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)

    def _store(self, table: str, rows: list[dict], new_tags: dict[str, str]) -> list[int | None]:
        """Store the rows (and the fingerprints of tags that are surveying, in the same
        transaction); each row's id, None for a duplicate. Requests waiting together are
        stored together (:func:`_store_reports`)."""
        if not rows and not new_tags:
            return []
        captured = self.surveys.fingerprints(table, rows, self.site_models)
        return self.writer.write_merged(f"reports:{table}", (rows, new_tags, captured), size=len(rows))

    def _sites(self, items: list, *, many: bool, principal: Principal):
        known = self.tags.lookup({item.tag_id for item in items})
        return resolve_sites(known, items, self.site_models, self.settings, many=many, principal=principal)

    def uwb(self, items: list[UwbReportIn], *, many: bool, principal: Principal = OPEN) -> IngestResult:
        models, new_tags, errors = self._sites(items, many=many, principal=principal)
        rows, reports, report_errors = uwb_reports(items, models, self.settings, many=many, now_s=time.time())
        errors += report_errors
        if errors:
            raise LocusError.from_errors(errors)
        # A repeat of (gateway_id, seq) inside this request counts as a duplicate too.
        unique_rows, unique_reports, seen_keys = [], [], set()
        for row, report in zip(rows, reports):
            key = (row["gateway_id"], row["seq"])
            if row["gateway_id"] is not None and row["seq"] is not None:
                if key in seen_keys:
                    continue
                seen_keys.add(key)
            unique_rows.append(row)
            unique_reports.append(report)
        ids = self._store("uwb", unique_rows, new_tags)
        self.tags.remember(new_tags)
        stored = [report.with_id(report_id) for report, report_id in zip(unique_reports, ids) if report_id is not None]
        return IngestResult(accepted=len(stored), duplicates=len(items) - len(stored), ignored_aps=0, reports=stored)

    def wifi(self, items: list[WifiScanIn], *, many: bool, principal: Principal = OPEN) -> IngestResult:
        models, new_tags, errors = self._sites(items, many=many, principal=principal)
        if errors:
            raise LocusError.from_errors(errors)
        rows, reports, ignored = wifi_reports(items, models, now_s=time.time(), max_aps=self.settings.max_aps_per_scan,
                                              many=many)
        ids = self._store("wifi", rows, new_tags)
        self.tags.remember(new_tags)
        stored = [report.with_id(report_id) for report, report_id in zip(reports, ids)]
        return IngestResult(accepted=len(rows), duplicates=0, ignored_aps=ignored, reports=stored)
