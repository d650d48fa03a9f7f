"""Anchor self-calibration test data: seeded anchor-to-anchor ranging over two layouts.

``app.simulation.anchor_ranging`` simulates the ranging through the UWB channel model;
these helpers run it and hold what the tests compare against (true positions, the
measured links, the Cramer-Rao bound of the free anchors given the pins).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.estimation.anchor_calibration import AnchorCalibration, calibrate_anchors, calibration_crlb
from app.simulation.anchor_ranging import (
    AnchorRangeSamples,
    flat_anchors,
    link_obstacles,
    simulate_anchor_ranges,
    warehouse_deployment,
)
from app.simulation.channel import UwbChannel

#: Heights are given to the calibration within this (the tests' "known mount heights").
HEIGHT_SIGMA_M = 0.01


@dataclass(frozen=True)
class Layout:
    name: str
    positions_m: np.ndarray  # (n, 3)
    ids: tuple[str, ...]
    pins: tuple[int, ...]  # anchors whose x, y, z are pinned

    @property
    def pinned_m(self) -> np.ndarray:
        p = np.full(self.positions_m.shape, np.nan)
        p[list(self.pins)] = self.positions_m[list(self.pins)]
        return p

    @property
    def free(self) -> np.ndarray:
        f = np.ones(self.positions_m.shape[0], dtype=bool)
        f[list(self.pins)] = False
        return f


def flat_layout() -> Layout:
    """The demo flat's 16 anchors (10 x 8 m, all at 2 m), pinned at three corners."""
    xyz, ids, _ = flat_anchors()
    return Layout("flat", xyz, tuple(ids), tuple(ids.index(a) for a in ("P1", "P4", "P6")))


def warehouse_layout() -> Layout:
    """A 6 x 4 grid of ceiling anchors 12 m apart (64 x 40 m), pinned at three corners."""
    d = warehouse_deployment()
    xyz = np.array([[a["x_m"], a["y_m"], a["z_m"]] for a in d["anchors"]], float)
    return Layout("warehouse", xyz, tuple(a["id"] for a in d["anchors"]), (0, 5, 18))


LAYOUTS = {"flat": flat_layout, "warehouse": warehouse_layout}


@dataclass(frozen=True)
class Trial:
    layout: Layout
    samples: AnchorRangeSamples
    result: AnchorCalibration

    @property
    def error_m(self) -> np.ndarray:
        """(n,) 3D position error (NaN where not placed)."""
        return np.linalg.norm(self.result.position_m - self.layout.positions_m, axis=1)

    @property
    def error_xy_m(self) -> np.ndarray:
        return np.linalg.norm(self.result.position_m[:, :2] - self.layout.positions_m[:, :2], axis=1)

    def crlb_xy_m2(self, *, los_sigma_m: float) -> np.ndarray:
        """(n,) horizontal CRLB ``tr_xy(F^-1)`` with the links measured, each the mean of
        its samples of noise ``los_sigma_m``."""
        keys, counts = np.unique(self.samples.pairs, axis=0, return_counts=True)
        cov = calibration_crlb(self.layout.positions_m, keys, los_sigma_m / np.sqrt(counts),
                               pinned=np.isfinite(self.layout.pinned_m), height_sigma_m=HEIGHT_SIGMA_M)
        return cov[:, 0, 0] + cov[:, 1, 1]


def run_trial(layout: Layout, *, seed: int, nlos_share: float = 0.0, rounds: int = 20,
              channel: UwbChannel | None = None, powers: bool = True, **options) -> Trial:
    """Simulate ``rounds`` rounds of ranging (obstacles on ``nlos_share`` of the links) and
    calibrate with the true heights known within HEIGHT_SIGMA_M."""
    rng = np.random.default_rng(seed)
    X = layout.positions_m
    obstacles = link_obstacles(X, None, nlos_share=nlos_share, rng=rng, channel=channel) if nlos_share else []
    s = simulate_anchor_ranges(X, obstacles, rng=rng, rounds=rounds, channel=channel)
    result = calibrate_anchors(
        s.pairs, s.distance_m, n_anchors=X.shape[0], pinned_m=layout.pinned_m, heights_m=X[:, 2],
        height_sigma_m=HEIGHT_SIGMA_M, rx_power_dbm=s.rx_power_dbm if powers else None,
        fp_power_dbm=s.fp_power_dbm if powers else None, anchor_ids=layout.ids, **options)
    return Trial(layout, s, result)


def exact_pairs(X: np.ndarray, *, max_range_m: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Every pair within ``max_range_m`` once, with its exact 3D distance."""
    iu, ju = np.triu_indices(X.shape[0], 1)
    d = np.linalg.norm(X[iu] - X[ju], axis=1)
    keep = d <= max_range_m
    return np.column_stack([iu[keep], ju[keep]]), d[keep]
