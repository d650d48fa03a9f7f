"""Anchor self-calibration in simulation: accuracy against the Cramer-Rao bound, honesty of
sigma under NLOS, and how many links per anchor a site needs.

    .venv/bin/python bench/anchor_calibration.py --json            # ~8 minutes on 2 busy cores
    .venv/bin/python bench/anchor_calibration.py --seeds 20 --json  # a quick look

Every draw ranges anchors through ``app.simulation.channel.UwbChannel`` (LOS sigma 3.5 cm,
positive NLOS excess per obstacle, first path weakened) for 20 rounds per pair, and
calibrates with three pinned anchors and the mount heights known within 1 cm.

los:      the flat (the demo flat's 16 anchors, 10 x 8 m) and the warehouse (6 x 4 ceiling
          anchors 12 m apart): horizontal RMSE of the free anchors over ``--seeds`` draws
          against the CRLB of the same draws (``calibration_crlb``: the links measured, each
          the mean of its samples). The peer is the bound.
nlos20:   obstacles on 20 % of the links: the worst error in sigmas (3D), the share of anchors
          within 3 sigma and within 1 sigma, the NLOS links found, the good links rejected;
          with the diagnostics (rx, fp powers) and without them. Peer: plain least squares
          on every link's mean distance, started at the truth (what the robust steps save).
walled:   the demo flat behind its walls (~70 % of the links NLOS), the demo of the README.
links:    30 anchors at random in a 40 x 30 m hall (at least 3 m apart, 4 m high), three
          pinned near three corners (the best-connected there); the radio range is cut until
          each anchor hears fewer others. By range: links per anchor (mean, min), the share of
          anchors placed (an anchor with too few links is left out, as a user would), RMSE,
          the share within 3 sigma, LOS and with 20 % NLOS. By links: the same per anchor,
          grouped by how many others it ranged.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.estimation.anchor_calibration import (  # noqa: E402
    CalibrationError,
    LinkStatus,
    calibrate_anchors,
    calibration_crlb,
)
from app.simulation.anchor_ranging import (  # noqa: E402
    flat_anchors,
    link_obstacles,
    simulate_anchor_ranges,
    warehouse_deployment,
)
from app.simulation.channel import UwbChannel  # noqa: E402

HEIGHT_SIGMA_M = 0.01
ROUNDS = 20
LOS_SIGMA_M = UwbChannel().los_sigma_m


def layouts() -> dict[str, tuple[np.ndarray, list[int]]]:
    xyz, ids, _ = flat_anchors()
    d = warehouse_deployment()
    w = np.array([[a["x_m"], a["y_m"], a["z_m"]] for a in d["anchors"]], float)
    return {"flat": (xyz, [ids.index(a) for a in ("P1", "P4", "P6")]), "warehouse": (w, [0, 5, 18])}


def calibrate(X, pins, s, *, powers=True, drop=()):
    pinned = np.full(X.shape, np.nan)
    pinned[pins] = X[pins]
    keep = ~np.isin(s.pairs, list(drop)).any(axis=1)
    return calibrate_anchors(
        s.pairs[keep], s.distance_m[keep], n_anchors=X.shape[0], pinned_m=pinned, heights_m=X[:, 2],
        height_sigma_m=HEIGHT_SIGMA_M, rx_power_dbm=s.rx_power_dbm[keep] if powers else None,
        fp_power_dbm=s.fp_power_dbm[keep] if powers else None)


def calibrate_leaving_out(X, pins, s, **kw):
    """Calibrate; where an anchor has too few links, leave it out and calibrate the rest."""
    drop: set[int] = set()
    while True:
        try:
            return calibrate(X, pins, s, drop=drop, **kw), drop
        except CalibrationError as exc:
            if exc.problem != "links" or set(exc.anchors) & set(pins):
                return None, drop | set(exc.anchors)
            drop |= set(exc.anchors)


def plain_least_squares(X, pins, s) -> np.ndarray:
    """The peer under NLOS: every link's mean distance, no rejection, started at the truth."""
    keys, inv = np.unique(s.pairs, axis=0, return_inverse=True)
    d = np.bincount(inv.ravel(), weights=s.distance_m) / np.bincount(inv.ravel())
    free = np.setdiff1d(np.arange(X.shape[0]), pins)

    def residual(v):
        P = X.copy()
        P[free, :2] = v.reshape(-1, 2)
        return d - np.linalg.norm(P[keys[:, 0]] - P[keys[:, 1]], axis=1)

    v = least_squares(residual, X[free, :2].ravel(), method="lm").x
    P = X.copy()
    P[free, :2] = v.reshape(-1, 2)
    return P


