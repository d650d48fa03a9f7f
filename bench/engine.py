"""The engine against the core's bare solver on the same reports, measured in the same run.

    .venv/bin/python bench/engine.py --json

10,000 simulated 8-anchor LOS reports (sigma 3.5 cm, rx - fp powers of a LOS channel) from
1,000 tags, given to ``Engine.locate`` in the locator's batches of 2,048, for ``auto`` (the
ladder through the Kalman tracker; the site has no survey, so the LOS screen fixes) and
``uwb`` (the screen alone). The peer is the core's estimator the method runs, on the same
reports already in arrays: ``ScreenedUwb.predict`` (``locate_uwb``: the power screen and
one batched ``solve_ranges``), given the height prior the engine gives these tags (they
declare no height: ``LOCUS_DEFAULT_TAG_HEIGHT_SIGMA_M``). The ratio engine / solver is what the engine's own work
(reports to arrays, floors, per-tag state, tracking, zones, fixes) leaves of the core's
speed. Steady state: each run's engine has located the tags' previous 10,000 reports first.
Each figure is the median of ``--repeats`` runs; nothing asserts on them.

``one_per_call``: the same engine and estimator given one report per call (50 tags), the
locator's batch when reports arrive one at a time and nothing else waits: milliseconds per
call for each, and their ratio. Here fixed per-call work counts, not per-report work.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.estimation.contract import RangeBatch  # noqa: E402
from app.estimation.methods import build  # noqa: E402
from app.locating.engine import Engine, EngineSettings  # noqa: E402
from app.locating.reports import RangeReading, UwbReport  # noqa: E402
from app.locating.site_model import SiteModel  # noqa: E402

ANCHORS = np.array([[0, 0, 2], [10, 0, 2], [10, 8, 2], [0, 8, 2], [5, 0, 2], [10, 4, 2], [5, 8, 2], [0, 4, 2]],
                   dtype=float)
BATCH = 2048


def deployment() -> dict:
    return {
        "version": 1, "site": {"id": "bench", "name": "bench"},
        "floors": [{"id": "f0", "level": 0, "floorplan": {"width_m": 10.0, "height_m": 8.0}}],
        "anchors": [{"id": f"A{j}", "index": j, "floor": "f0", "x_m": x, "y_m": y, "z_m": z, "role": "primary"}
                    for j, (x, y, z) in enumerate(ANCHORS.tolist())],
        "zones": [{"id": "west", "floor": "f0", "polygon": [[0, 0], [5, 0], [5, 8], [0, 8]]},
                  {"id": "east", "floor": "f0", "polygon": [[5, 0], [10, 0], [10, 8], [5, 8]]}],
    }


def simulate(n_reports: int, *, n_tags: int = 1000, sigma_m: float = 0.035, seed: int = 0):
    """Reports in time order, 100 a second from ``n_tags`` tags each walking at about 1 m/s
    round a point of its own (so a tag's fixes are a track, not jumps), and the same as
    arrays."""
    rng = np.random.default_rng(seed)
    home = np.column_stack([rng.uniform(1.5, 8.5, n_tags), rng.uniform(1.5, 6.5, n_tags)])
    t = 0.01 * np.arange(n_reports)
    tag = np.arange(n_reports) % n_tags
    phase = rng.uniform(0, 2 * np.pi, n_tags)[tag]
    truth = np.column_stack([home[tag, 0] + np.cos(t + phase), home[tag, 1] + np.sin(t + phase), np.ones(n_reports)])
    ranges = np.linalg.norm(truth[:, None, :] - ANCHORS[None], axis=2) + rng.normal(0.0, sigma_m, (n_reports, 8))
    rx = rng.normal(-80.0, 2.0, (n_reports, 8))
    fp = rx - rng.uniform(0.5, 2.5, (n_reports, 8))  # LOS: the first path carries the power
    ids = [f"A{j}" for j in range(8)]
    reports = [UwbReport("bench", f"tag-{i % n_tags}", 1_000.0 + 0.01 * i, tuple(
        RangeReading(ids[j], float(ranges[i, j]), float(rx[i, j]), float(fp[i, j])) for j in range(8)))
        for i in range(n_reports)]
    return reports, RangeBatch.of(ranges, rx_power_dbm=rx, fp_power_dbm=fp, tag_height_m=1.0)


def _like_the_engine(arrays: RangeBatch, settings: EngineSettings) -> RangeBatch:
    """The peer's arrays with the height prior the engine gives these reports (their tags
    declare no height: the default height within LOCUS_DEFAULT_TAG_HEIGHT_SIGMA_M), so the
    estimator does the same work in both."""
    sigma_m = settings.default_tag_height_sigma_m
    return replace(arrays, tag_height_sigma_m=np.full(arrays.n, sigma_m) if sigma_m > 0 else None)


def bench(method: str, n_reports: int, repeats: int) -> dict:
    """Steady state, as a long-running server sees it: each run's engine first locates the
    tags' previous ``n_reports`` (their states and tracks exist), then the timed ones."""
    model = SiteModel.from_deployment(deployment())
    reports, arrays = simulate(2 * n_reports)
    warm, timed = reports[:n_reports], reports[n_reports:]
    settings = EngineSettings(method=method)
    timed_arrays = _like_the_engine(arrays, settings).take(slice(n_reports, None))
    solver = build("uwb", settings.estimator_settings()).fit(model.floor_survey(model.floors["f0"], [],
                                                                                 tag_height_m=1.0))
    engine_s, solver_s, fixes = [], [], 0
    for _ in range(repeats):
        engine = Engine(lambda site_id: model, settings)
        for s in range(0, n_reports, BATCH):
            engine.locate(warm[s:s + BATCH])
        # Batch by batch in turn, so load on the shared machine falls on both alike.
        t_engine = t_solver = 0.0
        fixes = 0
        for s in range(0, n_reports, BATCH):
            t0 = time.perf_counter()
            fixes += len(engine.locate(timed[s:s + BATCH]).fixes)
            t1 = time.perf_counter()
            solver.predict(timed_arrays.take(slice(s, s + BATCH)))
            t_engine, t_solver = t_engine + t1 - t0, t_solver + time.perf_counter() - t1
        engine_s.append(t_engine)
        solver_s.append(t_solver)
    engine_rate = n_reports / float(np.median(engine_s))
    solver_rate = n_reports / float(np.median(solver_s))
    return {"engine_reports_per_s": round(engine_rate), "solver_reports_per_s": round(solver_rate),
            "ratio": round(engine_rate / solver_rate, 3), "fixes": fixes, "n_reports": n_reports}


