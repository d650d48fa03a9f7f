"""Argument checks shared by the core's public entries: what was expected and what came.

Every estimator validates its inputs with these at its public entry, so a wrong shape or a
NaN where a number belongs raises the same message wherever it enters.
"""

from __future__ import annotations

import numpy as np

__all__ = ["as_anchors", "as_per_report", "as_ranges", "as_rss", "check_positive"]


def as_anchors(anchor_positions_m) -> np.ndarray:
    """(m, 3) finite float anchor positions (m >= 1)."""
    a = np.asarray(anchor_positions_m, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 1:
        raise ValueError(f"Expected anchor_positions_m of shape (m, 3), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("Expected finite anchor_positions_m, got NaN or inf")
    return a


def as_ranges(ranges_m, n_anchors: int) -> np.ndarray:
    """(n, n_anchors) non-negative ranges, NaN = not measured; one report may be (m,)."""
    d = np.asarray(ranges_m, dtype=float)
    if d.ndim == 1:
        d = d[None, :]
    if d.ndim != 2 or d.shape[1] != n_anchors:
        raise ValueError(
            f"Expected ranges_m of shape (n, {n_anchors}) matching the anchors, got {d.shape}"
        )
    if np.isinf(d).any():
        raise ValueError("Expected finite ranges_m or NaN for 'not measured', got inf")
    if (d < 0).any():
        raise ValueError(f"Expected non-negative ranges_m, got minimum {np.nanmin(d)}")
    return d


def as_per_report(value, n: int, name: str) -> np.ndarray:
    """A float or (n,) floats as finite (n,) floats."""
    v = np.asarray(value, dtype=float)
    if v.ndim == 0:
        v = np.full(n, float(v))
    if v.shape != (n,):
        raise ValueError(f"Expected {name} as a float or shape ({n},), got {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError(f"Expected finite {name}, got NaN or inf")
    return v


def as_rss(rss_dbm, n_aps: int | None) -> np.ndarray:
    """(q, a) RSS in dBm, NaN = not heard; one scan may be (a,)."""
    rss = np.asarray(rss_dbm, dtype=float)
    if rss.ndim == 1:
        rss = rss[None, :]
    if rss.ndim != 2 or (n_aps is not None and rss.shape[1] != n_aps):
        want = "(q, a)" if n_aps is None else f"(q, {n_aps})"
        raise ValueError(f"Expected rss_dbm of shape {want}, got {rss.shape}")
    if np.isinf(rss).any():
        raise ValueError("Expected finite rss_dbm or NaN for 'not heard', got inf")
    return rss


def check_positive(value: float, name: str) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"Expected {name} > 0, got {value}")
    return value
