"""Mirror ambiguity of 2D fixes from anchors nearly on one line in plan.

Anchors exactly on a line give every range set two solutions mirrored across it (the
geometry is degenerate: ``trilateration._MIN_SPREAD_RATIO``). Anchors *nearly* on a line
(a corridor, a row of ceiling anchors: spread across the line 2-3 % of the spread along it)
still leave two minima of the range cost, one on each side, whose costs differ by less
than the noise tells apart; the solver lands on the one its start was nearer to, and its
covariance (the curvature at that minimum) claims centimetres for a fix that may be metres
away on the wrong side. So the check is on the minima, not an absolute threshold:

1. for each 2D fix whose used anchors' spread ratio (``sqrt(lambda_min / lambda_max)`` of
   their scatter in plan, scale-free) is below ``MAX_SPREAD_RATIO``, the fix is reflected
   across the anchors' principal line and the same weighted problem solved from there;
2. where that converges to a distinct point, the two weighted residual sums are compared
   in units of the range variance: the lower is the fix; the difference
   ``(SS_other - SS_fix) / sigma^2`` is the log-likelihood ratio of the two branches
   (times 2), and below ``DECISIVE_CHI2`` the data do not choose between them: the fix is
   ``ambiguous``, its covariance gets ``k d d^T`` (d the vector to the other branch, k so
   that ``accuracy_m`` reaches two of the fix's own sigmas past the other branch), and the other branch is reported for a tracker
   to choose (:meth:`app.estimation.tracking.PositionTracker.update_mixed`).

Foy 1976 ("Position-location solutions by Taylor-series estimation", IEEE Trans. AES 12)
on the local minima of range least squares; the test is a likelihood ratio between the two.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from app.estimation.contract import STATUS

__all__ = ["DECISIVE_CHI2", "MAX_SPREAD_RATIO", "MirrorCheck", "check_mirror"]

#: Fixes from anchors spread across their line by less than this fraction of their spread
#: along it are checked for a mirror minimum (beyond it the far branch is not a minimum of
#: ranges within a room).
MAX_SPREAD_RATIO = 0.25
#: A branch whose weighted residual sum exceeds the other's by this many range variances
#: is rejected by the data (a likelihood ratio of e^4.5 = 90 to 1).
DECISIVE_CHI2 = 9.0


@dataclass(frozen=True)
class MirrorCheck:
    """solution : the fixes, each on its better branch, ambiguous ones' covariance widened.
    ambiguous : (n,) bool. other_m : (n, 2) the other branch's x, y (NaN where none).
    branch_covariance_m2 : (n, 2, 2) each fix's own covariance before widening."""

    solution: object
    ambiguous: np.ndarray
    other_m: np.ndarray
    branch_covariance_m2: np.ndarray

    def quality(self) -> dict:
        """Per-fix figures for :class:`~app.estimation.contract.Estimate` quality: the flag,
        the other branch (NaN where none) and, for ambiguous fixes, the DRMS of a branch's
        own covariance (what a track that chose the branch may claim)."""
        own = np.sqrt(np.maximum(self.branch_covariance_m2[:, 0, 0] + self.branch_covariance_m2[:, 1, 1], 0.0))
        return {"mirror_ambiguous": np.array([bool(v) for v in self.ambiguous], dtype=object),
                "mirror_x_m": self.other_m[:, 0].copy(), "mirror_y_m": self.other_m[:, 1].copy(),
                "branch_accuracy_m": np.where(self.ambiguous, own, np.nan)}


def _principal_line(anchors_xy: np.ndarray, used: np.ndarray):
    """Per row: centroid (n, 2), unit direction (n, 2) and spread ratio (n,) of the used anchors."""
    w = used.astype(float)
    count = np.maximum(w.sum(axis=1), 1.0)
    c = (w @ anchors_xy) / count[:, None]
    dx = anchors_xy[None, :, 0] - c[:, None, 0]
    dy = anchors_xy[None, :, 1] - c[:, None, 1]
    a, b, d = (w * dx * dx).sum(1), (w * dx * dy).sum(1), (w * dy * dy).sum(1)
    half = 0.5 * (a + d)
    root = np.sqrt(np.maximum(0.25 * (a - d) ** 2 + b * b, 0.0))
    lo, hi = half - root, half + root
    theta = 0.5 * np.arctan2(2 * b, a - d)
    v = np.column_stack([np.cos(theta), np.sin(theta)])
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.nan_to_num(np.sqrt(np.clip(lo, 0, None) / hi), nan=0.0)
    return c, v, ratio


