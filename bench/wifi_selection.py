"""WiFi model choice that generalises (issue 10 item 5): selection against the test set.

For every WiFi set it can build, prints (JSON) the model the per-site cross-validation
picks, its cross-validated score, the same model's score on the test set, the best fixed
setting of the grid on the test set, and the fixed peer (13-NN Bray-Curtis on "powed",
Torres-Sospedra et al. 2015; METHODS.md), both before (folds by reference point / exact
position, the old grouping) and after (folds by ``CV_CELL_M`` cells joined with reference
points and walks). Score = mean 2D error + 20 m x floor miss rate (the selection's own
score; on one-floor sets it is the mean error).

Sets: simulated office floors (``app.simulation.wifi_sites``) surveyed with one scan per
point along walks and with many scans per reference point; UJIIndoorLoc
(``../shared/datasets``) per building (its training scans of that building, its
validation scans of that building) and per phone (the whole site, with building then
floor voted, tested on each phone's validation scans).

    python bench/wifi_selection.py             # about 5 minutes on 2 cores (UJIIndoorLoc: 4)
    python bench/wifi_selection.py --only sim  # 15 s
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.estimation.wifi import score_wifi_grid, select_wifi_knn  # noqa: E402
from app.simulation.wifi_sites import simulated_wifi_site  # noqa: E402

DATASETS = Path(os.environ.get("LOCUS_DATASETS_DIR", Path(__file__).resolve().parents[2] / "shared" / "datasets"))
PEER = {"n_neighbors": 13, "metric": "braycurtis", "representation": "powed", "weighted": False,
        "weight_power": 1.0, "floor_neighbors": None}
#: The old grouping: scans of one reference point (or one exact position) only.
BEFORE_CELL_M = 1e-3
#: Also score grouped K-fold by 4 m cells (``--cells``).
CELLS = False


def _key(params: dict) -> tuple:
    return tuple(sorted((k, v) for k, v in params.items()))


def compare(data: dict, *, groups_of_floor=None, tests: dict[str, np.ndarray] | None = None,
            use_walks: bool = True) -> dict:
    """Selection before and after against the grid scored on the test scans (``tests``:
    name -> boolean mask of test rows, default all)."""
    tests = tests or {"all": np.ones(len(data["test_pos"]), dtype=bool)}
    out: dict = {"n_scans": int(len(data["pos"])), "n_test": int(len(data["test_pos"]))}
    rows_by_test = {}
    for name, mask in tests.items():
        rows = score_wifi_grid(data["rss"], data["pos"], data["floors"], data["test_rss"][mask],
                               data["test_pos"][mask], data["test_floors"][mask], groups_of_floor=groups_of_floor)
        rows_by_test[name] = {_key(r["params"]): r for r in rows}
    variants = [("before", "folds", BEFORE_CELL_M), ("after", "buffer", None)]
    if CELLS:
        variants.insert(1, ("cells_4m", "folds", 4.0))
    for label, validation, cell_m in variants:
        _, report = select_wifi_knn(data["rss"], data["pos"], data["floors"], groups=data.get("rp"),
                                    validation=validation, cell_m=cell_m, groups_of_floor=groups_of_floor, rng=0)
        out[label] = {"params": report["params"], "cv_score_m": round(report["expected_score"], 3),
                      "cv_floor_hit": round(report["expected_floor_hit_rate"], 4), "n_groups": report["n_groups"],
                      "cell_m": report["cell_m"], "walks_used": report["walks_used"], "test": {}}
        for name, by_key in rows_by_test.items():
            chosen = by_key[_key(report["params"])]
            best = min(by_key.values(), key=lambda r: r["score"])
            peer = by_key[_key(PEER)]
            out[label]["test"][name] = {
                "score_m": round(chosen["score"], 3), "mde_m": round(chosen["mde_m"], 3),
                "floor_hit": round(chosen["floor_hit_rate"], 4),
                "best_fixed_score_m": round(best["score"], 3), "best_fixed_params": best["params"],
                "vs_best": round(chosen["score"] / best["score"] - 1.0, 4),
                "cv_vs_test": round(report["expected_score"] / chosen["score"] - 1.0, 4),
                "peer_score_m": round(peer["score"], 3), "peer_mde_m": round(peer["mde_m"], 3),
                "peer_floor_hit": round(peer["floor_hit_rate"], 4),
                "vs_peer": round(chosen["score"] / peer["score"] - 1.0, 4),
            }
    return out


def simulated() -> dict:
    return {f"sim_{n}_scan_per_point": compare(simulated_wifi_site(rng=n, scans_per_point=n)) for n in (1, 5)}


def uji() -> dict:
    from app.datasets.ujiindoorloc import load, rp_id

    src = DATASETS / "ujiindoorloc" / "UJIIndoorLoc.zip"
    if not src.exists():
        return {"ujiindoorloc": {"skipped": f"{src} absent"}}
    train, test = load(src)
    keep = np.isfinite(train.rss_dbm).any(axis=1)
    rp = np.array([rp_id(*t) for t in zip(train.building, train.floor, train.space_id, train.relative_position)],
                  dtype=object)
    full = {"rss": train.rss_dbm[keep], "pos": np.column_stack([train.lon_m, train.lat_m])[keep],
            "floors": np.array(train.floor_ids(), dtype=object)[keep], "rp": rp[keep],
            "test_rss": test.rss_dbm, "test_pos": np.column_stack([test.lon_m, test.lat_m]),
            "test_floors": np.array(test.floor_ids(), dtype=object)}
    building = train.building[keep]
    out = {}
    for b in sorted(set(building.tolist())):
        tr, te = building == b, test.building == b
        part = {k: v[tr] for k, v in full.items() if not k.startswith("test_")}
        part.update({k: v[te] for k, v in full.items() if k.startswith("test_")})
        out[f"uji_building_{b}"] = compare(part)
    groups_of_floor = {f: str(b) for f, b in zip(full["floors"], building)}
    phones = {f"phone_{p}": test.phone_id == p for p in sorted(set(test.phone_id.tolist()))}
    out["uji_site_per_phone"] = compare(full, groups_of_floor=groups_of_floor, tests={"all": np.ones(len(test), bool),
                                                                                      **phones})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=["sim", "uji"], action="append")
    parser.add_argument("--cells", action="store_true", help="also grouped K-fold by 4 m cells")
    args = parser.parse_args()
    global CELLS
    CELLS = args.cells
    started = time.monotonic()
    result: dict = {}
    if not args.only or "sim" in args.only:
        result.update(simulated())
    if not args.only or "uji" in args.only:
        result.update(uji())
    result["seconds"] = round(time.monotonic() - started, 1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
