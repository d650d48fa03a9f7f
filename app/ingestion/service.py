"""Ingestion: validate a whole request against the deployment, then store it at once.

Nothing of a request is stored unless every report in it is valid; the caller's unit of work
commits. The reports come back in the engine's plain form for the locator.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from pydantic import BaseModel, TypeAdapter, ValidationError
from sqlalchemy.orm import Session

from app.config import Settings
from app.errors import LocusError, validation_errors
from app.ingestion import repository
from app.ingestion.schemas import UwbReportIn, WifiScanIn, to_epoch_s
from app.locating.reports import RangeReading, UwbReport, WifiScanReport
from app.locating.site_model import SiteModel
from app.storage.types import epoch_to_datetime

SiteModels = Callable[[str], SiteModel | None]


@dataclass
class IngestResult:
    accepted: int
    duplicates: int
    ignored_aps: int
    reports: list[UwbReport | WifiScanReport]


def parse_payload(payload: object, model: type[BaseModel], *, max_reports: int) -> list:
    """A single report or an array of them, validated; errors name the field."""
    many = isinstance(payload, list)
    items = payload if many else [payload]
    if not items:
        raise LocusError("empty array: send at least one report", field="body")
    if len(items) > max_reports:
        raise LocusError(
            f"{len(items)} reports in one request; at most {max_reports} (LOCUS_MAX_REPORTS_PER_REQUEST)",
            status=413,
            field="body",
        )
    try:
        return TypeAdapter(list[model]).validate_python(items)
    except ValidationError as exc:
        errors = validation_errors(exc.errors())
        if not many:  # "[0].ranges" reads oddly for a single object
            for error in errors:
                error["field"] = error["field"].removeprefix("[0]").removeprefix(".") or "body"
        raise LocusError.from_errors(errors) from None


def _where(i: int, many: bool, field: str) -> str:
    return f"[{i}].{field}" if many else field


def resolve_sites(
    session: Session,
    items: list,
    site_models: SiteModels,
    settings: Settings,
    *,
    many: bool,
) -> tuple[list[SiteModel | None], dict[str, str], list[dict]]:
    """The site of each report (given, or implied by its tag), tags to register, errors."""
    known = repository.tag_sites(session, {item.tag_id for item in items})
    new_tags: dict[str, str] = {}
    models: list[SiteModel | None] = []
    errors: list[dict] = []
    for i, item in enumerate(items):
        tag_site = known.get(item.tag_id) or new_tags.get(item.tag_id)
        site_id = item.site_id or tag_site
        model = None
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
    return models, new_tags, errors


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
        readings: list[RangeReading] = []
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
                    readings.append(RangeReading(r.anchor_id, r.distance_m, r.rx_power_dbm, r.fp_power_dbm,
                                                 tuple(r.samples_m) if r.samples_m else None))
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
                    readings.append(RangeReading(anchor_id, distance_m))
            stored_ranges = None
        if len({r.anchor_id for r in readings}) != len(readings):
            errors.append({"field": _where(i, many, "ranges"), "message": "an anchor appears twice in one report"})
        timestamp_s = to_epoch_s(item.timestamp, now_s=now_s)
        rows.append({
            "site_id": model.site_id, "tag_id": item.tag_id, "timestamp": epoch_to_datetime(timestamp_s),
            "gateway_id": item.gateway_id, "seq": item.seq, "ranges": stored_ranges,
            "distances_m": item.distances_m,
        })
        reports.append(UwbReport(model.site_id, item.tag_id, timestamp_s, tuple(readings)))
    return rows, reports, errors


def wifi_reports(
    items: list[WifiScanIn], models: list[SiteModel], *, now_s: float
) -> tuple[list[dict], list[WifiScanReport], int]:
    """(rows to store, engine reports, how many AP entries were unknown and ignored)."""
    rows: list[dict] = []
    reports: list[WifiScanReport] = []
    ignored = 0
    for item, model in zip(items, models):
        # APs the deployment does not list (a neighbour's router) are ignored and counted.
        known = {b: v for b, v in item.rss.items() if b in model.ap_columns}
        ignored += len(item.rss) - len(known)
        timestamp_s = to_epoch_s(item.timestamp, now_s=now_s)
        rows.append({"site_id": model.site_id, "tag_id": item.tag_id,
                     "timestamp": epoch_to_datetime(timestamp_s), "rss": item.rss})
        reports.append(WifiScanReport(model.site_id, item.tag_id, timestamp_s, known))
    return rows, reports, ignored


def ingest_uwb(session: Session, payload: object, site_models: SiteModels, settings: Settings) -> IngestResult:
    many = isinstance(payload, list)
    items: list[UwbReportIn] = parse_payload(payload, UwbReportIn, max_reports=settings.max_reports_per_request)
    models, new_tags, errors = resolve_sites(session, items, site_models, settings, many=many)
    rows, reports, report_errors = uwb_reports(items, models, settings, many=many, now_s=time.time())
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
    repository.register_tags(session, new_tags)
    stored = repository.insert_uwb(session, unique_rows)
    if stored is not None:
        keep = [
            row["gateway_id"] is None or row["seq"] is None or (row["gateway_id"], row["seq"]) in stored
            for row in unique_rows
        ]
        unique_reports = [r for r, k in zip(unique_reports, keep) if k]
    return IngestResult(
        accepted=len(unique_reports), duplicates=len(items) - len(unique_reports), ignored_aps=0, reports=unique_reports
    )


def ingest_wifi(session: Session, payload: object, site_models: SiteModels, settings: Settings) -> IngestResult:
    many = isinstance(payload, list)
    items: list[WifiScanIn] = parse_payload(payload, WifiScanIn, max_reports=settings.max_reports_per_request)
    models, new_tags, errors = resolve_sites(session, items, site_models, settings, many=many)
    if errors:
        raise LocusError.from_errors(errors)
    rows, reports, ignored = wifi_reports(items, models, now_s=time.time())
    repository.register_tags(session, new_tags)
    repository.insert_wifi(session, rows)
    return IngestResult(accepted=len(rows), duplicates=0, ignored_aps=ignored, reports=reports)