def check_mirror(anchor_positions_m: np.ndarray, ranges_m: np.ndarray, weights: np.ndarray, solution, *,
                 tag_height_m: np.ndarray, range_sigma_m: float, loss: str = "linear",
                 tag_height_sigma_m: np.ndarray | None = None) -> MirrorCheck:
    """The mirror check of a batch of :func:`~app.estimation.trilateration.solve_ranges` fixes.

    ``ranges_m`` and ``weights`` (n, m) are what the fixes were solved with (zero weight:
    unused), ``range_sigma_m`` the unit-weight sigma they were solved with.
    """
    from app.estimation.trilateration import solve_ranges

    sol = solution
    n = sol.status.shape[0]
    other = np.full((n, 2), np.nan)
    ambiguous = np.zeros(n, dtype=bool)
    branch_cov = sol.covariance_m2[:, :2, :2].copy()
    used = (weights > 0) & np.isfinite(ranges_m)
    c, v, ratio = _principal_line(anchor_positions_m[:, :2], used)
    todo = np.flatnonzero((sol.status == STATUS.OK) & (sol.dimension == 2) & (ratio < MAX_SPREAD_RATIO)
                          & (used.sum(axis=1) >= 3))
    if not todo.size:
        return MirrorCheck(sol, ambiguous, other, branch_cov)
    p = sol.position_m[todo]
    rel = p[:, :2] - c[todo]
    along = (rel * v[todo]).sum(axis=1, keepdims=True) * v[todo]
    start = p.copy()
    start[:, :2] = c[todo] + 2 * along - rel  # reflected across the principal line
    w = weights[todo]
    alt = solve_ranges(anchor_positions_m, np.where(used[todo], ranges_m[todo], np.nan), weights=np.where(used[todo], w, 0),
                       tag_height_m=tag_height_m[todo], dimension="2d", range_sigma_m=range_sigma_m, loss=loss,
                       tag_height_sigma_m=None if tag_height_sigma_m is None else tag_height_sigma_m[todo],
                       initial_position_m=start)
    h = tag_height_m[todo]

    def weighted_ss(q):
        q = np.column_stack([q[:, :2], h])
        r = np.linalg.norm(q[:, None, :] - anchor_positions_m[None], axis=2) - ranges_m[todo]
        return np.where(used[todo], w * r * r, 0.0).sum(axis=1)

    ss_fix, ss_alt = weighted_ss(p), weighted_ss(alt.position_m)
    d = alt.position_m[:, :2] - p[:, :2]
    sep = np.hypot(d[:, 0], d[:, 1])
    ranging_cov = sol.covariance_m2[todo, :2, :2]
    if tag_height_sigma_m is not None:
        # Distinct branches are told apart by the ranging noise: the error a wrong height
        # adds moves both branches alike, and would otherwise hide an ambiguity near the line.
        from app.estimation.trilateration import _height_error_covariance

        ranging_cov = ranging_cov - _height_error_covariance(
            anchor_positions_m, p, used[todo], np.where(used[todo], w, 0.0), np.asarray(tag_height_sigma_m)[todo])
    acc = np.sqrt(np.maximum(ranging_cov[:, 0, 0] + ranging_cov[:, 1, 1], 0.0))
    distinct = (alt.status == STATUS.OK) & (sep > np.maximum(3.0 * acc, 0.05))
    swap = distinct & (ss_alt < ss_fix)
    delta = np.abs(ss_alt - ss_fix) / range_sigma_m**2
    amb = distinct & (delta < DECISIVE_CHI2)

    rows_swap = todo[swap]
    if rows_swap.size:  # the better branch is the fix, with its own covariance and figures
        from app.estimation.trilateration import RangeSolution, _put_rows

        taken = RangeSolution(**{k: getattr(alt, k)[swap] for k in RangeSolution.__dataclass_fields__})
        sol = _put_rows(sol, rows_swap, taken)
        branch_cov[rows_swap] = taken.covariance_m2[:, :2, :2]
    position = sol.position_m.copy()
    covariance = sol.covariance_m2.copy()
    rows_amb = todo[amb]
    if rows_amb.size:
        other_xy = np.where(swap[amb, None], p[amb, :2], alt.position_m[amb, :2])
        other[rows_amb] = other_xy
        dd = other_xy - position[rows_amb, :2]
        # Along d, enough that the radius reaches past the other branch by two of its own
        # sigmas: (|d| + 2 acc)^2 in all (an error there is |d| give or take acc).
        gap = np.hypot(dd[:, 0], dd[:, 1])
        own = np.sqrt(np.maximum(branch_cov[rows_amb, 0, 0] + branch_cov[rows_amb, 1, 1], 0.0))
        scale = ((gap + 2.0 * own) ** 2 - own**2) / np.maximum(gap, 1e-9) ** 2
        covariance[rows_amb, :2, :2] += scale[:, None, None] * dd[:, :, None] * dd[:, None, :]
        ambiguous[rows_amb] = True
    out = replace(sol, position_m=position, covariance_m2=covariance)
    return MirrorCheck(out, ambiguous, other, branch_cov)
