"""The papers' tables, reproduced through `locus eval`'s pipeline, next to the published numbers.

Runs the scenario matrix on simulated sites that reproduce the papers' setups
(``app/simulation/scenarios.py``) and on the real data sets (``../shared/datasets``), each
through ``app.evaluation.runner.evaluate`` — the validation and engine the server runs:

- seed 000 Tables 2 and 4: FAUL and conventional kNN (C-kNN, k = 3, exact labels) by
  fingerprint density and p-PLOS case in the five-room flat, plus Locus' ``auto``;
- seed 001 Tables II and V: LSS, Filtered_LSS, WiFi only and the selection method in the LOS
  hall and the NLOS lobby (30 fixes per reference point; mean / variance / worst of the
  per-point mean errors), plus ``auto``;
- seed 003 Tables I and II: LLSE, FPE and WCE in the 100 x 100 m area, LOS and NLOS, plus ``auto``;
- real data: UJIIndoorLoc validation, Kolakowski 2018 epochs, the libRSF labyrinth run;
- issue 10's cases (``--only issue10``): a wild range among four good ones, 10-20 cm LOS
  noise without diagnostics, anchors nearly on one line in plan;
- issue 10's height cases (``--only height``): a tag flying at 0.1-2 m that gives no height,
  under anchors all at one height or half low and half high, with and without a reported
  ``height_m``, and a flight whose every third report reaches only 3 anchors.

Prints one JSON object (``--json``) or Markdown tables (``--markdown``, what the README shows).

    python bench/accuracy.py --json            # about 5 minutes on 2 cores
    python bench/accuracy.py --markdown --quick
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.evaluation.runner import evaluate  # noqa: E402
from app.jsonl import read_jsonl  # noqa: E402
from app.simulation import scenarios  # noqa: E402

DATASETS = Path(os.environ.get("LOCUS_DATASETS_DIR", Path(__file__).resolve().parents[2] / "shared" / "datasets"))

# Seed 000 Table 2 (FAUL MDE/RMSE, cm) and Table 4 (C-kNN MDE, cm, 3-PLOS), METHODS.md.
PAPER_FAUL = {
    3: {100: (4.71, 5.64), 50: (4.71, 5.64), 25: (4.71, 5.64), 12.5: (4.71, 5.64), 6.25: (4.71, 5.64)},
    2: {100: (5.00, 5.92), 50: (5.12, 6.09), 25: (5.22, 6.23), 12.5: (5.31, 6.41), 6.25: (5.31, 6.36)},
    1: {100: (5.74, 6.78), 50: (7.18, 9.71), 25: (9.04, 11.16), 12.5: (10.3, 12.74), 6.25: (12.8, 15.87)},
    0: {100: (6.31, 7.54), 50: (9.07, 11.16), 25: (12.3, 14.80), 12.5: (14.6, 16.99), 6.25: (19.8, 23.36)},
}
PAPER_CKNN_3PLOS = {100: 3.45, 12.5: 12.04}
# Seed 001 Tables II / V: mean, variance, worst (m).
PAPER_SEED001 = {
    "los_hall": {"selection": (0.209, 0.051, 0.757), "wifi": (0.900, 1.628, 5.320), "filtered_lss": (0.222, 0.026, 0.665),
                 "lss": (0.2086, 0.0204, 0.5995)},
    "nlos_lobby": {"selection": (0.642, 0.253, 2.051), "wifi": (1.440, 2.548, 5.83), "filtered_lss": (0.809, 0.296, 3.702),
                   "lss": (0.996, 0.186, 1.861)},
}
# Seed 003 Tables I / II: mean, max (m).
PAPER_SEED003 = {
    "los": {"llse": (0.7491, 1.0101), "fpe": (0.7273, 0.83), "wce": (0.7009, 0.96)},
    "nlos": {"llse": (0.7855, 1.83), "fpe": (0.7827, 1.68), "wce": (0.7327, 1.78)},
}


def cm(value_m):
    return None if value_m is None else round(100 * value_m, 2)


def crlb(quick: bool) -> dict:
    """LOS simulation, 8 anchors, sigma 3.5 cm: the batched solver's RMSE against the CRLB
    (METHODS.md "Physical limit"), through the core the engine calls."""
    from app.estimation.trilateration import crlb_rmse_2d, solve_ranges

    rng = np.random.default_rng(21)
    anchors = np.array([[0, 0, 2.0], [14, 0, 2.0], [14, 9, 2.0], [0, 9, 2.0], [7, 0, 2.5], [14, 4.5, 2.5],
                        [7, 9, 2.5], [0, 4.5, 2.5]])
    rows = []
    for xy in ([3.0, 2.0], [7.0, 4.5], [12.0, 8.0]):
        n = 5000 if quick else 20000
        truth = np.array([*xy, 1.0])
        ranges = np.linalg.norm(anchors - truth, axis=1)[None, :] + rng.normal(0, 0.035, (n, len(anchors)))
        sol = solve_ranges(anchors, ranges, tag_height_m=1.0, range_sigma_m=0.035, dimension="2d")
        rmse = float(np.sqrt(np.mean(np.sum((sol.position_m[:, :2] - truth[:2]) ** 2, axis=1))))
        bound = float(crlb_rmse_2d(anchors, truth[None], range_sigma_m=0.035)[0])
        rows.append({"x_m": xy[0], "y_m": xy[1], "rmse_m": round(rmse, 5), "crlb_m": round(bound, 5),
                     "ratio": round(rmse / bound, 4)})
    return {"rows": rows, "worst_ratio": max(r["ratio"] for r in rows)}


def _seed000_rows(doc, tests: dict, trains: dict) -> list[dict]:
    rows = []
    for density, train in trains.items():
        for p, test in tests.items():
            row = {"case": f"{p}-PLOS", "density_f_m2": density,
                   "paper_faul_mde_cm": PAPER_FAUL[p][density][0] if density in PAPER_FAUL[p] else None,
                   "paper_faul_rmse_cm": PAPER_FAUL[p][density][1] if density in PAPER_FAUL[p] else None,
                   "paper_cknn_mde_cm": PAPER_CKNN_3PLOS.get(density) if p == 3 else None}
            for method in ("faul", "knn_distance", "auto"):
                s = evaluate(doc, train, test, method=method).summary
                row[f"{method}_mde_cm"], row[f"{method}_rmse_cm"] = cm(s["mde_m"]), cm(s["rmse_m"])
                row[f"{method}_zone_hit"] = s["zone_hit_rate"]
            rows.append(row)
    return rows


def seed000(quick: bool) -> dict:
    """Seed 000 §4.2 as the paper ran it: a 20 x 36 grid at 10 cm in zone Z7, each point's
    fingerprint and test vector the means of 5 ranging rounds, lower densities by thinning the
    grid, the other zones surveyed at 25 f/m2 (random points) for zone identification; then
    the whole flat surveyed at random points of the given density, tested at random points."""
    doc = scenarios.five_room_flat()
    densities = [25.0, 6.25] if quick else [100.0, 50.0, 25.0, 12.5, 6.25]
    rounds = scenarios.SEED000_ROUNDS
    grid = scenarios.seed000_grid()
    grid_tests = {p: scenarios.test_lines(doc, rng=np.random.default_rng(100 + p), plos=p, points=grid, wifi=False,
                                          samples_per_range=rounds) for p in (3, 2, 1, 0)}
    grid_trains = {d: scenarios.survey_lines(doc, density_per_m2=25.0, rng=np.random.default_rng(7),
                                             rounds_per_point=rounds, points={"Z7": scenarios.seed000_grid(d)})
                   for d in densities}
    n_points = 150 if quick else 500
    flat_densities = [25.0, 6.25]
    flat_tests = {p: scenarios.test_lines(doc, rng=np.random.default_rng(200 + p), plos=p, n_points=n_points,
                                          wifi=False, samples_per_range=rounds) for p in (3, 2, 1, 0)}
    flat_trains = {d: scenarios.survey_lines(doc, density_per_m2=d, rng=np.random.default_rng(8),
                                             rounds_per_point=rounds) for d in flat_densities}
    return {"rows": _seed000_rows(doc, grid_tests, grid_trains),
            "setup": f"Z7 grid of seed 000 §4.2: {len(grid)} test points per case, means of {rounds} rounds",
            "whole_flat": {"rows": _seed000_rows(doc, flat_tests, flat_trains),
                           "setup": f"whole flat, random survey points, {n_points} random test points per case"}}


# Seed 001's rows as the paper ran them (its SVMs on windows of 10 ranges decide LOS, its
# DNN classifies WiFi scans), then Locus' own choices on the same lines.
SEED001_ROWS = (
    ("lss", "lss", "rule", "lss"),
    ("filtered_lss (window SVM)", "filtered_lss", "window_svm", "filtered_lss"),
    ("wifi_dnn", "wifi_dnn", "rule", "wifi"),
    ("selection (window SVM + DNN)", "selection", "window_svm", "selection"),
    ("filtered_lss (rx - fp rule)", "filtered_lss", "rule", None),
    ("selection (rx - fp rule + DNN)", "selection", "rule", None),
    ("wifi (kNN)", "wifi", "rule", None),
    ("auto", "auto", "rule", None),
)


def seed001(quick: bool) -> dict:
    from app.config import Settings

    out = {}
    for name in scenarios.SEED001_SITES:
        doc = scenarios.SCENARIOS[name]()
        channel = scenarios.CHANNELS[name]
        rng = np.random.default_rng(11)
        train = scenarios.survey_lines(doc, density_per_m2=2.0, rng=rng, channel=channel,
                                       windows_per_rp=scenarios.SEED001_WINDOWS_PER_RP,
                                       samples_per_range=scenarios.SEED001_SAMPLES_PER_RANGE)
        test = scenarios.test_lines(doc, rng=rng, n_per_rp=10 if quick else 30, channel=channel,
                                    samples_per_range=scenarios.SEED001_SAMPLES_PER_RANGE)
        methods = {}
        for label, method, classifier, paper_key in SEED001_ROWS:
            settings = Settings(database_url="sqlite://", nlos_classifier=classifier)
            result = evaluate(doc, train, test, method=method, settings=settings)
            s = result.summary
            pp = s["per_point"] or {}
            paper = PAPER_SEED001[name].get(paper_key) if paper_key else None
            taus = {f.quality.get("selection_tau") for f in result.fixes if f is not None and "selection_tau" in f.quality}
            methods[label] = {"method": method, "nlos_classifier": classifier,
                              "selection_tau": taus.pop() if len(taus) == 1 else None,
                              "mean_m": pp.get("mean_m"), "variance_m2": pp.get("variance_m2"),
                              "worst_m": pp.get("worst_m"), "n": s["n"], "n_fixed": s["n_fixed"],
                              "paper": None if paper is None else {"mean_m": paper[0], "variance_m2": paper[1],
                                                                   "worst_m": paper[2]}}
        out[name] = methods
    return out


def seed003(quick: bool) -> dict:
    out = {}
    for name, build in (("los", scenarios.open_area_100m), ("nlos", scenarios.open_area_100m_nlos)):
        doc = build()
        channel = scenarios.CHANNELS.get(build.__name__)
        rng = np.random.default_rng(5)
        kwargs = {"channel": channel} if channel is not None else {}
        train = scenarios.survey_lines(doc, density_per_m2=0.25 if quick else 1.0, rng=rng, **kwargs)
        test = scenarios.test_lines(doc, rng=rng, n_points=200 if quick else 500, wifi=False, **kwargs)
        methods = {}
        for method in ("llse", "fpe", "wce", "lss", "auto"):
            s = evaluate(doc, train, test, method=method).summary
            paper = PAPER_SEED003[name].get(method)
            methods[method] = {"mean_m": s["mde_m"], "max_m": s["max_m"], "rmse_m": s["rmse_m"], "n_fixed": s["n_fixed"],
                               "paper": None if paper is None else {"mean_m": paper[0], "max_m": paper[1]}}
        out[name] = methods
    return out


# Seed 001's and 002's reference-point classifiers on UJIIndoorLoc (933 RPs; the MLP trains
# four times, once on the map and three times for its out-of-fold accuracy: ~15 minutes).
RP_CLASSIFIER_METHODS = ("wifi_rp_knn", "wifi_gauss", "wifi_dnn")


def real(quick: bool, rp_classifiers: bool = False) -> dict:
    from app.datasets import convert

    out: dict = {}
    work = Path(tempfile.mkdtemp(prefix="locus-accuracy-"))
    uji_methods = ("auto", "wifi") + (RP_CLASSIFIER_METHODS if rp_classifiers else ())
    sources = {
        "ujiindoorloc": (DATASETS / "ujiindoorloc" / "UJIIndoorLoc.zip", uji_methods),
        "uwb-kolakowski-2018": (DATASETS / "uwb-kolakowski-2018" / "ranges.csv", ("auto", "uwb", "lss", "llse")),
        "uwb-librsf-indoor": (DATASETS / "uwb-librsf-indoor", ("auto",)),
    }
    for name, (src, methods) in sources.items():
        if not src.exists():
            out[name] = {"skipped": f"{src} absent"}
            continue
        convert(name, src, work / name)
        doc = json.loads((work / name / "deployment.json").read_text())
        train = read_jsonl(work / name / "train.jsonl")
        test = read_jsonl(work / name / "test.jsonl")
        out[name] = {}
        for method in methods:
            s = evaluate(doc, train, test, method=method).summary
            out[name][method] = {k: s[k] for k in ("n", "n_fixed", "mde_m", "rmse_m", "p50_m", "p95_m", "max_m",
                                                    "floor_hit_rate", "by_method")}
    return out


def _wild_lines(lines: list[dict], rng: np.random.Generator, *, keep: int = 5) -> list[dict]:
    """Each uwb line cut to ``keep`` ranges, one of them made wild: 60-280 m long (the
    ingestion refuses ranges over LOCUS_MAX_DISTANCE_M, 300 m)."""
    out = []
    for line in lines:
        ranges = [dict(r) for r in line["ranges"]][:keep]
        if len(ranges) >= 4:
            j = int(rng.integers(len(ranges)))
            ranges[j]["distance_m"] = round(float(rng.uniform(60, 280)), 4)
        out.append({**line, "ranges": ranges})
    return out


def _settings(**kw):
    from app.config import Settings

    known = {k: v for k, v in kw.items() if k in Settings.model_fields}  # runs on older trees too
    return Settings(database_url="sqlite://", **known)


def _row(s: dict) -> dict:
    return {k: s.get(k) for k in ("n", "n_fixed", "mde_m", "rmse_m", "p95_m", "max_m", "accuracy_coverage")}


def issue10(quick: bool) -> dict:
    """Issue 10's simulated cases: (1) a wild range among four good ones, (2) LOS ranging
    noise of 10-20 cm on hardware without channel diagnostics, the 5 cm default left alone,
    (3) anchors nearly on one line in plan (spread ratio 0.026), 10 cm noise."""
    from app.estimation.trilateration import crlb_rmse_2d

    n_points = 150 if quick else 300
    out: dict = {}
    hall = scenarios.open_hall()
    test = scenarios.test_lines(hall, rng=np.random.default_rng(41), n_points=n_points, wifi=False)
    wild = _wild_lines(test, np.random.default_rng(42))
    out["wild_range"] = {m: _row(evaluate(hall, [], wild, method=m, settings=_settings()).summary)
                         for m in ("uwb", "lss", "llse", "auto")}
    noise = {}
    anchors = np.array([[a["x_m"], a["y_m"], a["z_m"]] for a in hall["anchors"]])
    for sigma in (0.10, 0.20) if quick else (0.10, 0.15, 0.20):
        lines = scenarios.without_diagnostics(scenarios.test_lines(
            hall, rng=np.random.default_rng(31), n_points=n_points, wifi=False,
            channel=scenarios.noisy_ranging_channel(sigma)))
        truth = np.array([[l["truth"]["x_m"], l["truth"]["y_m"], 1.0] for l in lines])
        row = {"crlb_rmse_m": round(float(np.sqrt(np.mean(crlb_rmse_2d(anchors, truth, range_sigma_m=sigma) ** 2))), 4)}
        for estimate in (False, True):
            for m in ("uwb", "lss", "llse"):
                row[f"{m}{'' if estimate else '_fixed_sigma'}"] = _row(evaluate(
                    hall, [], lines, method=m, settings=_settings(range_sigma_estimate=estimate)).summary)
        noise[f"{sigma:g}"] = row
    out["ranging_noise"] = noise
    line_doc = scenarios.collinear_anchors()
    channel = scenarios.noisy_ranging_channel(0.10)
    lines = scenarios.test_lines(line_doc, rng=np.random.default_rng(51), n_points=n_points, wifi=False,
                                 channel=channel)
    mirror = {}
    for m in ("uwb", "lss", "llse"):
        r = evaluate(line_doc, [], lines, method=m, settings=_settings())
        e = r.errors_m
        claimed = np.array([np.nan if f is None or f.accuracy_m is None else f.accuracy_m for f in r.fixes])
        far = np.isfinite(e) & (e > 1.0)
        mirror[m] = {**_row(r.summary), "far_share": round(float(far.mean()), 4),
                     "far_covered": round(float(np.mean(e[far] <= claimed[far])), 4) if far.any() else None}
    walk = []
    rng = np.random.default_rng(52)
    xyz = np.array([[a["x_m"], a["y_m"], a["z_m"]] for a in line_doc["anchors"]])
    t = np.arange(0.0, 24.0, 0.2)
    for k, y in enumerate((5.2, 2.8, 5.5, 6.5)):  # walks at 1 m/s parallel to the line
        truth = np.column_stack([3.0 + t, np.full(t.size, y), np.ones(t.size)])
        obs = channel.simulate(truth, xyz, rng=rng)
        for i, ti in enumerate(t):
            ranges = [{"anchor_id": a["id"], "distance_m": round(float(obs.ranges_m[i, j]), 4)}
                      for j, a in enumerate(line_doc["anchors"]) if np.isfinite(obs.ranges_m[i, j])]
            walk.append({"kind": "uwb", "tag_id": f"w{k}", "site_id": line_doc["site"]["id"],
                         "timestamp": round(1765704000.0 + float(ti), 3), "ranges": ranges,
                         "truth": {"x_m": float(truth[i, 0]), "y_m": y, "floor": "f0"}})
    walk.sort(key=lambda line: line["timestamp"])
    for m in ("uwb", "auto"):
        r = evaluate(line_doc, [], walk, method=m, settings=_settings())
        wrong = [f is not None and np.sign(f.y_m - 4.0) != np.sign(t_["y_m"] - 4.0) for f, t_ in zip(r.fixes, r.truths)]
        mirror[f"walk_{m}"] = {**_row(r.summary), "wrong_side_share": round(float(np.mean(wrong)), 4)}
    out["mirror"] = mirror
    return out


def _height_row(r, lines) -> dict:
    """``_row`` plus z: RMSE against the truth and the share within the fix's ``z_sigma_m``."""
    zt = np.array([t.get("z_m", np.nan) for t in r.truths], float)
    zf = np.array([np.nan if f is None or f.z_m is None else f.z_m for f in r.fixes], float)
    zs = np.array([np.nan if f is None else f.quality.get("z_sigma_m", np.nan) for f in r.fixes], float)
    ez = zf - zt
    seen = np.isfinite(ez)
    out = {**_row(r.summary), "z_rmse_m": round(float(np.sqrt(np.mean(ez[seen] ** 2))), 4) if seen.any() else None}
    has = seen & np.isfinite(zs) & (zs > 0)
    out["z_in_sigma"] = round(float(np.mean(np.abs(ez[has]) <= zs[has])), 4) if has.any() else None
    return out


