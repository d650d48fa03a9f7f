"""LOS/NLOS classification on environments and radios it was not fitted on (issue 10 item 6).

    .venv/bin/python bench/nlos_generalise.py [--fixes]   # JSON; about 2 minutes on 2 cores

Leave-one-environment-out accuracy and balanced accuracy (the mean of LOS and NLOS recall;
NLOS shares differ from 20 % to 80 %) of:

- ``rule``: rx - fp > 4 dB (``LOCUS_NLOS_CLASSIFIER=rule``, the default);
- ``diagnostics_shipped``: the shipped logistic model (trained on every Kolakowski range);
- ``diagnostics_loeo``: the same recipe retrained on the labelled ranges of every *other*
  environment (the simulated ones and the real flat), the held-out one never seen;
- ``adaptive``: the rule with the site's own threshold (``app.estimation.nlos_calibration``)
  fitted without labels on ranges the site saw before (another draw of tag points; for
  the real flat, the ranges of the other groups), then judging the held-out ranges.

Cases: the simulated environments x radios of ``app.simulation.nlos_sites`` (office,
factory hall, flat; DW1000, +3 dB gap offset, 1.4x gap gain, noisy first path), and the
real Kolakowski 2018 flat held out by tag location (15 groups) and by anchor (8 groups),
as measured and as the other radios would report it (``nlos_sites.apply_radio`` on its
real powers). On the real flat the shipped model is in-sample, so it is retrained
leaving the group out (``diagnostics_loeo`` there: trained on the other groups and the
simulated sites).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.estimation.los_classifiers import DiagnosticsClassifier, load_shipped_parameters  # noqa: E402
from app.estimation.nlos import DEFAULT_POWER_THRESHOLD_DB  # noqa: E402
from app.estimation.nlos_calibration import SiteNormalisation, fit_power_threshold  # noqa: E402
from app.simulation.nlos_sites import ENVIRONMENTS, RADIOS, apply_radio, simulate_site  # noqa: E402

DATASETS = Path(os.environ.get("LOCUS_DATASETS_DIR", ROOT.parent / "shared" / "datasets"))
RANGES_CSV = DATASETS / "uwb-kolakowski-2018" / "ranges.csv"
METHODS = ("rule", "diagnostics_shipped", "diagnostics_loeo", "adaptive", "diagnostics_site")


def scores(pred: np.ndarray, y: np.ndarray) -> dict:
    pred, y = np.asarray(pred, bool), np.asarray(y, bool)
    nlos_recall = float(pred[y].mean()) if y.any() else float("nan")
    los_recall = float((~pred[~y]).mean()) if (~y).any() else float("nan")
    parts = [v for v in (nlos_recall, los_recall) if np.isfinite(v)]
    return {"accuracy": round(float((pred == y).mean()), 4), "balanced_accuracy": round(float(np.mean(parts)), 4),
            "nlos_recall": None if not np.isfinite(nlos_recall) else round(nlos_recall, 4),
            "los_recall": None if not np.isfinite(los_recall) else round(los_recall, 4)}


def recipe() -> dict:
    c = load_shipped_parameters()["classifier"]
    return {k: c[k] for k in ("model", "features", "C", "class_weight", "threshold")}


def labelled(rx, fp, d, y) -> dict:
    return {"rx": np.asarray(rx, float), "fp": np.asarray(fp, float), "d": np.asarray(d, float),
            "y": np.asarray(y, bool)}


def concat(parts: list[dict]) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in ("rx", "fp", "d", "y")}


def normalised(part: dict, seen: dict) -> np.ndarray:
    """The part's features on the scale of the site's ``seen`` (unlabelled) ranges."""
    return SiteNormalisation.fit(seen["rx"], seen["fp"], seen["d"]).features(part["rx"], part["fp"], part["d"])


def site_model(parts: list[tuple[np.ndarray, np.ndarray]]):
    from sklearn.linear_model import LogisticRegression

    x = np.concatenate([p[0] for p in parts])
    y = np.concatenate([p[1] for p in parts])
    ok = np.isfinite(x).all(axis=1)
    return LogisticRegression(class_weight="balanced", max_iter=1000).fit(x[ok], y[ok])


def judge(test: dict, *, seen_gap_db: np.ndarray, shipped: DiagnosticsClassifier,
          loeo: DiagnosticsClassifier) -> tuple[dict, dict]:
    fit = fit_power_threshold(seen_gap_db)
    gap = test["rx"] - test["fp"]
    pred = {
        "rule": gap > DEFAULT_POWER_THRESHOLD_DB,
        "diagnostics_shipped": shipped.predict(test["rx"], test["fp"], test["d"]),
        "diagnostics_loeo": loeo.predict(test["rx"], test["fp"], test["d"]),
        "adaptive": gap > fit.threshold_db,
    }
    return {m: scores(p, test["y"]) for m, p in pred.items()}, fit.to_dict()


def simulated_cases(n_points: int) -> dict[str, dict]:
    """name -> {"env", "seen" (the site's earlier ranges), "test"}."""
    out = {}
    for env in ENVIRONMENTS:
        for radio in RADIOS:
            seen = simulate_site(env, radio, n_points=n_points, seed=100)
            test = simulate_site(env, radio, n_points=n_points, seed=200)
            out[f"{env}/{radio}"] = {
                "env": env,
                "seen": labelled(seen.rx_power_dbm, seen.fp_power_dbm, seen.distance_m, seen.nlos),
                "test": labelled(test.rx_power_dbm, test.fp_power_dbm, test.distance_m, test.nlos),
            }
    return out


def summary(cases: dict, names: list[str]) -> dict:
    out = {}
    for m in METHODS:
        acc = np.array([cases[n]["scores"][m]["accuracy"] for n in names])
        bal = np.array([cases[n]["scores"][m]["balanced_accuracy"] for n in names])
        out[m] = {"accuracy_mean": round(float(acc.mean()), 4), "accuracy_min": round(float(acc.min()), 4),
                  "balanced_accuracy_mean": round(float(bal.mean()), 4),
                  "balanced_accuracy_min": round(float(bal.min()), 4),
                  "worse_than_rule_by_2pp": [n for n in names
                                             if cases[n]["scores"][m]["accuracy"]
                                             < cases[n]["scores"]["rule"]["accuracy"] - 0.02]}
    return out


def run(ranges_csv: Path | None, *, n_points: int = 300) -> dict:
    t0 = time.perf_counter()
    shipped = DiagnosticsClassifier.default()
    kw = recipe()
    sims = simulated_cases(n_points)
    real = None
    if ranges_csv is not None and ranges_csv.is_file():
        from app.datasets.kolakowski import load_ranges

        r = load_ranges(ranges_csv)
        real = labelled(r["rx_power_dbm"], r["fp_power_dbm"], r["distance_m"], r["nlos"])
        real_groups = {"tag_location": r["tag_location"], "anchor": r["anchor_id"]}

    # Each simulated site's ranges on its own scale (fitted on its seen ranges), once.
    sim_scaled = {name: [(normalised(c[k], c["seen"]), c[k]["y"]) for k in ("seen", "test")]
                  for name, c in sims.items()}
    real_scaled = (normalised(real, real), real["y"]) if real is not None else None
    cases: dict[str, dict] = {}
    for name, case in sims.items():
        train = [c["seen"] for c in sims.values() if c["env"] != case["env"]]
        train += [c["test"] for c in sims.values() if c["env"] != case["env"]]
        if real is not None:
            train.append(real)
        t = concat(train)
        loeo = DiagnosticsClassifier(**kw).fit(t["rx"], t["fp"], t["d"], t["y"])
        s, fit = judge(case["test"], seen_gap_db=case["seen"]["rx"] - case["seen"]["fp"], shipped=shipped, loeo=loeo)
        # Each training site on its own scale (its seen ranges), the held-out one on its own.
        parts = [p for other, c in sims.items() if c["env"] != case["env"] for p in sim_scaled[other]]
        if real_scaled is not None:
            parts.append(real_scaled)
        model = site_model(parts)
        s["diagnostics_site"] = scores(model.predict(sim_scaled[name][1][0]), case["test"]["y"])
        cases[name] = {"environment": case["env"], "held_out": "environment (all its radios)",
                       "ranges": int(case["test"]["y"].size), "nlos_share": round(float(case["test"]["y"].mean()), 3),
                       "threshold": fit, "scores": s}

    real_names = []
    if real is not None:
        all_sims = concat([c[k] for c in sims.values() for k in ("seen", "test")])
        sim_parts = [p for parts in sim_scaled.values() for p in parts]
        for radio in RADIOS:
            rx, fp = apply_radio(real["rx"], real["fp"], radio, rng=np.random.default_rng(7))
            seen_radio = labelled(rx, fp, real["d"], real["y"])
            for group_name, groups in real_groups.items():
                pooled = {m: np.zeros(real["y"].size, bool) for m in METHODS}
                for g in np.unique(groups):
                    held = groups == g
                    test = {k: v[held] for k, v in seen_radio.items()}
                    rest = {k: v[~held] for k, v in seen_radio.items()}
                    # Retrained leaving the group out: the real flat's other groups (as this radio
                    # reports them) and the simulated sites.
                    t = concat([{k: v[~held] for k, v in real.items()}, all_sims])
                    loeo = DiagnosticsClassifier(**kw).fit(t["rx"], t["fp"], t["d"], t["y"])
                    fit = fit_power_threshold(rest["rx"] - rest["fp"])
                    gap = test["rx"] - test["fp"]
                    pooled["rule"][held] = gap > DEFAULT_POWER_THRESHOLD_DB
                    pooled["diagnostics_shipped"][held] = shipped.predict(test["rx"], test["fp"], test["d"])
                    pooled["diagnostics_loeo"][held] = loeo.predict(test["rx"], test["fp"], test["d"])
                    pooled["adaptive"][held] = gap > fit.threshold_db
                    # The site's scale from the other groups' ranges (unlabelled), the model from
                    # their labels on that scale and the simulated sites on theirs.
                    model = site_model([(normalised(rest, rest), rest["y"]), *sim_parts])
                    pooled["diagnostics_site"][held] = model.predict(normalised(test, rest))
                name = f"kolakowski/{radio} by {group_name}"
                full_fit = fit_power_threshold(rx - fp)
                cases[name] = {"environment": "kolakowski (real)", "held_out": f"{group_name} ({np.unique(groups).size} groups)",
                               "ranges": int(real["y"].size), "nlos_share": round(float(real["y"].mean()), 3),
                               "threshold": full_fit.to_dict(),
                               "scores": {m: scores(pooled[m], real["y"]) for m in METHODS},
                               "note": "diagnostics_shipped is in-sample on the real flat (trained on all of it)"}
                real_names.append(name)

    sim_names = list(sims)
    return {
        "what": "LOS/NLOS classification, leave one environment out (issue 10 item 6)",
        "methods": {"rule": "rx - fp > 4 dB", "diagnostics_shipped": "the shipped logistic model (Kolakowski)",
                    "diagnostics_loeo": "the shipped recipe retrained without the held-out environment/group",
                    "adaptive": "the site's own threshold fitted without labels on its earlier ranges",
                    "diagnostics_site": "a logistic model on diagnostics normalised per site (SiteNormalisation: "
                                        "gap against the site's threshold in LOS sigmas, rx against the site's LOS "
                                        "path loss), trained without the held-out environment/group"},
        "summary": {
            "simulated": summary(cases, sim_names),
            **({"real_by_tag_location": summary(cases, [n for n in real_names if "tag_location" in n]),
                "real_by_anchor": summary(cases, [n for n in real_names if "by anchor" in n]),
                "unseen_all": summary(cases, sim_names + [n for n in real_names if "tag_location" in n])}
               if real_names else {"real": "skipped: data set not found"}),
        },
        "cases": cases,
        "elapsed_s": round(time.perf_counter() - t0, 1),
    }


def fixes(ranges_csv: Path) -> dict:
    """``uwb`` fixes of the real flat's epochs (>= 3 ranges) with each classifier, through the
    engine as ``bench/nlos_real.py`` runs it (the site-fitted classifiers learn as they go)."""
    import importlib.util
    import tempfile

    from app.config import Settings
    from app.datasets import convert
    from app.evaluation.runner import _parse_test_line, build_site
    from app.jsonl import read_jsonl

    spec = importlib.util.spec_from_file_location("nlos_real", ROOT / "bench" / "nlos_real.py")
    nr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(nr)
    settings = Settings(database_url="sqlite://")
    with tempfile.TemporaryDirectory() as tmp:
        convert("uwb-kolakowski-2018", ranges_csv, Path(tmp))
        doc = json.loads((Path(tmp) / "deployment.json").read_text(encoding="utf-8"))
        lines = [ln for ln in read_jsonl(Path(tmp) / "test.jsonl") if ln.get("kind") == "uwb" and len(ln["ranges"]) >= 3]
    _doc, model = build_site(doc, [], settings=settings)
    reports = [_parse_test_line(i, ln, model, settings) for i, ln in enumerate(lines)]
    truths = [ln["truth"] for ln in lines]
    return {c: nr.stats(nr.locate_errors(nr.make_engine(model, "uwb", c, settings), reports, truths))
            for c in ("rule", "adaptive", "diagnostics_site")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object (the default too)")
    ap.add_argument("--data", type=Path, default=RANGES_CSV, help="Kolakowski ranges.csv")
    ap.add_argument("--points", type=int, default=300, help="tag points per simulated draw")
    ap.add_argument("--fixes", action="store_true", help="also the real flat's uwb fixes per classifier")
    args = ap.parse_args(argv)
    out = run(args.data, n_points=args.points)
    if args.fixes and args.data.is_file():
        out["real_flat_uwb_fixes"] = fixes(args.data)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
