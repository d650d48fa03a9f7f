"""Replay a test file through the same validation and engine the server runs.

The instance is fresh and in memory: the deployment file is validated as an import would
be, training lines become the site's survey, and test lines go through the ingestion
schemas and the engine in time order, in batches as the locator would see them. Storage is
the only part left out; it does not change a fix.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pydantic import TypeAdapter, ValidationError

from app.config import Settings
from app.deployment.schemas import DeploymentDocument
from app.deployment.validation import validate_deployment
from app.errors import LocusError, validation_errors
from app.evaluation import metrics
from app.ingestion.schemas import UwbReportIn, WifiScanIn
from app.ingestion.service import uwb_reports, wifi_reports
from app.estimation.methods import METHODS
from app.locating.engine import NOT_SCORED, Engine, EngineSettings
from app.locating.reports import Fix, UwbReport, WifiScanReport
from app.locating.site_model import SiteModel
from app.locating.training import train_site
from app.survey.service import parse_lines as parse_survey_lines

TEST_KINDS = {"uwb": UwbReportIn, "wifi": WifiScanIn}
SCORING_KEYS = ("kind", "truth")


@dataclass
class EvalResult:
    summary: dict
    fixes: list[Fix | None]
    truths: list[dict]
    errors_m: np.ndarray
    point_rows: list[dict] = field(default_factory=list)


def build_site(doc_json: dict, train_lines: list[dict], *, settings: Settings,
               method: str = "auto") -> tuple[DeploymentDocument, SiteModel]:
    """The site of a test file, its survey models for ``method`` trained (the same
    ``train_site`` the server runs in the background; here it finishes before replaying)."""
    try:
        doc = DeploymentDocument.model_validate(doc_json)
    except ValidationError as exc:
        raise LocusError.from_errors(validation_errors(exc.errors())) from None
    validate_deployment(doc)
    wifi_rows, uwb_rows, errors = parse_survey_lines(train_lines, doc)
    if errors:
        raise LocusError.from_errors([{**e, "field": f"train{e['field']}"} for e in errors])
    fingerprints = [{"floor": r["floor_id"], "x_m": r["x_m"], "y_m": r["y_m"], "rss": r["rss"],
                     "rp_id": r["rp_id"]} for r in wifi_rows]
    uwb_prints = [{"zone": r["zone_id"], "distances_m": r["distances_m"], "x_m": r["x_m"], "y_m": r["y_m"],
                   "ranges": r["ranges"]} for r in uwb_rows]
    model = SiteModel.from_deployment(doc.dump())
    model.trained = train_site(model, fingerprints, uwb_prints, methods={method},
                               settings=EngineSettings.from_settings(settings, method=method))
    return doc, model


def _parse_test_line(i: int, line: dict, model: SiteModel, settings: Settings):
    kind = line.get("kind")
    schema = TEST_KINDS.get(kind)
    if schema is None:
        raise LocusError(f"expected kind 'uwb' or 'wifi', got {kind!r}", field=f"test[{i}].kind")
    payload = {k: v for k, v in line.items() if k not in SCORING_KEYS}
    payload.setdefault("site_id", model.site_id)
    try:
        item = TypeAdapter(schema).validate_python(payload)
    except ValidationError as exc:
        raise LocusError.from_errors(validation_errors(exc.errors(), prefix=[f"test[{i}]"])) from None
    if kind == "uwb":
        _, reports, errors = uwb_reports([item], [model], settings, many=False, now_s=0.0)
        if errors:
            raise LocusError.from_errors([{**e, "field": f"test[{i}].{e['field']}"} for e in errors])
    else:
        _, reports, _ = wifi_reports([item], [model], now_s=0.0)
    return reports[0]


def horizontal_error_m(fix: Fix | None, truth: dict) -> float:
    if fix is None or "x_m" not in truth or "y_m" not in truth:
        return math.nan
    return math.hypot(fix.x_m - truth["x_m"], fix.y_m - truth["y_m"])


def evaluate(
    doc_json: dict,
    train_lines: list[dict],
    test_lines: list[dict],
    *,
    method: str = "auto",
    settings: Settings | None = None,
    batch_size: int = 256,
    progress: Callable[[int, int], None] | None = None,
) -> EvalResult:
    settings = settings or Settings(database_url="sqlite://")
    _doc, model = build_site(doc_json, train_lines, settings=settings, method=method)
    engine = Engine(lambda site_id: model if site_id == model.site_id else None,
                    EngineSettings.from_settings(settings, method=method))
    scored = [(i, line) for i, line in enumerate(test_lines) if line.get("kind") in TEST_KINDS]
    reports = [_parse_test_line(i, line, model, settings) for i, line in scored]
    truths = [line.get("truth") or {} for _, line in scored]
    fixes: list[Fix | None] = [None] * len(reports)
    reasons: list[str | None] = [None] * len(reports)
    for start in range(0, len(reports), batch_size):
        result = engine.locate(reports[start : start + batch_size])
        for fix, index in zip(result.fixes, result.report_indices):
            fixes[start + index] = fix
        reasons[start : start + len(result.reasons)] = result.reasons
        if progress:
            progress(min(start + batch_size, len(reports)), len(reports))
    # A line the method does not use (a WiFi scan under a UWB-only method, or one a fresh UWB
    # fix superseded) is not scored: n counts the lines the system positions from. Under a
    # method that uses both kinds, a scan followed by its tag's ranging round of the same
    # instant (same truth, within the pairing window) is one epoch, scored at its last report.
    keep = [reason not in NOT_SCORED for reason in reasons]
    if METHODS[method].combine is not None:
        for k in range(len(reports) - 1):
            a, b = reports[k], reports[k + 1]
            if (isinstance(a, WifiScanReport) and isinstance(b, UwbReport) and a.tag_id == b.tag_id
                    and truths[k] == truths[k + 1] and 0 <= b.timestamp_s - a.timestamp_s <= engine.settings.pair_window_s):
                keep[k] = False
    n_lines = len(reports)
    fixes = [f for f, k in zip(fixes, keep) if k]
    truths = [t for t, k in zip(truths, keep) if k]
    errors_m = np.array([horizontal_error_m(f, t) for f, t in zip(fixes, truths)])
    # Hit rates are over the fixes: a line without a fix counts in n - n_fixed, not as a miss.
    floor_hits = [None if "floor" not in t or f is None else f.floor == t["floor"] for f, t in zip(fixes, truths)]
    zone_hits = [None if "zone" not in t or f is None else f.zone_id == t["zone"] for f, t in zip(fixes, truths)]
    summary = metrics.summarize(
        errors_m, n=len(fixes), floor_hits=floor_hits, zone_hits=zone_hits,
        methods=[f.method for f in fixes if f is not None],
    )
    summary["n_lines"] = n_lines
    # Is accuracy_m honest? For a circular Gaussian error, the 1-sigma radius (DRMS) holds
    # about 63% of the errors; far less means the estimator is overconfident.
    claimed = np.array([np.nan if f is None or f.accuracy_m is None else f.accuracy_m for f in fixes])
    judged = np.isfinite(claimed) & np.isfinite(errors_m)
    summary["accuracy_coverage"] = round(float(np.mean(errors_m[judged] <= claimed[judged])), 4) if judged.any() else None
    point_ids = [str(t.get("rp_id") or f"{t.get('floor')}:{t.get('x_m')}:{t.get('y_m')}") for t in truths]
    rows = metrics.per_point(errors_m, point_ids)
    repeated = sum(r["n"] for r in rows) > len(rows)  # per-point figures mean something only when points repeat
    summary["per_point"] = metrics.per_point_summary(rows) if repeated else None
    return EvalResult(summary=summary, fixes=fixes, truths=truths, errors_m=errors_m, point_rows=rows if repeated else [])
