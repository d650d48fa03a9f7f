"""Is a site's survey good enough? (issue 12 item 4)

From a site's deployment and survey rows (plain data, as :mod:`app.survey.repository`
reads them), four figures an integrator checks before going live:

- **hold-out accuracy**: a fifth of the surveyed WiFi positions (whole positions, so no
  near-duplicate scan of a test point is trained on) is kept out, the site's WiFi method is
  fitted on the rest and replayed on them through :func:`app.evaluation.runner.evaluate`,
  the same pipeline ``locus eval`` and the server run; and per method (:func:`method_holdout`),
  WiFi methods on the WiFi scans and UWB methods on the labelled UWB fingerprints;
- **accuracy per reference point**, seed 001 eq. 1 (of the scans classified as RP r, the
  fraction taken at r; out-of-fold, never the training accuracy), with a kNN RP classifier;
- **zone identification against fingerprint density** (seed 000 Fig. 7): a fifth of each
  zone's distance fingerprints are queries, the zone database is drawn from the rest at
  increasing densities, and FAUL's zone vote (eq. 3) is scored on the queries;
- **fingerprint density per zone**, with a warning below seed 000's 50 fingerprints/m2 (the
  density its sub-decimetre 1- and 0-PLOS results needed).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from app.estimation.faul import FaulLocator
from app.estimation.geometry import polygon_area_m2
from app.estimation.wifi import scan_groups
from app.estimation.wifi_models import RP_CLASSIFIERS, cross_val_predict_rp, rp_accuracy_by_cv
from app.locating.site_model import SiteModel

#: Seed 000 (§5, Fig. 7): the zone fingerprint density behind sub-decimetre 1- and 0-PLOS fixes.
FAUL_DENSITY_PER_M2 = 50.0
#: Densities (fingerprints per m2) at which zone identification is scored.
DENSITIES_PER_M2 = (1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0)
HELD_OUT_SHARE = 0.2
#: Fewer surveyed WiFi positions than this hold none out (the figure would be noise).
MIN_POSITIONS = 10


def _position_key(row: dict) -> str:
    return str(row.get("rp_id") or f"{row['floor']}:{row['x_m']:.2f}:{row['y_m']:.2f}")


def holdout_split(keys: list[str], *, share: float = HELD_OUT_SHARE, seed: int = 0) -> np.ndarray:
    """(n,) bool, True for rows held out: ``share`` of the distinct ``keys`` (positions), drawn
    at random with ``seed``, every row of a drawn position."""
    distinct = list(dict.fromkeys(keys))
    rng = np.random.default_rng(seed)
    n_out = max(1, int(round(share * len(distinct))))
    held = set(rng.permutation(len(distinct))[:n_out].tolist())
    index = {key: i for i, key in enumerate(distinct)}
    return np.array([index[k] in held for k in keys], dtype=bool)


def wifi_holdout(doc: dict, wifi_rows: list[dict], *, settings, method: str = "wifi", seed: int = 0) -> dict | None:
    """Hold-out accuracy of ``method`` on the WiFi survey (None below :data:`MIN_POSITIONS`)."""
    from app.evaluation.runner import evaluate

    keys = [_position_key(r) for r in wifi_rows]
    if len(set(keys)) < MIN_POSITIONS:
        return None
    held = holdout_split(keys, seed=seed)
    train = [{"kind": "wifi_fingerprint", "floor": r["floor"], "x_m": r["x_m"], "y_m": r["y_m"], "rss": r["rss"],
              **({"rp_id": r["rp_id"]} if r.get("rp_id") else {})} for r, out in zip(wifi_rows, held) if not out]
    test = [{"kind": "wifi", "tag_id": f"holdout-{i}", "timestamp": 1_000_000_000.0 + i, "rss": r["rss"],
             "truth": {"x_m": r["x_m"], "y_m": r["y_m"], "floor": r["floor"]}}
            for i, (r, out) in enumerate(zip(wifi_rows, held)) if out]
    result = evaluate(doc, train, test, method=method, settings=settings)
    s = result.summary
    errors = result.errors_m[np.isfinite(result.errors_m)]
    return {"method": method, "held_out_share": HELD_OUT_SHARE, "positions_held_out": int(len(set(
            k for k, out in zip(keys, held) if out))), "positions": len(set(keys)), "scans_held_out": len(test),
            "n_fixed": s["n_fixed"], "mean_error_m": s["mde_m"], "median_error_m": _round(np.median(errors)),
            "p90_error_m": _round(np.percentile(errors, 90)), "rmse_m": s["rmse_m"],
            "floor_hit_rate": s.get("floor_hit_rate"), "errors_m": [round(float(e), 3) for e in np.sort(errors)]}


#: Methods compared in the per-method hold-out, by the survey lines they are tested on.
WIFI_METHODS = ("wifi",)
UWB_METHODS = ("lss", "uwb", "auto")


def method_holdout(doc: dict, wifi_rows: list[dict], uwb_rows: list[dict], *, settings, seed: int = 0) -> list[dict]:
    """Per method, the accuracy on a held-out fifth of the surveyed positions: WiFi methods on
    the WiFi scans, UWB methods on the labelled UWB fingerprints (``ranges`` at a known point),
    each replayed as test lines through :func:`app.evaluation.runner.evaluate` with the rest of
    the survey as its training file."""
    from app.evaluation.runner import evaluate
    from app.survey.formats import uwb_line, wifi_line

    out = []
    labelled = [r for r in uwb_rows if r.get("ranges") and r.get("x_m") is not None and r.get("y_m") is not None]
    floor_of_zone = {z["id"]: z["floor"] for z in doc.get("zones", [])}
    cases = [("wifi", wifi_rows, WIFI_METHODS), ("uwb", labelled, UWB_METHODS)]
    for kind, rows, methods in cases:
        keys = [_position_key({"floor": r.get("floor") or floor_of_zone.get(r.get("zone"), ""), **r}) for r in rows]
        if len(set(keys)) < MIN_POSITIONS:
            continue
        held = holdout_split(keys, seed=seed)
        out_ids = {id(r) for r, h in zip(rows, held) if h}
        train = [wifi_line(r) for r in wifi_rows if id(r) not in out_ids] + \
                [uwb_line(r) for r in uwb_rows if id(r) not in out_ids]
        if kind == "wifi":
            test = [{"kind": "wifi", "tag_id": f"holdout-{i}", "timestamp": 1_000_000_000.0 + i, "rss": r["rss"],
                     "truth": {"x_m": r["x_m"], "y_m": r["y_m"], "floor": r["floor"]}}
                    for i, (r, h) in enumerate(zip(rows, held)) if h]
        else:
            test = [{"kind": "uwb", "tag_id": f"holdout-{i}", "timestamp": 1_000_000_000.0 + i,
                     "ranges": r["ranges"], "truth": {"x_m": r["x_m"], "y_m": r["y_m"]}}
                    for i, (r, h) in enumerate(zip(rows, held)) if h]
        for method in methods:
            result = evaluate(doc, train, test, method=method, settings=settings)
            errors = result.errors_m[np.isfinite(result.errors_m)]
            s = result.summary
            out.append({"method": method, "tested_on": kind, "n": len(test), "n_fixed": s["n_fixed"],
                        "mean_error_m": s["mde_m"], "median_error_m": _round(np.median(errors)) if errors.size else None,
                        "p90_error_m": _round(np.percentile(errors, 90)) if errors.size else None,
                        "floor_hit_rate": s.get("floor_hit_rate"), "accuracy_coverage": s.get("accuracy_coverage")})
    return out


def rp_accuracy(site: SiteModel, wifi_rows: list[dict], *, tag_height_m: float) -> list[dict]:
    """Seed 001 eq. 1 per reference point (by predicted RP, out-of-fold over 3 folds), from a
    kNN RP classifier; empty with fewer than 2 points or 6 scans."""
    survey = site.wifi_survey(wifi_rows, tag_height_m=tag_height_m)
    labels = scan_groups(survey)
    points = list(dict.fromkeys(labels.tolist()))
    if len(points) < 2 or survey.n_scans < 6:
        return []
    factory = RP_CLASSIFIERS["knn"]
    predictions = cross_val_predict_rp(factory, survey.rss_dbm, labels, folds=3, rng=0,
                                       positions_m=survey.scan_positions_m, floors=survey.scan_floors)
    accuracy = rp_accuracy_by_cv(factory, survey.rss_dbm, labels, by="predicted", predictions=predictions)
    out = []
    for rp in points:
        at = labels == rp
        x_m, y_m = survey.scan_positions_m[at][0]
        # A point with one scan is never in a training fold when it is tested: eq. 1 says
        # nothing about it (None), rather than a 0 that blames the point.
        out.append({"rp": str(rp), "floor": str(survey.scan_floors[at][0]), "x_m": float(x_m), "y_m": float(y_m),
                    "scans": int(at.sum()), "accuracy": _round(accuracy.get(rp)) if at.sum() >= 2 else None})
    return out


def zone_density(site: SiteModel, uwb_rows: list[dict]) -> list[dict]:
    """Zone fingerprints per m2 of each zone of the deployment, with a warning below
    :data:`FAUL_DENSITY_PER_M2`."""
    counts: dict[str, int] = {}
    for row in uwb_rows:
        if row.get("zone"):
            counts[row["zone"]] = counts.get(row["zone"], 0) + 1
    out = []
    for floor in site.floors.values():
        for zone_id, polygon in zip(floor.zone_ids, floor.zone_polygons_m):
            area = polygon_area_m2(polygon)
            n = counts.get(zone_id, 0)
            density = n / area if area > 0 else math.nan
            warning = None
            if len(site.los_sets.get(zone_id, ())) != 3:
                warning = "no complete LOS-set: FAUL does not serve this zone"
            elif density < FAUL_DENSITY_PER_M2:
                warning = (f"{density:.1f} fingerprints/m2 is below the {FAUL_DENSITY_PER_M2:g}/m2 FAUL needs for "
                           f"sub-decimetre fixes with 0 or 1 primary anchors in LOS (seed 000)")
            out.append({"zone": zone_id, "floor": floor.id, "area_m2": _round(area), "fingerprints": n,
                        "density_per_m2": _round(density), "warning": warning,
                        "polygon_m": [[round(float(x), 3), round(float(y), 3)] for x, y in polygon[:, :2]]})
    return out


def zone_identification_by_density(site: SiteModel, uwb_rows: list[dict], *, tag_height_m: float,
                                   densities_per_m2=DENSITIES_PER_M2, seed: int = 0) -> list[dict]:
    """Seed 000 Fig. 7 on the site's own survey: FAUL's zone identification accuracy on a
    held-out fifth of each zone's fingerprints, the zone database drawn at each density from
    the rest (pooled over floors; a density no zone can supply ends the curve)."""
    rng = np.random.default_rng(seed)
    curve = {d: [0, 0] for d in densities_per_m2}  # density -> [right, asked]
    reached = {d: False for d in densities_per_m2}
    for floor in site.floors.values():
        by_zone: dict[str, list[dict]] = {}
        for row in uwb_rows:
            if row.get("zone") in floor.zone_ids and len(site.los_sets.get(row["zone"], ())) == 3:
                by_zone.setdefault(row["zone"], []).append(row)
        if len(by_zone) < 1:
            continue
        queries, pools = [], {}
        for zone_id, rows in by_zone.items():
            order = rng.permutation(len(rows))
            n_query = max(1, int(round(HELD_OUT_SHARE * len(rows)))) if len(rows) >= 2 else 0
            queries += [rows[i] for i in order[:n_query]]
            pools[zone_id] = [rows[i] for i in order[n_query:]]
        if not queries:
            continue
        asked = site.floor_survey(floor, queries, tag_height_m=tag_height_m)
        areas = {z: polygon_area_m2(floor.zone_polygon(z)) for z in pools}
        for density in densities_per_m2:
            wanted = {z: max(1, int(round(density * areas[z]))) for z in pools}
            if any(wanted[z] <= len(pools[z]) for z in pools):
                reached[density] = True
            db = [row for z, rows in pools.items() for row in rows[:wanted[z]]]
            if not db:
                continue
            locator = FaulLocator(vdm_neighbors=3).fit(site.floor_survey(floor, db, tag_height_m=tag_height_m))
            if locator.faul_ is None:
                continue
            zones = locator.faul_.identify_zones(np.nan_to_num(asked.ranges_m, nan=0.0), tag_height_m=tag_height_m)
            curve[density][0] += int(np.sum(zones == asked.zones))
            curve[density][1] += int(asked.zones.size)
    return [{"density_per_m2": d, "queries": asked_n, "accuracy": _round(right / asked_n)}
            for d, (right, asked_n) in curve.items() if asked_n and reached[d]]


def site_efficacy(doc: dict, wifi_rows: list[dict], uwb_rows: list[dict], *, settings,
                  progress: Callable[[str], None] | None = None) -> dict:
    """Every figure of this module for one site (``settings``: :class:`app.config.Settings`)."""
    site = SiteModel.from_deployment(doc)
    height = settings.default_tag_height_m
    step = progress or (lambda _name: None)
    step("hold-out")
    holdout = wifi_holdout(doc, wifi_rows, settings=settings)
    step("methods")
    methods = method_holdout(doc, wifi_rows, uwb_rows, settings=settings)
    step("reference points")
    points = rp_accuracy(site, wifi_rows, tag_height_m=height)
    step("zone identification")
    zones = zone_identification_by_density(site, uwb_rows, tag_height_m=height)
    step("density")
    density = zone_density(site, uwb_rows)
    known = [p["accuracy"] for p in points if p["accuracy"] is not None]
    return {
        "site_id": site.site_id, "survey_lines": {"wifi": len(wifi_rows), "uwb": len(uwb_rows)},
        "wifi_holdout": holdout, "methods": methods,
        "rp_accuracy": {"classifier": "knn", "mean": _round(np.mean(known)) if known else None, "points": points},
        "zone_identification": zones, "zone_density": density,
        "warnings": [f"zone {z['zone']}: {z['warning']}" for z in density if z["warning"]]
                    + ([] if holdout or not wifi_rows else
                       [f"only {len(set(map(_position_key, wifi_rows)))} WiFi positions: fewer than {MIN_POSITIONS}, "
                        "nothing held out"])
                    + ([] if not points or any(p["scans"] >= 2 for p in points) else
                       ["one WiFi scan per reference point: accuracy per reference point (seed 001 eq. 1) needs "
                        "several scans at each point"]),
    }


def _round(value, digits: int = 4):
    if value is None:
        return None
    value = float(value)
    return round(value, digits) if math.isfinite(value) else None