def bench_los(seeds: int) -> dict:
    out = {}
    for name, (X, pins) in layouts().items():
        free = np.setdiff1d(np.arange(X.shape[0]), pins)
        se, bound, times = [], [], []
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            s = simulate_anchor_ranges(X, None, rng=rng, rounds=ROUNDS)
            t0 = time.perf_counter()
            res = calibrate(X, pins, s)
            times.append(time.perf_counter() - t0)
            se.append(np.sum((res.position_m[free, :2] - X[free, :2]) ** 2, axis=1))
            keys, counts = np.unique(s.pairs, axis=0, return_counts=True)
            fixed = np.zeros(X.shape, bool)
            fixed[pins] = True
            cov = calibration_crlb(X, keys, LOS_SIGMA_M / np.sqrt(counts), pinned=fixed, height_sigma_m=HEIGHT_SIGMA_M)
            bound.append(cov[free, 0, 0] + cov[free, 1, 1])
        rmse, crlb = float(np.sqrt(np.mean(se))), float(np.sqrt(np.mean(bound)))
        out[name] = {"anchors": int(X.shape[0]), "free": int(free.size), "seeds": seeds, "rmse_m": round(rmse, 5),
                     "crlb_m": round(crlb, 5), "ratio": round(rmse / crlb, 4),
                     "seconds_per_calibration": round(float(np.median(times)), 3)}
    return out


def _nlos_stats(X, pins, seeds, *, powers, walls=None, share=0.2) -> dict:
    free = np.setdiff1d(np.arange(X.shape[0]), pins)
    ratios, ratios_xy, errs, peer, found, nlos, false_rej, placed, share_seen = [], [], [], [], 0, 0, 0, 0, []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        obst = link_obstacles(X, walls, nlos_share=share, rng=rng) if share else []
        s = simulate_anchor_ranges(X, (walls or []) + obst, rng=rng, rounds=ROUNDS)
        share_seen.append(s.nlos_link_share)
        res = calibrate(X, pins, s, powers=powers)
        placed += int(res.placed[free].sum())
        e = np.linalg.norm(res.position_m[free] - X[free], axis=1)
        cov = res.covariance_m2[free]
        exy = np.linalg.norm(res.position_m[free, :2] - X[free, :2], axis=1)
        ratios.append(e / res.sigma_m[free])
        ratios_xy.append(exy / np.sqrt(cov[:, 0, 0] + cov[:, 1, 1]))
        errs.append(exy)
        truth = s.nlos[res.link_pairs[:, 0], res.link_pairs[:, 1]]
        rejected = np.isin(res.link_status, LinkStatus.rejected())
        found += int((truth & rejected).sum())
        nlos += int(truth.sum())
        false_rej += int((rejected & ~truth).sum())
        if powers and walls is None:
            P = plain_least_squares(X, pins, s)
            peer.append(np.linalg.norm(P[free, :2] - X[free, :2], axis=1))
    r, rxy, e = np.concatenate(ratios), np.concatenate(ratios_xy), np.concatenate(errs)
    out = {"seeds": seeds, "nlos_link_share": round(float(np.mean(share_seen)), 3),
           "placed": round(placed / (seeds * free.size), 4),
           "max_error_over_sigma": round(float(np.nanmax(r)), 3),
           "within_3_sigma": round(float(np.mean(r <= 3)), 4),
           "within_1_sigma_xy": round(float(np.mean(rxy <= 1)), 4),
           "rmse_m": round(float(np.sqrt(np.nanmean(e**2))), 5), "max_error_m": round(float(np.nanmax(e)), 4),
           "nlos_links_found": round(found / max(nlos, 1), 4), "good_links_rejected": false_rej}
    if peer:
        p = np.concatenate(peer)
        out["peer_plain_least_squares"] = {"rmse_m": round(float(np.sqrt(np.mean(p**2))), 4),
                                           "max_error_m": round(float(p.max()), 4),
                                           "rmse_ratio_peer_over_locus": round(float(np.sqrt(np.mean(p**2))
                                                                                     / np.sqrt(np.nanmean(e**2))), 1)}
    return out


def bench_nlos(seeds: int) -> dict:
    return {name: {"diagnostics": _nlos_stats(X, pins, seeds, powers=True),
                   "no_diagnostics": _nlos_stats(X, pins, seeds, powers=False)}
            for name, (X, pins) in layouts().items()}


def bench_walled(seeds: int) -> dict:
    xyz, ids, walls = flat_anchors()
    pins = [ids.index(a) for a in ("P1", "P4", "P6")]
    return _nlos_stats(xyz, pins, seeds, powers=True, walls=walls, share=0.0)


def _hall(seed: int) -> np.ndarray:
    rng = np.random.default_rng([seed, 7])
    pts = []
    while len(pts) < 30:  # 30 anchors in a 40 x 30 m hall, at least 3 m apart, at 4 m
        p = rng.uniform([0, 0], [40, 30])
        if all(np.hypot(*(p - q)) >= 3.0 for q in pts):
            pts.append(p)
    return np.column_stack([np.array(pts), np.full(30, 4.0)])


