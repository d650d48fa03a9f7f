"""Benchmarks of the estimation core against its peers, measured in the same run.

    .venv/bin/python bench/estimation.py --json

solver:   10,000 simulated 8-anchor LOS reports (sigma 3.5 cm): the batched
          ``solve_ranges`` against ``scipy.optimize.least_squares(method="lm")`` with the
          analytic Jacobian, called per report from the same LLSE starting points (given to
          scipy for free; Locus's time includes its own LLSE), and against one stacked
          ``least_squares(method="trf", jac_sparsity=...)`` call over all reports (2n
          unknowns, 8n residuals, the block-diagonal sparsity; finite differences grouped by
          it, LSMR steps). Median of 3 repeats for scipy (~2 s each) and of 11 for Locus
          (~20 ms each, where load noise is larger).
wifi_knn: ``WifiKnn`` against scikit-learn ``KNeighborsRegressor(weights="distance")`` on
          UJIIndoorLoc (19,937 training, 1,111 validation scans), batched and one query at
          a time, and whether the predictions agree ("identical": equal to rounding on the
          queries whose k neighbours share one floor). Like for like: k = 3, Euclidean,
          1/d weights, scikit-learn given ``WifiKnn.transform``'s "powed" features (brute
          force, float64), and its batched time excludes that transform. No thread limits
          are set: both run on their default pools ("threads": OpenBLAS for numpy's
          products, OpenMP for scikit-learn's search), and the two are timed alternately
          (median of 7) so load on a shared machine falls on both. "uji_selected": the settings
          ``select_wifi_knn`` picks by grouped CV on the training scans (groups = RP ids,
          scans that heard nothing dropped as the adapter does), scored on validation.
          Stronger peers beside the dense one: scikit-learn on CSR input (the features
          shifted so "not heard" is 0, which leaves Euclidean distances unchanged: most of a
          scan's 520 APs are zeros) and faiss-cpu's exact ``IndexFlatL2`` (float32, then the
          same 1/d vote; ``pip install faiss-cpu``, skipped where absent).

Timings are ratios against the peer measured here; nothing asserts on them.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.estimation import llse, solve_ranges  # noqa: E402

UJI_ZIP = Path("/work/shared/datasets/ujiindoorloc/UJIIndoorLoc.zip")
REPEATS = 3
SOLVER_LOCUS_REPEATS = 11
WIFI_BATCHED_REPEATS = 7


def _median_time(fn, repeats: int = REPEATS) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


# --------------------------------------------------------------------------- solver


def simulate_reports(n_reports: int, *, sigma_m: float = 0.035, seed: int = 0):
    """8 anchors at 2 m round a 10 x 8 m room, tags at 1 m inside it, LOS Gaussian noise."""
    rng = np.random.default_rng(seed)
    anchors = np.array(
        [[0, 0, 2], [10, 0, 2], [10, 8, 2], [0, 8, 2], [5, 0, 2], [10, 4, 2], [5, 8, 2], [0, 4, 2]],
        dtype=float,
    )
    truth = np.column_stack(
        [rng.uniform(0.5, 9.5, n_reports), rng.uniform(0.5, 7.5, n_reports), np.ones(n_reports)]
    )
    ranges = np.linalg.norm(truth[:, None, :] - anchors[None], axis=2)
    ranges += rng.normal(0.0, sigma_m, ranges.shape)
    return anchors, ranges, truth


def _scipy_per_report(anchors, ranges, start, tag_height_m=1.0):
    from scipy.optimize import least_squares

    def fun(xy, d):
        diff = np.array([xy[0], xy[1], tag_height_m]) - anchors
        return np.sqrt(np.einsum("ij,ij->i", diff, diff)) - d

    def jac(xy, d):
        diff = np.array([xy[0], xy[1], tag_height_m]) - anchors
        dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        return diff[:, :2] / dist[:, None]

    out = np.empty((ranges.shape[0], 2))
    for i in range(ranges.shape[0]):
        out[i] = least_squares(fun, start[i, :2], jac=jac, args=(ranges[i],), method="lm").x
    return out


def _scipy_stacked(anchors, ranges, start, tag_height_m=1.0):
    """All reports in one ``least_squares(method="trf", jac_sparsity=...)`` call."""
    from scipy import sparse
    from scipy.optimize import least_squares

    n, m = ranges.shape
    dz2 = (tag_height_m - anchors[:, 2]) ** 2

    def fun(x):
        xy = x.reshape(n, 2)
        dx = xy[:, None, 0] - anchors[None, :, 0]
        dy = xy[:, None, 1] - anchors[None, :, 1]
        return (np.sqrt(dx**2 + dy**2 + dz2) - ranges).ravel()

    rows = np.repeat(np.arange(n * m), 2)
    cols = np.repeat(np.arange(n), 2 * m) * 2 + np.tile([0, 1], n * m)
    sparsity = sparse.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n * m, 2 * n))
    out = least_squares(fun, start[:, :2].ravel(), jac_sparsity=sparsity, method="trf", tr_solver="lsmr",
                        x_scale="jac")
    return out.x.reshape(n, 2)


def bench_solver(n_reports: int = 10_000) -> dict:
    anchors, ranges, truth = simulate_reports(n_reports)
    start, _ = llse(anchors, ranges, tag_height_m=1.0)
    t_locus, sol = _median_time(
        lambda: solve_ranges(anchors, ranges, dimension="2d"), SOLVER_LOCUS_REPEATS
    )
    t_scipy, xy = _median_time(lambda: _scipy_per_report(anchors, ranges, start))
    t_stacked, xy_stacked = _median_time(lambda: _scipy_stacked(anchors, ranges, start))
    err_locus = np.linalg.norm(sol.position_m[:, :2] - truth[:, :2], axis=1)
    err_scipy = np.linalg.norm(xy - truth[:, :2], axis=1)
    err_stacked = np.linalg.norm(xy_stacked - truth[:, :2], axis=1)
    return {
        "stacked_trf_fixes_per_s": n_reports / t_stacked,
        "speedup_vs_stacked_trf": t_stacked / t_locus,
        "stacked_trf_rmse_m": float(np.sqrt(np.mean(err_stacked**2))),
        "stacked_trf_max_position_difference_m": float(np.max(np.abs(sol.position_m[:, :2] - xy_stacked))),
        "n_reports": n_reports,
        "locus_fixes_per_s": n_reports / t_locus,
        "scipy_fixes_per_s": n_reports / t_scipy,
        "speedup": t_scipy / t_locus,
        "locus_rmse_m": float(np.sqrt(np.mean(err_locus**2))),
        "scipy_rmse_m": float(np.sqrt(np.mean(err_scipy**2))),
        "max_position_difference_m": float(np.max(np.abs(sol.position_m[:, :2] - xy))),
        "locus_ok_fraction": float(np.mean(sol.ok)),
    }


# --------------------------------------------------------------------------- wifi_knn


def load_ujiindoorloc(path: Path = UJI_ZIP):
    """(train, validation) dicts with rss_dbm (NaN = not heard), positions_m, floors."""

    def read(zf: zipfile.ZipFile, suffix: str) -> dict:
        name = next(n for n in zf.namelist() if n.lower().endswith(suffix))
        with zf.open(name) as fh:
            text = io.TextIOWrapper(fh, encoding="utf-8")
            header = text.readline().strip().split(",")
            data = np.loadtxt(text, delimiter=",")
        cols = {h.strip('"'): i for i, h in enumerate(header)}
        wap = [i for h, i in cols.items() if h.startswith("WAP")]
        rss = data[:, wap]
        rss[rss == 100] = np.nan  # UJIIndoorLoc writes 100 for "not detected"
        floors = np.array(
            [f"b{int(b)}f{int(f)}" for b, f in zip(data[:, cols["BUILDINGID"]], data[:, cols["FLOOR"]])],
            dtype=object,
        )
        return {
            "rss_dbm": rss,
            "positions_m": data[:, [cols["LONGITUDE"], cols["LATITUDE"]]],
            "floors": floors,
        }

    with zipfile.ZipFile(path) as zf:
        return read(zf, "trainingdata.csv"), read(zf, "validationdata.csv")


def bench_uji_selected(*, rng: int = 0) -> dict:
    """Per-site selection on UJIIndoorLoc training, then validation accuracy (as served)."""
    from app.datasets.ujiindoorloc import load, rp_id
    from app.estimation.wifi import select_wifi_knn

    train, test = load(UJI_ZIP)
    keep = np.isfinite(train.rss_dbm).any(axis=1)
    floors = np.array(train.floor_ids(), dtype=object)[keep]
    groups_of_floor = dict(zip(floors.tolist(), train.building[keep].tolist()))
    rps = [rp_id(*t) for t in zip(train.building, train.floor, train.space_id,
                                  train.relative_position)]
    t0 = time.perf_counter()
    model, report = select_wifi_knn(
        train.rss_dbm[keep], np.column_stack([train.lon_m, train.lat_m])[keep], floors,
        groups=np.array(rps, dtype=object)[keep], groups_of_floor=groups_of_floor, rng=rng,
    )
    t_select = time.perf_counter() - t0
    est = model.predict(test.rss_dbm)
    err = np.linalg.norm(est.position_m - np.column_stack([test.lon_m, test.lat_m]), axis=1)
    truth = np.array(test.floor_ids(), dtype=object)
    building = np.array([groups_of_floor.get(f) for f in est.floor])
    return {
        "mde_m": float(np.nanmean(err)),
        "floor_hit_rate": float(np.mean(est.floor == truth)),
        "building_hit_rate": float(np.mean(building == test.building)),
        "params": report["params"],
        "cv_score": report["score"],
        "cv_mde_m": report["mde_m"],
        "cv_floor_hit_rate": report["floor_hit_rate"],
        "cv_queries": report["n_queries"],
        "n_train": report["n_scans"],
        "select_s": t_select,
    }


def _median_times_alternating(fns, repeats: int) -> list[tuple[float, object]]:
    """(median time, last result) of each function, called in turn ``repeats`` times."""
    times = [[] for _ in fns]
    outs = [None] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            outs[i] = fn()
            times[i].append(time.perf_counter() - t0)
    return [(float(np.median(t)), out) for t, out in zip(times, outs)]


def _thread_pools() -> dict:
    """Threads of the native pools loaded (numpy's BLAS, scikit-learn's OpenMP)."""
    from threadpoolctl import threadpool_info

    return {f"{p['internal_api']}:{p['prefix']}": p["num_threads"] for p in threadpool_info()}


def bench_wifi_knn(*, n_single: int = 100, n_neighbors: int = 3) -> dict:
    if not UJI_ZIP.exists():
        return {"skipped": f"{UJI_ZIP} not found"}
    from sklearn.neighbors import KNeighborsRegressor

    from app.estimation import WifiKnn

    train, test = load_ujiindoorloc()
    # eps = 0: the same 1/d weights as scikit-learn, so predictions can be compared exactly.
    knn = WifiKnn(n_neighbors=n_neighbors, eps=0.0).fit(
        train["rss_dbm"], train["positions_m"], train["floors"]
    )
    X_train = knn.transform(train["rss_dbm"])
    X_test = knn.transform(test["rss_dbm"])
    sk = KNeighborsRegressor(n_neighbors=n_neighbors, weights="distance", algorithm="brute")
    # Position only: fit per floor would change the neighbours, so compare on all scans and
    # on the queries whose k neighbours share one floor (where WifiKnn's answer is the same).
    sk.fit(X_train, train["positions_m"])

    (t_locus, est), (t_sk, pred_sk) = _median_times_alternating(
        [lambda: knn.predict(test["rss_dbm"]), lambda: sk.predict(X_test)], WIFI_BATCHED_REPEATS
    )
    one_floor = np.array(
        [len(set(train["floors"][row])) == 1 for row in est.neighbor_indices]
    ) & (est.status == 0)
    diff = np.abs(est.position_m[one_floor] - pred_sk[one_floor])
    # UJIIndoorLoc coordinates are ~4.9e6 m (one ulp ~ 1e-9 m): compare to rounding.
    same = np.allclose(est.position_m[one_floor], pred_sk[one_floor], rtol=1e-14, atol=0)

    peers = _wifi_peers(knn, X_train, X_test, test["rss_dbm"], train["positions_m"], est, one_floor, n_neighbors)

    queries = test["rss_dbm"][:n_single]
    t_locus_1, _ = _median_time(lambda: [knn.predict(q[None, :]) for q in queries])
    t_sk_1, _ = _median_time(lambda: [sk.predict(knn.transform(q[None, :])) for q in queries])
    err = np.linalg.norm(est.position_m - test["positions_m"], axis=1)
    return {
        "n_train": int(X_train.shape[0]),
        "n_queries": int(X_test.shape[0]),
        "settings": {"n_neighbors": n_neighbors, "metric": knn.metric,
                     "representation": knn.representation},
        "threads": _thread_pools(),
        "locus_batched_s": t_locus,
        "sklearn_batched_s": t_sk,
        "batched_speedup": t_sk / t_locus,
        "locus_single_ms": 1e3 * t_locus_1 / n_single,
        "sklearn_single_ms": 1e3 * t_sk_1 / n_single,
        "single_speedup": t_sk_1 / t_locus_1,
        "compared_queries": int(one_floor.sum()),
        "max_position_difference_m": float(diff.max()) if diff.size else None,
        "identical": bool(diff.size and same),
        "identical_to_rounding": bool(diff.size and same),
        "locus_mean_error_m": float(np.nanmean(err)),
        "peers": peers,
        "locus_floor_hit_rate": float(np.mean(est.floor == test["floors"])),
        "uji_selected": bench_uji_selected(),
    }


def _wifi_peers(knn, X_train, X_test, rss_test, positions_m, est, one_floor, k: int) -> dict:
    """scikit-learn on CSR input and faiss's exact index against ``WifiKnn``, timed
    alternately with it (median of 7), predictions compared on the one-floor queries."""
    from scipy import sparse
    from sklearn.neighbors import KNeighborsRegressor

    base = knn._base()
    S_train = sparse.csr_matrix(X_train - base)  # "not heard" -> 0: a few % of entries stay
    S_test = sparse.csr_matrix(X_test - base)
    csr = KNeighborsRegressor(n_neighbors=k, weights="distance", algorithm="brute").fit(S_train, positions_m)
    fns = [lambda: knn.predict(rss_test), lambda: csr.predict(S_test)]
    peers: dict = {"density": float(S_train.nnz / np.prod(S_train.shape))}
    try:
        import faiss  # noqa: PLC0415 - optional peer
    except ImportError:
        faiss = None
        peers["faiss"] = {"skipped": "faiss-cpu not installed (pip install faiss-cpu)"}
    if faiss is not None:
        index = faiss.IndexFlatL2(X_train.shape[1])
        index.add(np.ascontiguousarray(X_train, dtype=np.float32))
        Q = np.ascontiguousarray(X_test, dtype=np.float32)

        def faiss_predict():
            d2, idx = index.search(Q, k)
            w = 1.0 / np.maximum(np.sqrt(np.maximum(d2, 0.0)), 1e-12)
            return (w[:, :, None] * positions_m[idx]).sum(axis=1) / w.sum(axis=1)[:, None]

        fns.append(faiss_predict)
    timed = _median_times_alternating(fns, WIFI_BATCHED_REPEATS)
    t_locus = timed[0][0]
    pred_csr = timed[1][1]
    peers["sklearn_csr"] = {"batched_s": timed[1][0], "locus_speedup": timed[1][0] / t_locus,
                            "max_position_difference_m": float(np.abs(est.position_m[one_floor]
                                                                      - pred_csr[one_floor]).max())}
    if faiss is not None:
        pred = timed[2][1]
        peers["faiss_flat_l2"] = {"batched_s": timed[2][0], "locus_speedup": timed[2][0] / t_locus,
                                  "version": faiss.__version__,
                                  "max_position_difference_m": float(np.abs(est.position_m[one_floor]
                                                                            - pred[one_floor]).max())}
    peers["locus_batched_s"] = t_locus
    # One query per call, the first 100 validation scans (Locus's own single figure is above).
    t_csr_1, _ = _median_time(lambda: [csr.predict(S_test[i]) for i in range(100)])
    peers["sklearn_csr"]["single_ms"] = 1e3 * t_csr_1 / 100
    if faiss is not None:
        def faiss_one(i):
            d2, idx = index.search(Q[i:i + 1], k)
            w = 1.0 / np.maximum(np.sqrt(np.maximum(d2, 0.0)), 1e-12)
            return (w[:, :, None] * positions_m[idx]).sum(axis=1) / w.sum(axis=1)[:, None]

        t_faiss_1, _ = _median_time(lambda: [faiss_one(i) for i in range(100)])
        peers["faiss_flat_l2"]["single_ms"] = 1e3 * t_faiss_1 / 100
    return peers


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--reports", type=int, default=10_000)
    parser.add_argument("--skip-wifi", action="store_true")
    args = parser.parse_args(argv)
    result = {"solver": bench_solver(args.reports)}
    result["wifi_knn"] = {"skipped": "--skip-wifi"} if args.skip_wifi else bench_wifi_knn()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for section, figures in result.items():
            print(f"[{section}]")
            for key, value in figures.items():
                print(f"  {key:28s} {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
