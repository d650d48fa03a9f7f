"""Survey import: validate every line against the deployment, then store all or nothing."""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable

from pydantic import TypeAdapter, ValidationError
from sqlalchemy.orm import Session

from app.deployment import repository as deployment_repository
from app.deployment.schemas import DeploymentDocument
from app.deployment.service import export_document
from app.errors import LocusError, validation_errors
from app.survey import repository
from app.survey.formats import SurveyFile
from app.survey.schemas import SurveySummary, UwbFingerprintIn, WifiFingerprintIn

_line_adapter = TypeAdapter(WifiFingerprintIn | UwbFingerprintIn)
SURVEY_KINDS = ("wifi_fingerprint", "uwb_fingerprint")
_INDEX = re.compile(r"^\[(\d+)\]")


def parse_lines(lines: Iterable[dict], doc: DeploymentDocument) -> tuple[list[dict], list[dict], list[dict]]:
    """Validate survey lines against ``doc``: (wifi rows, uwb rows, errors)."""
    floors = {f.id for f in doc.floors}
    zones = {z.id for z in doc.zones}
    indexes = {a.index for a in doc.anchors}
    index_of = {a.id: a.index for a in doc.anchors}
    aps = {ap.bssid for ap in doc.wifi_aps}
    wifi_rows: list[dict] = []
    uwb_rows: list[dict] = []
    errors: list[dict] = []
    for i, line in enumerate(lines):
        if not isinstance(line, dict) or line.get("kind") not in SURVEY_KINDS:
            kind = line.get("kind") if isinstance(line, dict) else None
            errors.append({"field": f"[{i}].kind", "message": f"expected one of {list(SURVEY_KINDS)}, got {kind!r}"})
            continue
        try:
            item = _line_adapter.validate_python(line)
        except ValidationError as exc:
            errors += validation_errors(exc.errors(), prefix=[i])
            continue
        if item.site_id is not None and item.site_id != doc.site.id:
            errors.append({"field": f"[{i}].site_id", "message": f"line is for site {item.site_id!r}, not {doc.site.id!r}"})
        elif isinstance(item, WifiFingerprintIn):
            if item.floor not in floors:
                errors.append({"field": f"[{i}].floor", "message": f"unknown floor {item.floor!r}"})
                continue
            rss = {b: v for b, v in item.rss.items() if b in aps}
            wifi_rows.append({"floor_id": item.floor, "x_m": item.x_m, "y_m": item.y_m, "rp_id": item.rp_id, "rss": rss})
        else:
            if item.zone not in zones:
                errors.append({"field": f"[{i}].zone", "message": f"unknown zone {item.zone!r}"})
                continue
            if item.ranges is not None:
                vector, error = _ranges_vector(item.ranges, index_of)
                if error:
                    errors.append({"field": f"[{i}].ranges{error[0]}", "message": error[1]})
                    continue
                uwb_rows.append({"zone_id": item.zone, "distances_m": vector, "x_m": item.x_m, "y_m": item.y_m,
                                 "ranges": [r.model_dump(exclude_none=True) for r in item.ranges]})
                continue
            bad = [j for j, d in enumerate(item.distances_m) if d > 0 and j not in indexes]
            if bad:
                errors.append({"field": f"[{i}].distances_m[{bad[0]}]", "message": f"no anchor with index {bad[0]}"})
                continue
            uwb_rows.append({"zone_id": item.zone, "distances_m": item.distances_m, "x_m": item.x_m, "y_m": item.y_m,
                             "ranges": None})
    return wifi_rows, uwb_rows, errors


def _ranges_vector(ranges, index_of: dict[str, int]) -> tuple[list[float], tuple[str, str] | None]:
    """The FAUL distance vector of a ``ranges`` report (element i = anchor with index i, 0 =
    not measured), or the (field suffix, message) of its first bad range."""
    seen: set[str] = set()
    for j, r in enumerate(ranges):
        if r.anchor_id not in index_of:
            return [], (f"[{j}].anchor_id", f"unknown anchor {r.anchor_id!r}")
        if r.anchor_id in seen:
            return [], (f"[{j}].anchor_id", f"anchor {r.anchor_id!r} appears twice in one report")
        seen.add(r.anchor_id)
    vector = [0.0] * (max(index_of.values(), default=-1) + 1)
    for r in ranges:
        vector[index_of[r.anchor_id]] = r.distance_m
    return vector, None


def _relabel(errors: list[dict], where: Callable[[int], str]) -> list[dict]:
    """Field paths ``[i].x`` renamed after where line ``i`` came from (``line 7.x``, ``row 3.x``)."""
    for error in errors:
        found = _INDEX.match(error["field"])
        if found:
            error["field"] = where(int(found.group(1))) + error["field"][found.end():]
    return errors


def import_lines(
    session: Session,
    site_id: str,
    lines: Iterable[dict],
    *,
    progress: Callable[[int], None] | None = None,
    where: Callable[[int], str] | None = None,
    skipped: dict[str, int] | None = None,
) -> SurveySummary:
    """Validate ``lines`` against the site's deployment and store every one, or none (a 422
    naming each bad line, by ``where`` it came from when given)."""
    doc = export_document(session, site_id)
    wifi_rows, uwb_rows, errors = parse_lines(lines, doc)
    if errors:
        raise LocusError.from_errors(_relabel(errors, where) if where else errors)
    if not (wifi_rows or uwb_rows):
        raise LocusError("no survey lines given", field="body")
    chunk = 2000
    for start in range(0, len(wifi_rows), chunk):
        repository.add_wifi(session, site_id, wifi_rows[start : start + chunk])
        if progress:
            progress(min(start + chunk, len(wifi_rows)))
    for start in range(0, len(uwb_rows), chunk):
        repository.add_uwb(session, site_id, uwb_rows[start : start + chunk])
        if progress:
            progress(len(wifi_rows) + min(start + chunk, len(uwb_rows)))
    deployment_repository.bump_version(session, site_id)
    result = summary(session, site_id)
    result.added = len(wifi_rows) + len(uwb_rows)
    result.skipped = dict(skipped or {})
    return result


def import_file(session: Session, site_id: str, survey: SurveyFile, *,
                progress: Callable[[int], None] | None = None) -> SurveySummary:
    """Store a survey file's lines (:func:`app.survey.formats.read`), all or none."""
    return import_lines(session, site_id, survey.lines, progress=progress, where=survey.where, skipped=survey.skipped)


def summary(session: Session, site_id: str) -> SurveySummary:
    wifi, uwb = repository.counts(session, site_id)
    return SurveySummary(
        site_id=site_id,
        wifi_fingerprints=sum(wifi.values()),
        uwb_fingerprints=sum(uwb.values()),
        wifi_by_floor=wifi,
        uwb_by_zone=uwb,
    )


def clear(session: Session, site_id: str) -> int:
    export_document(session, site_id)  # 404 for an unknown site
    n = repository.clear(session, site_id)
    deployment_repository.bump_version(session, site_id)
    return n
