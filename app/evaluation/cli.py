"""`locus eval`: CONTRACT §5. JSON for scripts, a table for people, a report directory."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from app.config import Settings
from app.errors import LocusError
from app.evaluation.progress import ProgressBar
from app.evaluation.report import write_report
from app.evaluation.runner import evaluate
from app.jsonl import read_jsonl
from app.estimation.methods import METHODS


def format_table(summary: dict, *, method: str) -> str:
    rows = [("method", method), ("lines scored", summary["n"]), ("fixed", summary["n_fixed"])]
    for key, label in [("mde_m", "mean error"), ("rmse_m", "RMSE"), ("p50_m", "median"), ("p75_m", "p75"),
                       ("p95_m", "p95"), ("max_m", "worst")]:
        value = summary[key]
        rows.append((label, "-" if value is None else f"{value:.3f} m"))
    for key, label in [("floor_hit_rate", "floor hit rate"), ("zone_hit_rate", "zone hit rate")]:
        value = summary[key]
        rows.append((label, "-" if value is None else f"{value:.1%}"))
    rows.append(("by method", ", ".join(f"{k} {v}" for k, v in summary["by_method"].items()) or "-"))
    if summary.get("accuracy_coverage") is not None:
        rows.append(("errors within accuracy_m", f"{summary['accuracy_coverage']:.1%} (about 63% if honest)"))
    if summary.get("per_point"):
        p = summary["per_point"]
        rows.append(("per point (seed 001)", f"{p['points']} points: mean {p['mean_m']:.3f} m, "
                     f"variance {p['variance_m2']:.3f} m2, worst {p['worst_m']:.3f} m"))
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{label:<{width}}  {value}" for label, value in rows)


def run_eval(args: argparse.Namespace) -> int:
    if args.method not in METHODS:
        print(f"locus eval: unknown --method {args.method!r}; expected one of {sorted(METHODS)}", file=sys.stderr)
        return 2
    try:
        doc = json.loads(Path(args.deployment).read_text())
        train = read_jsonl(Path(args.train)) if args.train else []
        test = read_jsonl(Path(args.test))
        bar = ProgressBar(f"eval {Path(args.test).name}")
        overrides = {"nlos_classifier": args.nlos_classifier} if getattr(args, "nlos_classifier", None) else {}
        result = evaluate(doc, train, test, method=args.method, settings=Settings(database_url="sqlite://", **overrides),
                          progress=bar.update if len(test) > 2000 else None)
        bar.close()
    except LocusError as exc:
        print(f"locus eval: {exc.to_dict()['detail']}", file=sys.stderr)
        return 2
    except (OSError, json.JSONDecodeError) as exc:
        print(f"locus eval: {exc}", file=sys.stderr)
        return 2
    if args.report:
        written = write_report(result, Path(args.report), title=f"{Path(args.test).name} ({args.method})")
        print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    if args.json:
        print(json.dumps(result.summary))
    else:
        print(format_table(result.summary, method=args.method))
    return 0