def height(quick: bool) -> dict:
    """Issue 10 item 4: the tag's height. A tag at random points of the open hall at heights
    drawn from 0.1-2.0 m, giving no height (the deployment's default, 1.0 m, is all a 2D solve
    has), DW1000 LOS noise (3.5 cm): anchors all at 2.8 m, or half at 0.5 and half at 2.8 m;
    the first again with each report's true height as ``height_m``. Then a 60 s flight at
    5 Hz (height 0.3-1.7 m) whose every third report reaches only its 3 nearest anchors,
    located one report at a time as the server does. CRLBs at the true points: the height
    known (``crlb_rmse_2d``) and unknown (``crlb_rmse_unknown_height``, no prior)."""
    from app.estimation.trilateration import crlb_rmse_2d

    try:
        from app.estimation.trilateration import crlb_rmse_unknown_height
    except ImportError:  # the tree before issue 10 item 4
        crlb_rmse_unknown_height = None
    n_points = 150 if quick else 300
    sigma = 0.035
    out: dict = {}
    for name, z in (("one_height", 2.8), ("half_low_half_high", (0.5, 2.8))):
        doc = scenarios.height_hall(anchor_z_m=z)
        lines = scenarios.flying_lines(doc, rng=np.random.default_rng(61), n_points=n_points)
        anchors = np.array([[a["x_m"], a["y_m"], a["z_m"]] for a in doc["anchors"]])
        truth = np.array([[l["truth"]["x_m"], l["truth"]["y_m"], l["truth"]["z_m"]] for l in lines])
        row = {"crlb_known_height_m": round(float(np.sqrt(np.mean(crlb_rmse_2d(anchors, truth, range_sigma_m=sigma) ** 2))), 4)}
        if crlb_rmse_unknown_height is not None:
            h, v = crlb_rmse_unknown_height(anchors, truth, range_sigma_m=sigma)
            row["crlb_unknown_height_m"] = round(float(np.sqrt(np.mean(h**2))), 4)
            row["crlb_z_m"] = round(float(np.sqrt(np.mean(v**2))), 4)
        for m in ("uwb", "auto", "lss", "llse"):
            row[m] = _height_row(evaluate(doc, [], lines, method=m, settings=_settings()), lines)
        if name == "one_height":
            given = [{**l, "height_m": l["truth"]["z_m"]} for l in lines]
            for m in ("uwb", "lss"):
                row[f"{m}_height_m_given"] = _height_row(evaluate(doc, [], given, method=m, settings=_settings()), given)
        out[name] = row
    doc = scenarios.height_hall(anchor_z_m=2.8)
    lines = scenarios.flight_lines(doc, rng=np.random.default_rng(71), duration_s=30.0 if quick else 60.0)
    short = np.array([len(l["ranges"]) <= 3 for l in lines])
    flight = {}
    for m in ("uwb", "auto", "lss", "llse"):
        r = evaluate(doc, [], lines, method=m, settings=_settings(), batch_size=1)
        e = r.errors_m
        flight[m] = {**_height_row(r, lines), "short_mde_m": round(float(np.nanmean(e[short])), 4),
                     "full_mde_m": round(float(np.nanmean(e[~short])), 4)}
    out["flight"] = flight
    return out


