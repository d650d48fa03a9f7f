"""The consistent subset of a report's ranges: wild ranges (a late reflection, a decoding
error, hundreds of metres off) found before any fix is made from them.

A least-squares fit on all ranges is pulled towards a wild range by as far as the range is
wrong (tens to hundreds of metres), or does not converge; the residual screen that follows
a fit (:func:`app.estimation.nlos.nlos_from_residuals`) then has no good fit to start from.
Here the ranges are scored by subsets instead (RANSAC, Fischler and Bolles 1981, "Random
sample consensus", Comm. ACM 24(6); exhaustive over the minimal subsets when they are
few): every triple of a report's ranges gives a 2D fix (seed 000 eq. 2, z = tag height);
a triple is admissible when its own three ranges agree at its fix within ``tolerance_m``;
the admissible triple whose fix agrees with the most of the report's ranges (then the
smallest sum of squared residuals) wins, and its agreeing ranges are refitted together
and checked once more. A report none of whose triples is admissible admits no consistent
subset and gets ``STATUS.INCONSISTENT_RANGES``.

Only reports that need it pay for the subsets: a report whose full fit converged with
every residual within the tolerance is consistent as it is (its mask is all its ranges).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from app.estimation.checks import as_anchors, as_per_report, as_ranges, check_positive
from app.estimation.contract import STATUS

__all__ = ["GROSS_RANGE_ERROR_M", "Consensus", "consistent_ranges", "range_residuals"]

#: A range further than this from the fix of the report's other ranges is wild, not NLOS:
#: NLOS excesses of UWB are a few tens of cm to a few metres (seed 000 §4.1: ~15 cm a wall;
#: Kolakowski 2018's worst LS residuals 1.5-2.5 m; the seed 001 lobby's static excess, an
#: exponential tail, reaches 3-5 m, which plain LSS must keep to score the paper's);
#: decoding errors and late reflections are tens to hundreds of metres. Smaller excesses
#: are the residual screen's (``nlos_from_residuals``).
GROSS_RANGE_ERROR_M = 10.0
# At most this many triples per report (C(9, 3) = 84 < 120 < C(10, 3)); beyond, a fixed
# sample of them.
_MAX_TRIPLES = 120


@dataclass(frozen=True)
class Consensus:
    """Result of :func:`consistent_ranges`.

    used_mask : (n, m) bool, the consistent subset (all finite ranges where the report was
        consistent, or had too few ranges to judge).
    inconsistent : (n,) bool, the report admits no consistent subset of >= 3 ranges.
    searched : (n,) bool, the report's full fit was not consistent and its subsets were
        scored.
    """

    used_mask: np.ndarray
    inconsistent: np.ndarray
    searched: np.ndarray

    @property
    def status(self) -> np.ndarray:
        """(n,) int8: INCONSISTENT_RANGES where ``inconsistent``, else OK."""
        return np.where(self.inconsistent, STATUS.INCONSISTENT_RANGES, STATUS.OK).astype(np.int8)


def range_residuals(anchor_positions_m: np.ndarray, ranges_m: np.ndarray, position_m: np.ndarray) -> np.ndarray:
    """(n, m) ``||a_j - p|| - d_j`` at the fixes ``position_m`` (n, 3); NaN where a range or
    the fix is missing."""
    dist = np.linalg.norm(position_m[:, None, :] - anchor_positions_m[None, :, :], axis=2)
    return dist - ranges_m


def _leverage(anchors: np.ndarray, position_m: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(n, m) hat-matrix diagonal ``h_j = u_j^T (U^T U)^-1 u_j`` of a 2D fit at ``position_m``
    (u_j the horizontal part of the unit vector anchor -> fix), capped at 0.9; 0 where unused.

    A range wrong by e leaves only about ``(1 - h_j) e`` in its own residual (the fit moves
    towards it), so ``|r_j| / (1 - h_j)`` (the deletion residual, Cook and Weisberg 1982,
    "Residuals and Influence in Regression") is what is compared with the tolerance.
    """
    diff = position_m[:, None, :2] - anchors[None, :, :2]
    dist = np.linalg.norm(position_m[:, None, :] - anchors[None, :, :], axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = diff / np.maximum(dist, 1e-9)[..., None]
    u = np.where(valid[..., None] & np.isfinite(u), u, 0.0)
    a, b, d = (u[..., 0] ** 2).sum(1), (u[..., 0] * u[..., 1]).sum(1), (u[..., 1] ** 2).sum(1)
    det = a * d - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        h = (d[:, None] * u[..., 0] ** 2 - 2 * b[:, None] * u[..., 0] * u[..., 1] + a[:, None] * u[..., 1] ** 2) / det[:, None]
    return np.clip(np.nan_to_num(h, nan=0.0, posinf=0.0, neginf=0.0), 0.0, 0.9)


def _triples(k: int) -> np.ndarray:
    combos = np.array(list(combinations(range(k), 3)), dtype=np.int64).reshape(-1, 3)
    if len(combos) > _MAX_TRIPLES:
        keep = np.random.default_rng(0).choice(len(combos), _MAX_TRIPLES, replace=False)
        combos = combos[np.sort(keep)]
    return combos


def consistent_ranges(
    anchor_positions_m: np.ndarray,
    ranges_m: np.ndarray,
    *,
    tag_height_m: float | np.ndarray = 1.0,
    tolerance_m: float = GROSS_RANGE_ERROR_M,
    position_m: np.ndarray | None = None,
    converged_mask: np.ndarray | None = None,
) -> Consensus:
    """The largest subset of each report's ranges that agree on one position.

    Parameters
    ----------
    anchor_positions_m : (m, 3) float
    ranges_m : (n, m) float, NaN where not measured.
    tag_height_m : float or (n,) float, z of the 2D fixes.
    tolerance_m : float > 0, the largest residual of a consistent range (metres).
    position_m : (n, 3) float or None. The full fit of each report where the caller has it
        (NaN rows where it failed); None: fitted here (2D, all ranges).
    converged_mask : (n,) bool or None (all finite rows), which rows of ``position_m``
        converged (the others' subsets are scored).

    Returns
    -------
    Consensus
        Reports with fewer than 3 ranges are left as they are (consistent, all ranges).
        With 3 ranges there is no subset to fall back on: a full fit that did not converge
        or leaves a residual above ``tolerance_m`` is inconsistent.
    """
    from app.estimation.trilateration import solve_ranges

    anchors = as_anchors(anchor_positions_m)
    ranges = as_ranges(ranges_m, anchors.shape[0])
    tol = check_positive(tolerance_m, "tolerance_m")
    n, m = ranges.shape
    height = as_per_report(tag_height_m, n, "tag_height_m")
    valid = np.isfinite(ranges)
    count = valid.sum(axis=1)
    used = valid.copy()
    inconsistent = np.zeros(n, dtype=bool)
    searched = np.zeros(n, dtype=bool)
    judged = np.flatnonzero(count >= 3)
    if not judged.size:
        return Consensus(used, inconsistent, searched)

    def fit(rows, mask, start=None):
        return solve_ranges(anchors, np.where(mask, ranges[rows], np.nan), tag_height_m=height[rows],
                            dimension="2d", initial_position_m=start)

    if position_m is None:
        full = np.full((n, 3), np.nan)
        sol = fit(judged, valid[judged])
        converged = np.zeros(n, dtype=bool)
        converged[judged] = sol.status == STATUS.OK
        full[judged] = np.where(((sol.status == STATUS.OK) | (sol.status == STATUS.NOT_CONVERGED))[:, None],
                                sol.position_m, np.nan)
    else:
        full = np.asarray(position_m, dtype=float).reshape(n, 3).copy()
        full[:, 2] = np.where(np.isfinite(full[:, 0]), height, np.nan)
        converged = np.ones(n, dtype=bool) if converged_mask is None else np.asarray(converged_mask, dtype=bool)
    # Deletion residuals; a fit that did not converge (pulled by a wild range, or a poor
    # geometry) has its subsets scored.
    full[~converged] = np.nan
    res_full = np.abs(range_residuals(anchors, ranges, full)) / (1.0 - _leverage(anchors, full, valid))
    worst = np.max(np.where(valid, np.where(np.isnan(res_full), np.inf, res_full), -np.inf), axis=1)
    bad = judged[~(worst[judged] <= tol)]
    inconsistent[bad[count[bad] == 3]] = True
    bad = bad[count[bad] >= 4]
    searched[bad] = True
    if not bad.size:
        return Consensus(used, inconsistent, searched)

    # Every (report, triple of its ranges) as one row of one batched solve.
    pair_row, triple_cols = [], []
    for k in np.unique(count[bad]).tolist():
        rows_k = bad[count[bad] == k]
        cols = np.array([np.flatnonzero(valid[i]) for i in rows_k.tolist()], dtype=np.int64)  # (r, k)
        tri = _triples(k)
        pair_row.append(np.repeat(rows_k, len(tri)))
        triple_cols.append(cols[:, tri].reshape(-1, 3))
    pair_row = np.concatenate(pair_row)
    triple_cols = np.concatenate(triple_cols)
    p = pair_row.size
    mask = np.zeros((p, m), dtype=bool)
    mask[np.arange(p)[:, None], triple_cols] = True
    sol = fit(pair_row, mask)
    res = np.abs(range_residuals(anchors, ranges[pair_row], sol.position_m))
    own_small = np.all(np.where(mask, res, 0.0) <= tol, axis=1)
    own_ok = (sol.status == STATUS.OK) & own_small
    # A triple that did not converge but sits within the tolerance at its last iterate is a
    # poor geometry (slow, not wrong): it makes the report unjudgeable, not inconsistent.
    slow = (sol.status == STATUS.NOT_CONVERGED) & own_small
    agree = valid[pair_row] & (res <= tol) & own_ok[:, None]
    # Each admissible triple's agreeing ranges refitted together and checked by their
    # deletion residuals (a range a little over the tolerance is absorbed by a fit that
    # includes it); a set that fails falls back to its triple alone.
    grow = np.flatnonzero(own_ok & (agree.sum(axis=1) > 3))
    if grow.size:
        refit = fit(pair_row[grow], agree[grow], sol.position_m[grow])
        r_g = np.abs(range_residuals(anchors, ranges[pair_row[grow]], refit.position_m))
        r_g /= 1.0 - _leverage(anchors, refit.position_m, agree[grow])
        holds = (refit.status == STATUS.OK) & np.all(np.where(agree[grow], r_g, 0.0) <= tol, axis=1)
        agree[grow[~holds]] = mask[grow[~holds]]
        res[grow[holds]] = np.abs(range_residuals(anchors, ranges[pair_row[grow[holds]]], refit.position_m[holds]))
    n_agree = agree.sum(axis=1)
    ss = np.where(agree, res**2, 0.0).sum(axis=1)
    # Rank per report: admissible first, most agreeing ranges, then the smallest residual sum.
    key = np.where(own_ok, -n_agree * 1e9 + np.minimum(ss, 1e8), np.inf)
    order = np.lexsort((key, pair_row))
    first = np.ones(p, dtype=bool)
    first[1:] = pair_row[order][1:] != pair_row[order][:-1]
    best = order[first]  # one pair per report of ``bad``, in report order
    rows_b = pair_row[best]
    found = own_ok[best]
    # No admissible triple: inconsistent, unless a triple is merely slow (then the report
    # is left as it was).
    unjudged = np.zeros(n, dtype=bool)
    unjudged[pair_row[slow]] = True
    judged_bad = rows_b[~found & ~unjudged[rows_b]]
    inconsistent[judged_bad] = True
    used[judged_bad] = False
    searched[rows_b[~found & unjudged[rows_b]]] = False
    used[rows_b[found]] = agree[best[found]]
    return Consensus(used, inconsistent, searched)
