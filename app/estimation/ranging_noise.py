"""A site's LOS ranging noise, estimated from the residuals of its own redundant fixes.

The unit-weight range sigma sets the residual screen's threshold (``nlos_from_residuals``)
and the covariance of every fix (``solve_ranges``). A fixed guess is wrong by hardware: a
DW1000 in a clean room ranges to 2-4 cm, other boards and antennas to 10-20 cm; with 5 cm
assumed and 15 cm real, the screen calls an NLOS anchor in almost every clean fix and
``accuracy_m`` claims a third of the error. The data say what it is:

- a fit of k ranges in 2D leaves residuals ``r_j`` with ``E[r_j^2] = sigma^2 (1 - h_jj)``,
  ``h_jj`` the diagonal of the hat matrix ``J (J^T J)^-1 J^T`` (the dof correction: the
  ``h_jj`` sum to the 2 unknowns; Cook and Weisberg 1982, "Residuals and Influence in
  Regression", internally studentised residuals), so ``z_j = r_j / sqrt(1 - h_jj)`` has
  standard deviation sigma whatever the geometry;
- pooled over many fixes, ``sigma = 1.4826 median |z_j|`` (the MAD about zero, the
  residuals' expectation; Hampel 1974, "The influence curve and its role in robust
  estimation", JASA 69) is unmoved by a minority of NLOS or wild ranges.

Only ranges the power rule calls LOS (or that have no diagnostics) of reports with at least
4 of them (2 degrees of freedom) after wild ranges are removed (:mod:`consensus`) enter.
Where a survey has located reports, the ranges' errors against the true distances give a
first estimate before any fix is made (:func:`survey_residuals`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from app.estimation.checks import as_anchors, as_per_report, as_ranges

__all__ = ["MAD_TO_SIGMA", "MIN_SIGMA_M", "UNKNOWN_SIGMA_M", "NoiseEstimate", "RangingNoise", "normalised_residuals",
           "redundant_residuals", "robust_sigma", "survey_residuals"]

MAD_TO_SIGMA = 1.4826
#: The estimate is never below this (no UWB radio ranges better; noiseless simulations
#: would otherwise claim micrometres).
MIN_SIGMA_M = 0.01
#: The sigma that locates while a floor has no estimate yet (its first few reports) and
#: estimation is on: the noisiest common UWB hardware's, so the residual screen does not
#: call a 15 cm-noise anchor NLOS before the site's own figure is in (the covariance is
#: then wide for those few fixes, never overconfident).
UNKNOWN_SIGMA_M = 0.2
# Reports used per call of ``redundant_residuals``: plenty for the pooled median, and the
# extra solve stays a small part of a batch's work.
_MAX_ROWS = 128
#: Reports per block of :meth:`RangingNoise.feed`: the first estimate after 8 reports (of
#: 6 or more ranges; else 24), refreshed as blocks double, then every 256.
BLOCK_SIZES = (8, 16, 32, 64, 128, 256)
# Screen-and-refit passes of ``redundant_residuals`` at most.
_PASSES = 4


def normalised_residuals(anchor_positions_m: np.ndarray, ranges_m: np.ndarray, position_m: np.ndarray,
                         used: np.ndarray, three_d: np.ndarray | None = None) -> np.ndarray:
    """(n, m) ``r_j / sqrt(1 - h_jj)`` of 2D fits at ``position_m`` (z fixed) over the ranges
    ``used``; NaN where a range is not used or the fit has no redundancy (h_jj >= 1). Rows
    of ``three_d`` (n,) bool are 3D fits: the hat matrix of x, y and z (a height prior's
    information left out, which errs towards a larger sigma)."""
    anchors = as_anchors(anchor_positions_m)
    if three_d is not None and np.any(three_d):
        out = np.full(np.shape(ranges_m), np.nan)
        flat = ~np.asarray(three_d, dtype=bool)
        if flat.any():
            out[flat] = normalised_residuals(anchors, ranges_m[flat], position_m[flat], used[flat])
        p, rr, uu = position_m[~flat], ranges_m[~flat], used[~flat]
        diff = p[:, None, :] - anchors[None]
        dist = np.linalg.norm(diff, axis=2)
        u = np.where(uu[..., None], diff / np.maximum(dist, 1e-9)[..., None], 0.0)
        G = np.einsum("nmi,nmj->nij", u, u)
        with np.errstate(invalid="ignore", divide="ignore"):
            ok = np.linalg.cond(G) < 1e10
            Gi = np.linalg.inv(np.where(ok[:, None, None], G, np.eye(3)))
            h = np.einsum("nmi,nij,nmj->nm", u, Gi, u)
            z = (dist - rr) / np.sqrt(1.0 - h)
        out[~flat] = np.where(uu & ok[:, None] & (h < 0.999) & np.isfinite(z), z, np.nan)
        return out
    dist = np.linalg.norm(position_m[:, None, :] - anchors[None, :, :], axis=2)
    r = dist - ranges_m
    with np.errstate(invalid="ignore", divide="ignore"):
        u = (position_m[:, None, :2] - anchors[None, :, :2]) / np.maximum(dist, 1e-9)[..., None]
    u = np.where(used[..., None], u, 0.0)
    a, b, d = (u[..., 0] ** 2).sum(1), (u[..., 0] * u[..., 1]).sum(1), (u[..., 1] ** 2).sum(1)
    det = a * d - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        h = (d[:, None] * u[..., 0] ** 2 - 2 * b[:, None] * u[..., 0] * u[..., 1]
             + a[:, None] * u[..., 1] ** 2) / det[:, None]
        z = r / np.sqrt(1.0 - h)
    return np.where(used & (h < 0.999) & np.isfinite(z), z, np.nan)


def robust_sigma(z: np.ndarray) -> float:
    """``1.4826 median |z|`` of the finite values (NaN when there are none)."""
    z = np.asarray(z, dtype=float)
    z = z[np.isfinite(z)]
    return float(MAD_TO_SIGMA * np.median(np.abs(z))) if z.size else float("nan")


def redundant_residuals(anchor_positions_m: np.ndarray, ranges_m: np.ndarray, *, tag_height_m=1.0,
                        exclude: np.ndarray | None = None, min_ranges: int = 4,
                        tag_height_sigma_m: np.ndarray | None = None) -> np.ndarray:
    """The normalised residuals (flat array) of 2D fits of the reports with at least
    ``min_ranges`` ranges not in ``exclude`` (for example the power rule's NLOS), after
    wild ranges are dropped (:func:`app.estimation.consensus.consistent_ranges`). At most
    128 reports, evenly spread over the batch. With ``tag_height_sigma_m`` (n,) the fits
    are 3D where the ranges observe z better than the height prior (as the fixes are): a
    wrong assumed height would otherwise read as ranging noise."""
    from app.estimation.consensus import consistent_ranges

    anchors = as_anchors(anchor_positions_m)
    ranges = as_ranges(ranges_m, anchors.shape[0])
    n = ranges.shape[0]
    height = as_per_report(tag_height_m, n, "tag_height_m")
    spread = None if tag_height_sigma_m is None else as_per_report(tag_height_sigma_m, n, "tag_height_sigma_m")
    keep = np.isfinite(ranges) if exclude is None else np.isfinite(ranges) & ~np.asarray(exclude, dtype=bool)
    rows = np.flatnonzero(keep.sum(axis=1) >= int(min_ranges))
    if rows.size > _MAX_ROWS:
        rows = rows[np.linspace(0, rows.size - 1, _MAX_ROWS).round().astype(int)]
    if not rows.size:
        return np.zeros(0)
    r = np.where(keep[rows], ranges[rows], np.nan)
    consensus = consistent_ranges(anchors, r, tag_height_m=height[rows])
    used = consensus.used_mask & np.isfinite(r)
    good = ~consensus.inconsistent & (used.sum(axis=1) >= int(min_ranges))
    if not good.any():
        return np.zeros(0)
    r, used, h = r[good], used[good], height[rows][good]
    s = None if spread is None else spread[rows][good]
    z = _fit_residuals(anchors, np.where(used, r, np.nan), h, s)
    # Further passes: an NLOS range spreads its excess over the report's other residuals,
    # so the ranges the residual screen calls NLOS at the current estimate are left out and
    # the rest refitted, until the estimate settles (a screen at 3 sigma barely trims LOS
    # residuals).
    from app.estimation.nlos import nlos_from_residuals

    sigma = robust_sigma(z)
    for _ in range(_PASSES):
        if not np.isfinite(sigma) or sigma <= 0:
            break
        screened = nlos_from_residuals(anchors, np.where(used, r, np.nan), tag_height_m=h,
                                       range_sigma_m=max(sigma, MIN_SIGMA_M), tag_height_sigma_m=s)
        mask = used & ~screened
        keep = mask.sum(axis=1) >= int(min_ranges)
        if not keep.any():
            break
        z = _fit_residuals(anchors, np.where(mask, r, np.nan)[keep], h[keep], None if s is None else s[keep])
        previous, sigma = sigma, robust_sigma(z)
        if abs(sigma - previous) < 0.05 * previous:
            break
    return z


def _fit_residuals(anchors: np.ndarray, r: np.ndarray, height: np.ndarray, spread=None) -> np.ndarray:
    from app.estimation.contract import SolveStatus
    from app.estimation.trilateration import solve_ranges

    sol = solve_ranges(anchors, r, tag_height_m=height, dimension="2d" if spread is None else "auto",
                       tag_height_sigma_m=spread)
    ok = sol.status == SolveStatus.OK
    z = normalised_residuals(anchors, r[ok], sol.position_m[ok], np.isfinite(r[ok]), sol.dimension[ok] == 3)
    return z[np.isfinite(z)]


def survey_residuals(anchor_positions_m: np.ndarray, ranges_m: np.ndarray, positions_m: np.ndarray, *,
                     exclude: np.ndarray | None = None) -> np.ndarray:
    """Range errors against the true distances of located survey reports (flat array):
    ``d_j - ||a_j - p||`` at the surveyed positions ``positions_m`` (n, 3), ranges in
    ``exclude`` (NLOS by power) left out. Static biases count as noise here, as they do in
    a fix."""
    anchors = as_anchors(anchor_positions_m)
    ranges = as_ranges(ranges_m, anchors.shape[0])
    true = np.linalg.norm(np.asarray(positions_m, dtype=float)[:, None, :] - anchors[None], axis=2)
    e = ranges - true
    if exclude is not None:
        e = np.where(np.asarray(exclude, dtype=bool), np.nan, e)
    return e[np.isfinite(e)]


@dataclass(frozen=True)
class NoiseEstimate:
    """What :class:`RangingNoise` says now: ``sigma_m`` (None until ``n_residuals`` reach
    the minimum), where it came from (``"residuals"``, ``"survey"`` or ``None``)."""

    sigma_m: float | None
    n_residuals: int
    source: str | None

    @property
    def upper_m(self) -> float | None:
        """``sigma_m (1 + 2 * 0.78 / sqrt(n))``: about a 2-sigma upper bound (the MAD's
        standard error is ~0.78 sigma / sqrt(n) for Gaussian residuals: its efficiency is
        37 %). What locates: an estimate from a few dozen residuals that happens to read low
        would make the screen drop good ranges."""
        if self.sigma_m is None:
            return None
        return self.sigma_m * (1.0 + 1.56 / np.sqrt(max(self.n_residuals, 1)))

    def to_dict(self) -> dict:
        return {"sigma_m": None if self.sigma_m is None else round(self.sigma_m, 4),
                "n_residuals": self.n_residuals, "source": self.source}


class RangingNoise:
    """The pooled estimate of one floor's ranging sigma over its latest residuals.

    ``feed`` takes reports block by block (see there); ``add(z)`` appends normalised residuals (a ring of ``capacity``, so the estimate follows
    a site whose radio changes); ``estimate()`` is the MAD sigma once ``min_residuals``
    are in, floored at ``MIN_SIGMA_M``. A survey's residuals (``prior``) serve until the
    fixes' own are enough.
    """

    def __init__(self, *, capacity: int = 4096, min_residuals: int = 40, block_sizes=BLOCK_SIZES):
        self.capacity = int(capacity)
        self.min_residuals = int(min_residuals)
        self.block_sizes = tuple(int(b) for b in block_sizes)
        self._z: deque = deque(maxlen=self.capacity)
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._n_pending = 0
        self._blocks = 0
        self._prior: tuple[float, int] | None = None
        # What the prior was taken from (the caller's key: a site's trained models).
        self.prior_of: object | None = None

    def prior(self, residuals: np.ndarray) -> None:
        """The survey's residuals, a first estimate (used only while the fixes' are too few)."""
        z = np.asarray(residuals, dtype=float)
        z = z[np.isfinite(z)]
        self._prior = (max(robust_sigma(z), MIN_SIGMA_M), int(z.size)) if z.size >= self.min_residuals else None

    def feed(self, anchor_positions_m: np.ndarray, ranges_m: np.ndarray, *, tag_height_m: np.ndarray,
             exclude: np.ndarray | None = None,
             tag_height_sigma_m: np.ndarray | None = None) -> list[tuple[int, int, float | None]]:
        """Take a batch of reports (in report order) and say which sigma locates which rows:
        ``[(start, stop, sigma_m or None), ...]`` covering the batch (the estimate's
        ``upper_m``).

        The reports are pooled in blocks of a fixed number of reports (``block_sizes``:
        8, 16, 32, 64, 128, then 256 each), and a block's residuals (:func:`redundant_residuals`)
        enter when it is complete, so a report is located with the estimate of the whole
        blocks before it. Blocks are counted in reports, not batches: the same reports give
        the same fixes in any batch size.
        """
        r = np.asarray(ranges_m, dtype=float)
        n = r.shape[0]
        h = np.broadcast_to(np.asarray(tag_height_m, dtype=float), (n,))
        # A height's sigma (0 where known) travels with its report into the block's fits.
        hs = np.zeros(n) if tag_height_sigma_m is None else np.broadcast_to(
            np.asarray(tag_height_sigma_m, dtype=float), (n,))
        ex = np.zeros(r.shape, dtype=bool) if exclude is None else np.asarray(exclude, dtype=bool)
        segments = []
        start = 0
        while start < n:
            size = self.block_sizes[min(self._blocks, len(self.block_sizes) - 1)]
            stop = min(n, start + size - self._n_pending)
            segments.append((start, stop, self.estimate().upper_m))
            self._pending.append((r[start:stop], h[start:stop], ex[start:stop], hs[start:stop]))
            self._n_pending += stop - start
            if self._n_pending >= size:
                block = [np.concatenate(parts) for parts in zip(*self._pending)]
                spread = block[3] if (block[3] > 0).any() else None
                self.add(redundant_residuals(anchor_positions_m, block[0], tag_height_m=block[1], exclude=block[2],
                                             tag_height_sigma_m=spread))
                self._pending, self._n_pending = [], 0
                self._blocks += 1
            start = stop
        return segments

    def add(self, z: np.ndarray) -> None:
        self._z.extend(np.asarray(z, dtype=float).ravel().tolist())

    def estimate(self) -> NoiseEstimate:
        n = len(self._z)
        if n >= self.min_residuals:
            return NoiseEstimate(max(robust_sigma(np.fromiter(self._z, dtype=float, count=n)), MIN_SIGMA_M),
                                 n, "residuals")
        if self._prior is not None:
            return NoiseEstimate(self._prior[0], self._prior[1], "survey")
        return NoiseEstimate(None, n, None)
