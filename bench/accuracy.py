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
- real data: UJIIndoorLoc validation, Kolakowski 2018 epochs, the libRSF labyrinth run.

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
    parser.add_argument("--only", choices=["crlb", "seed000", "seed001", "seed003", "real"], action="append")
    parser.add_argument("--rp-classifiers", action="store_true",
                        help=f"also run {', '.join(RP_CLASSIFIER_METHODS)} on UJIIndoorLoc (slow)")
    args = parser.parse_args()
    started = time.monotonic()
    parts = {"crlb": crlb, "seed000": seed000, "seed001": seed001, "seed003": seed003,
             "real": lambda quick: real(quick, args.rp_classifiers)}
    result = {name: fn(args.quick) for name, fn in parts.items() if not args.only or name in args.only}
    result["seconds"] = round(time.monotonic() - started, 1)
    if args.markdown and not args.only:
        print(markdown(result))
    else:
        print(json.dumps(result, indent=None if args.json else 2))


if __name__ == "__main__":
    main()