def bench_one_per_call(method: str, n_reports: int, repeats: int) -> dict:
    """One report per call, as a gateway posting one report per request makes the locator
    call the engine when nothing else waits: the engine's and the estimator's cost per call,
    where fixed per-call work (not per report) is what counts."""
    model = SiteModel.from_deployment(deployment())
    reports, arrays = simulate(2 * n_reports, n_tags=50)
    warm, timed = reports[:n_reports], reports[n_reports:]
    settings = EngineSettings(method=method)
    arrays = _like_the_engine(arrays, settings)
    solver = build("uwb", settings.estimator_settings()).fit(model.floor_survey(model.floors["f0"], [],
                                                                                 tag_height_m=1.0))
    engine_s, solver_s = [], []
    for _ in range(repeats):
        engine = Engine(lambda site_id: model, settings)
        engine.locate(warm)
        t_engine = t_solver = 0.0
        for i, report in enumerate(timed):
            t0 = time.perf_counter()
            engine.locate([report])
            t1 = time.perf_counter()
            solver.predict(arrays.take(slice(n_reports + i, n_reports + i + 1)))
            t_engine, t_solver = t_engine + t1 - t0, t_solver + time.perf_counter() - t1
        engine_s.append(t_engine)
        solver_s.append(t_solver)
    engine_ms = 1000 * float(np.median(engine_s)) / n_reports
    solver_ms = 1000 * float(np.median(solver_s)) / n_reports
    return {"engine_ms_per_call": round(engine_ms, 3), "solver_ms_per_call": round(solver_ms, 3),
            "ratio": round(solver_ms / engine_ms, 3), "n_calls": n_reports}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--reports", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--one-per-call", type=int, default=500, help="reports located one per call (0: skip)")
    args = parser.parse_args(argv)
    result = {method: bench(method, args.reports, args.repeats) for method in ("auto", "uwb")}
    if args.one_per_call:
        for method in ("auto", "uwb"):
            result[method]["one_per_call"] = bench_one_per_call(method, args.one_per_call, args.repeats)
    if args.json:
        print(json.dumps(result))
    else:
        for method, figures in result.items():
            print(f"[{method}] " + ", ".join(f"{k} {v}" for k, v in figures.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