def markdown_height(part: dict) -> str:
    """Issue 10 item 4's cases as the README's tables (Locus now; the README's "before"
    columns are this function's output on the tree before item 4)."""
    def cells(v):
        return (f"{v['n_fixed']}/{v['n']} | {v['mde_m']} | {v['rmse_m']} | {v['p95_m']} | {v['accuracy_coverage']} | "
                f"{v['z_rmse_m']} | {v.get('z_in_sigma') if v.get('z_in_sigma') is not None else '-'}")

    lines = ["### Issue 10 (4): a tag at 0.1-2.0 m that gives no height (default 1.0 m), 8 anchors, 3.5 cm noise", "",
             "| anchors | method | fixed | mean (m) | RMSE (m) | p95 (m) | in accuracy_m | z RMSE (m) | z in z_sigma_m |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name in ("one_height", "half_low_half_high"):
        row = part[name]
        for m in ("uwb", "auto", "lss", "llse", "uwb_height_m_given", "lss_height_m_given"):
            if m in row:
                lines.append(f"| {name} | {m} | {cells(row[m])} |")
        lines.append(f"| {name} | CRLB, height known / unknown | | | {row['crlb_known_height_m']} / "
                     f"{row.get('crlb_unknown_height_m', '-')} | | | {row.get('crlb_z_m', '-')} | |")
    lines += ["", "### Issue 10 (4): a 60 s flight, every third report reaching only 3 anchors, one report at a time", "",
              "| method | fixed | mean (m) | RMSE (m) | p95 (m) | in accuracy_m | z RMSE (m) | z in z_sigma_m | mean, 3-anchor reports | mean, 8-anchor reports |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for m, v in part["flight"].items():
        lines.append(f"| {m} | {cells(v)} | {v['short_mde_m']} | {v['full_mde_m']} |")
    return "\n".join(lines)


def markdown_issue10(part: dict) -> str:
    """Issue 10's cases as the README's tables (Locus now; the "before" columns there are
    this function's output on the tree before issue 10)."""
    def cells(v):
        return f"{v['n_fixed']}/{v['n']} | {v['mde_m']} | {v['p95_m']} | {v['max_m']} | {v['accuracy_coverage']}"

    lines = ["### Issue 10 (1): one wild range (60-280 m) among four good ones, LOS hall, 5 ranges a report", "",
             "| method | fixed | mean (m) | p95 (m) | worst (m) | in accuracy_m |", "|---|---|---|---|---|---|"]
    lines += [f"| {m} | {cells(v)} |" for m, v in part["wild_range"].items()]
    lines += ["", "### Issue 10 (2): LOS noise without diagnostics, LOCUS_RANGE_SIGMA_M left at 5 cm", "",
              "| noise | CRLB RMSE (m) | method | mean (m) | RMSE (m) | in accuracy_m | fixed 5 cm: mean / RMSE / in accuracy_m |",
              "|---|---|---|---|---|---|---|"]
    for sigma, row in part["ranging_noise"].items():
        for m in ("uwb", "lss", "llse"):
            v, f = row[m], row[f"{m}_fixed_sigma"]
            lines.append(f"| {sigma} m | {row['crlb_rmse_m']} | {m} | {v['mde_m']} | {v['rmse_m']} | "
                         f"{v['accuracy_coverage']} | {f['mde_m']} / {f['rmse_m']} / {f['accuracy_coverage']} |")
    lines += ["", "### Issue 10 (3): 4 anchors nearly on one line (spread ratio 0.026), 10 cm noise", "",
              "| case | method | fixed | mean (m) | p95 (m) | worst (m) | in accuracy_m | > 1 m off | of those in accuracy_m | wrong side |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for m, v in part["mirror"].items():
        case = "walks along the line" if m.startswith("walk_") else "random points"
        lines.append(f"| {case} | {m.removeprefix('walk_')} | {cells(v)} | {v.get('far_share', '-')} | "
                     f"{v.get('far_covered', '-')} | {v.get('wrong_side_share', '-')} |")
    return "\n".join(lines)


def markdown(result: dict) -> str:
    lines = ["### LOS, 8 anchors, sigma 3.5 cm: RMSE against the Cramer-Rao bound", "",
             "| position | RMSE (m) | CRLB (m) | ratio |", "|---|---|---|---|"]
    for r in result["crlb"]["rows"]:
        lines.append(f"| ({r['x_m']}, {r['y_m']}) | {r['rmse_m']} | {r['crlb_m']} | {r['ratio']} |")
    for title, part in (("Z7 test grid as in the paper (Tables 2, 4)", result["seed000"]),
                        ("whole flat, random survey and test points", result["seed000"]["whole_flat"])):
        lines += ["", f"### Seed 000 (FAUL), {title}: MDE / RMSE in cm", "",
                  "| case | f/m2 | paper FAUL | Locus FAUL | Locus C-kNN (paper) | Locus auto |", "|---|---|---|---|---|---|"]
        for r in part["rows"]:
            paper = f"{r['paper_faul_mde_cm']}/{r['paper_faul_rmse_cm']}" if r["paper_faul_mde_cm"] else "-"
            cknn_paper = f" ({r['paper_cknn_mde_cm']})" if r["paper_cknn_mde_cm"] else ""
            lines.append(f"| {r['case']} | {r['density_f_m2']:g} | {paper} | {r['faul_mde_cm']}/{r['faul_rmse_cm']} | "
                         f"{r['knn_distance_mde_cm']}/{r['knn_distance_rmse_cm']}{cknn_paper} | "
                         f"{r['auto_mde_cm']}/{r['auto_rmse_cm']} |")
    for name, title in (("los_hall", "LOS hall (Table II)"), ("nlos_lobby", "NLOS lobby (Table V)")):
        lines += ["", f"### Seed 001, {title}: mean / variance / worst of per-point errors (m)", "",
                  "| method | paper | Locus |", "|---|---|---|"]
        for method, v in result["seed001"][name].items():
            p = v["paper"]
            paper = f"{p['mean_m']} / {p['variance_m2']} / {p['worst_m']}" if p else "-"
            ours = "-" if v["mean_m"] is None else f"{v['mean_m']:.3f} / {v['variance_m2']:.3f} / {v['worst_m']:.3f}"
            lines.append(f"| {method} | {paper} | {ours} |")
    for name in ("los", "nlos"):
        lines += ["", f"### Seed 003, 100 x 100 m, 3 anchors, {name.upper()}: mean / max error (m)", "",
                  "| method | paper | Locus |", "|---|---|---|"]
        for method, v in result["seed003"][name].items():
            p = v["paper"]
            paper = f"{p['mean_m']} / {p['max_m']}" if p else "-"
            ours = "-" if v["mean_m"] is None else f"{v['mean_m']:.3f} / {v['max_m']:.3f}"
            lines.append(f"| {method} | {paper} | {ours} |")
    lines += ["", "### Real data", "", "| data set | method | n | fixed | mean (m) | RMSE (m) | p95 (m) | worst (m) | floor hit |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, methods in result["real"].items():
        if "skipped" in methods:
            lines.append(f"| {name} | skipped: {methods['skipped']} | | | | | | | |")
            continue
        for method, s in methods.items():
            fh = "-" if s["floor_hit_rate"] is None else f"{s['floor_hit_rate']:.1%}"
            lines.append(f"| {name} | {method} | {s['n']} | {s['n_fixed']} | {s['mde_m']} | {s['rmse_m']} | "
                         f"{s['p95_m']} | {s['max_m']} | {fh} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--markdown", action="store_true")
    parser.add_argument("--quick", action="store_true", help="fewer densities and test points")
    parser.add_argument("--only", choices=["crlb", "seed000", "seed001", "seed003", "real", "issue10", "height"],
                        action="append")
    parser.add_argument("--rp-classifiers", action="store_true",
                        help=f"also run {', '.join(RP_CLASSIFIER_METHODS)} on UJIIndoorLoc (slow)")
    args = parser.parse_args()
    started = time.monotonic()
    parts = {"crlb": crlb, "seed000": seed000, "seed001": seed001, "seed003": seed003,
             "real": lambda quick: real(quick, args.rp_classifiers), "issue10": issue10, "height": height}
    result = {name: fn(args.quick) for name, fn in parts.items() if not args.only or name in args.only}
    result["seconds"] = round(time.monotonic() - started, 1)
    if args.markdown and args.only == ["issue10"]:
        print(markdown_issue10(result["issue10"]))
    elif args.markdown and args.only == ["height"]:
        print(markdown_height(result["height"]))
    elif args.markdown and not args.only:
        print(markdown(result) + "\n\n" + markdown_issue10(result["issue10"]) + "\n\n" + markdown_height(result["height"]))
    else:
        print(json.dumps(result, indent=None if args.json else 2))


if __name__ == "__main__":
    main()