def _pins_for(X: np.ndarray, degree: np.ndarray) -> list[int]:
    """Three pins as an integrator would choose them: near three corners of the hall, the
    best-connected of the five anchors nearest each corner."""
    pins = []
    for corner in ((0, 0), (40, 0), (0, 30)):
        near = np.argsort(np.linalg.norm(X[:, :2] - corner, axis=1))[:5]
        pins.append(int(near[np.argmax(degree[near])]))
    return sorted(set(pins))


def bench_links(seeds: int, ranges_m=(50, 20, 15, 12, 10, 9, 8)) -> dict:
    """Links per anchor: by radio range (the site's mean and minimum), and by each anchor's
    own number of links over every draw (what one anchor needs)."""
    by_range, per_anchor = [], {0.0: [], 0.2: []}
    for max_range in ranges_m:
        channel = UwbChannel(max_range_m=float(max_range))
        for share in (0.0, 0.2):
            degrees, mins, placed, total, sq, r3, refused = [], [], 0, 0, [], [], 0
            for seed in range(seeds):
                X = _hall(seed)
                rng = np.random.default_rng(seed)
                obst = link_obstacles(X, None, nlos_share=share, rng=rng, channel=channel) if share else []
                s = simulate_anchor_ranges(X, obst, rng=rng, rounds=ROUNDS, channel=channel)
                deg = np.bincount(np.unique(s.pairs, axis=0).ravel(), minlength=30)
                pins = _pins_for(X, deg)
                degrees.append(deg.mean())
                mins.append(deg.min())
                free = np.setdiff1d(np.arange(30), pins)
                total += free.size
                res, _ = calibrate_leaving_out(X, pins, s)
                if res is None:
                    refused += 1
                    per_anchor[share] += [(int(deg[a]), False, np.nan, False) for a in free]
                    continue
                e = np.linalg.norm(res.position_m - X, axis=1)
                exy = np.linalg.norm(res.position_m[:, :2] - X[:, :2], axis=1)
                for a in free:
                    ok = bool(res.placed[a])
                    per_anchor[share].append((int(deg[a]), ok, exy[a] if ok else np.nan,
                                              ok and bool(e[a] <= 3 * res.sigma_m[a])))
                ok = free[res.placed[free]]
                placed += ok.size
                sq.append(exy[ok] ** 2)
                r3.append(e[ok] <= 3 * res.sigma_m[ok])
            sq_all = np.concatenate(sq) if sq else np.array([np.nan])
            r3_all = np.concatenate(r3) if r3 else np.array([np.nan])
            by_range.append({"max_range_m": max_range, "nlos_share": share,
                             "links_per_anchor_mean": round(float(np.mean(degrees)), 1),
                             "links_per_anchor_min": int(np.min(mins)), "placed": round(placed / total, 4),
                             "rmse_m": round(float(np.sqrt(np.mean(sq_all))), 4) if sq else None,
                             "within_3_sigma": round(float(np.mean(r3_all)), 4) if r3 else None,
                             "refused": refused})
    by_links = []
    for share, rows in per_anchor.items():
        deg = np.array([r[0] for r in rows])
        ok = np.array([r[1] for r in rows])
        err = np.array([r[2] for r in rows], float)
        in3 = np.array([r[3] for r in rows])
        for lo, hi in ((0, 2), (3, 3), (4, 4), (5, 5), (6, 6), (7, 8), (9, 12), (13, 99)):
            sel = (deg >= lo) & (deg <= hi)
            if not sel.any():
                continue
            placed = sel & ok
            by_links.append({"nlos_share": share, "links": f"{lo}-{hi}" if hi > lo else str(lo),
                             "anchors": int(sel.sum()), "placed": round(float(placed.sum() / sel.sum()), 4),
                             "rmse_m": round(float(np.sqrt(np.nanmean(err[placed] ** 2))), 4) if placed.any() else None,
                             "p95_m": round(float(np.nanpercentile(err[placed], 95)), 4) if placed.any() else None,
                             "within_3_sigma": round(float(in3[placed].mean()), 4) if placed.any() else None})
    return {"by_range": by_range, "by_links": by_links}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=100, help="draws per layout (default 100)")
    parser.add_argument("--link-seeds", type=int, default=20, help="random halls per range (default 20)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    out = {"los": bench_los(args.seeds), "nlos20": bench_nlos(args.seeds), "walled_flat": bench_walled(args.seeds),
           "links": bench_links(args.link_seeds)}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for name, r in out["los"].items():
            print(f"LOS {name}: RMSE {r['rmse_m']} m, CRLB {r['crlb_m']} m, ratio {r['ratio']}")
        for name, r in out["nlos20"].items():
            for kind, v in r.items():
                print(f"20% NLOS {name} ({kind}): worst {v['max_error_over_sigma']} sigma, "
                      f"{v['within_3_sigma']:.1%} within 3 sigma, RMSE {v['rmse_m']} m")
        w = out["walled_flat"]
        print(f"walled flat: worst {w['max_error_over_sigma']} sigma, RMSE {w['rmse_m']} m, max {w['max_error_m']} m")
        for row in out["links"]["by_range"] + out["links"]["by_links"]:
            print(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
