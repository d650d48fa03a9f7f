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
- a range the fit left out has the prediction residual ``r_j`` with ``E[r_j^2] = sigma^2
  (1 + h_jj)`` (externally studentised: ``z_j = r_j / sqrt(1 + h_jj)``), so the ranges a
  residual screen dropped still say what the noise is;
- pooled over many fixes, ``sigma = 1.4826 median |z_j|`` (the MAD about zero, the
  residuals' expectation; Hampel 1974, "The influence curve and its role in robust
  estimation", JASA 69), recomputed over the residuals within 3.5 sigma
  (:func:`trimmed_sigma`), is unmoved by a minority of NLOS or wild ranges.

Only ranges the power rule calls LOS (or that have no diagnostics) of reports with at least
4 of them enter, wild ranges (:mod:`consensus`) never. Where a method's fixes are
LOS-screened least squares (``uwb``, ``filtered_lss`` and the ladders that run them), the
residuals are those of its own fixes (:func:`fix_residuals`: no second solve); for other
methods the engine fits a sample of each block's reports for them
(:func:`redundant_residuals`). Where a survey has located reports, the ranges' errors against
the true distances give a first estimate before any fix is made (:func:`survey_residuals`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from app.estimation.checks import as_anchors, as_per_report, as_ranges

__all__ = ["MAD_TO_SIGMA", "MIN_SIGMA_M", "UNKNOWN_SIGMA_M", "NoiseEstimate", "RangingNoise", "fix_residuals",
           "normalised_residuals", "redundant_residuals", "robust_sigma", "survey_residuals", "trimmed_sigma"]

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
# extra solve stays a small part of a block's work.
_MAX_ROWS = 128
#: Reports per block of :class:`RangingNoise`: the first estimate after 8 reports (of 6 or
#: more ranges; else 24), refreshed as blocks double, then every 2,048 (each block is one
#: call of the estimator at least: blocks much smaller than the locator's batches of
#: 2,048 would cost a call's fixed work each).
BLOCK_SIZES = (8, 16, 32, 64, 128, 256, 512, 1024, 2048)
#: Residuals beyond this many sigmas leave the pooled estimate (:func:`trimmed_sigma`).
TRIM_SIGMAS = 3.5
# Screen-and-refit passes of ``redundant_residuals`` at most.
_PASSES = 4


def normalised_residuals(anchor_positions_m: np.ndarray, ranges_m: np.ndarray, position_m: np.ndarray,
                         used: np.ndarray, three_d: np.ndarray | None = None, *,
                         left_out: np.ndarray | None = None) -> np.ndarray:
    """(n, m) studentised residuals ``d_j - ||a_j - p||`` of fits at ``position_m`` over the
    ranges ``used``: ``r_j / sqrt(1 - h_jj)`` for a range in the fit, and for a range of
    ``left_out`` (n, m) bool that the fit did not use, its prediction residual
    ``r_j / sqrt(1 + h_jj)`` (``h_jj = u_j^T (J^T J)^-1 u_j`` with J of the used ranges: the
    externally studentised residual; Cook and Weisberg 1982, ch. 2.2). Both have standard
    deviation sigma whatever the geometry. 2D fits (z fixed) by default; rows of
    ``three_d`` (n,) bool are 3D fits (x, y and z; a height prior's information left out,
    which errs towards a larger sigma). NaN elsewhere, and where a fit has no redundancy
    (h_jj >= 1)."""
    anchors = as_anchors(anchor_positions_m)
    position = np.asarray(position_m, dtype=float)
    diff = position[:, None, :] - anchors[None]
    dist = np.linalg.norm(diff, axis=2)
    r = dist - ranges_m
    with np.errstate(invalid="ignore", divide="ignore"):
        u = diff / np.maximum(dist, 1e-9)[..., None]
    flat = np.ones(r.shape[0], dtype=bool) if three_d is None else ~np.asarray(three_d, dtype=bool)
    u[flat, :, 2] = 0.0
    fitted = np.where(used[..., None], u, 0.0)
    G = np.matmul(fitted.transpose(0, 2, 1), fitted)
    G[flat, 2, 2] = 1.0  # z is no unknown of a 2D fit (its u_z are 0: h is unchanged)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        # Invertible, and not nearly singular: det against the cube of the mean eigenvalue
        # (cheaper than a condition number per row; anchors on one line in plan fail it).
        scale = np.trace(G, axis1=1, axis2=2) / 3.0
        ok = np.isfinite(G).all(axis=(1, 2)) & (np.linalg.det(G) > 1e-10 * scale**3)
        Gi = np.linalg.inv(np.where(ok[:, None, None], G, np.eye(3)))
        u = np.nan_to_num(u)
        h = (np.matmul(u, Gi) * u).sum(axis=2)
        inside = r / np.sqrt(1.0 - h)
        outside = r / np.sqrt(1.0 + h)
    z = np.where(used & (h < 0.999), inside, np.nan)
    if left_out is not None:
        z = np.where(np.asarray(left_out, dtype=bool) & ~used, outside, z)
    return np.where(ok[:, None] & np.isfinite(z), z, np.nan)


def fix_residuals(anchor_positions_m: np.ndarray, ranges_m: np.ndarray, position_m: np.ndarray,
                  fitted: np.ndarray, candidates: np.ndarray, three_d: np.ndarray | None = None, *,
                  min_ranges: int = 4) -> np.ndarray:
    """The normalised residuals (flat array) of fixes already made by LOS-screened least
    squares (``locate_uwb``'s LOS-only rows): no second solve.

    ``fitted`` (n, m) are the ranges each fix used; ``candidates`` (n, m) the ranges that
    were its to use (measured, LOS by the power rule or a classifier, not wild). The ranges
    the residual screen left out enter by their prediction residuals (see
    :func:`normalised_residuals`): a screen run at too low a sigma drops good ranges, and
    leaving them out would make the estimate read as low as the screen assumed; NLOS ranges
    it rightly dropped stand far out and the estimate trims them (:func:`trimmed_sigma`).
    Rows with fewer than ``min_ranges`` candidates, or fewer than 3 fitted, give nothing;
    a candidate more than ``GROSS_RANGE_ERROR_M`` off the fix is a wild range (as
    :mod:`app.estimation.consensus` calls one), never noise."""
    from app.estimation.consensus import GROSS_RANGE_ERROR_M

    anchors = as_anchors(anchor_positions_m)
    ranges = as_ranges(ranges_m, anchors.shape[0])
    fitted = np.asarray(fitted, dtype=bool) & np.isfinite(ranges)
    candidates = (np.asarray(candidates, dtype=bool) & np.isfinite(ranges)) | fitted
    rows = np.flatnonzero((candidates.sum(axis=1) >= int(min_ranges)) & (fitted.sum(axis=1) >= 3)
                          & np.isfinite(position_m).all(axis=1))
    if not rows.size:
        return np.zeros(0)
    z = normalised_residuals(anchors, ranges[rows], np.asarray(position_m, dtype=float)[rows], fitted[rows],
                             None if three_d is None else np.asarray(three_d, dtype=bool)[rows],
                             left_out=candidates[rows])
    z = z[np.isfinite(z)]
    return z[np.abs(z) <= GROSS_RANGE_ERROR_M]


def robust_sigma(z: np.ndarray) -> float:
    """``1.4826 median |z|`` of the finite values (NaN when there are none)."""
    z = np.asarray(z, dtype=float)
    z = z[np.isfinite(z)]
    return float(MAD_TO_SIGMA * np.median(np.abs(z))) if z.size else float("nan")


def trimmed_sigma(z: np.ndarray, *, cut_sigmas: float = TRIM_SIGMAS, max_iterations: int = 10) -> float:
    """The MAD sigma of the finite values, then again over those within ``cut_sigmas`` of
    zero at the current figure until it settles (0.1 %): the median of ``|z|`` truncated at
    ``c`` sigma is ``sqrt(2) erfinv(erf(c / sqrt(2)) / 2)`` sigma, which the figure divides by,
    so Gaussian residuals give the plain MAD figure (a 3.5-sigma cut moves it by 0.06 %)
    while far outliers (NLOS ranges a screen dropped) leave it: the MAD alone reads 10 %
    high with 8 % of them. NaN when there are no values."""
    from scipy.special import erf, erfinv

    a = np.abs(np.asarray(z, dtype=float))
    a = a[np.isfinite(a)]
    if not a.size:
        return float("nan")
    c = float(cut_sigmas)
    q = float(np.sqrt(2.0) * erfinv(0.5 * erf(c / np.sqrt(2.0))))
    sigma = MAD_TO_SIGMA * float(np.median(a))
    for _ in range(int(max_iterations)):
        kept = a[a <= c * sigma]
        if not kept.size or sigma <= 0:
            break
        previous, sigma = sigma, float(np.median(kept)) / q
        if abs(sigma - previous) <= 1e-3 * previous:
            break
    return sigma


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
    from app.estimation.contract import STATUS
    from app.estimation.trilateration import solve_ranges

    sol = solve_ranges(anchors, r, tag_height_m=height, dimension="2d" if spread is None else "auto",
                       tag_height_sigma_m=spread)
    ok = sol.status == STATUS.OK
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

    Reports are counted in blocks of a fixed number (``block_sizes``: 8, 16, ... then 2,048
    each), and a block's residuals enter the estimate when the block is complete, so a
    report is located with the estimate of the whole blocks before it and the same reports
    give the same fixes in any batch size. The caller locates in segments that never cross a
    block's end:

    - ``segment(n)``: how many of the next ``n`` reports the current estimate locates, and
      the sigma to locate them with (the estimate's ``upper_m``; None while there is none);
    - then ``take(n, residuals=..., ranges_m=...)``: the residuals of those reports' own
      fixes where they are LOS-screened least squares (:func:`fix_residuals`), and the
      other reports themselves, fitted for their residuals when the block is complete
      (:func:`redundant_residuals`).

    ``add(z)`` appends residuals directly (a ring of ``capacity``, so the estimate follows a
    site whose radio changes); ``estimate()`` is the trimmed MAD sigma (:func:`trimmed_sigma`)
    once ``min_residuals`` are in, floored at ``MIN_SIGMA_M``. A survey's residuals
    (``prior``) serve until the fixes' own are enough.
    """

    def __init__(self, *, capacity: int = 8192, min_residuals: int = 40, block_sizes=BLOCK_SIZES):
        self.capacity = int(capacity)
        self.min_residuals = int(min_residuals)
        self.block_sizes = tuple(int(b) for b in block_sizes)
        self._z: deque = deque(maxlen=self.capacity)
        self._pending_z: list[np.ndarray] = []
        self._pending_reports: list[tuple] = []
        self._anchors: np.ndarray | None = None
        self._n_pending = 0
        self._blocks = 0
        self._prior: tuple[float, int] | None = None
        self._estimate: NoiseEstimate | None = None
        # What the prior was taken from (the caller's key: a site's trained models).
        self.prior_of: object | None = None

    def prior(self, residuals: np.ndarray) -> None:
        """The survey's residuals, a first estimate (used only while the fixes' are too few)."""
        z = np.asarray(residuals, dtype=float)
        z = z[np.isfinite(z)]
        self._prior = (max(robust_sigma(z), MIN_SIGMA_M), int(z.size)) if z.size >= self.min_residuals else None
        self._estimate = None

    def _block_size(self) -> int:
        return self.block_sizes[min(self._blocks, len(self.block_sizes) - 1)]

    def segment(self, n_reports: int) -> tuple[int, float | None]:
        """``(count, sigma_m or None)``: the next ``count`` (<= ``n_reports``) reports are
        located with ``sigma_m`` (the estimate's ``upper_m``), up to the current block's end."""
        return min(int(n_reports), self._block_size() - self._n_pending), self.estimate().upper_m

    def take(self, n_reports: int, *, residuals: np.ndarray | None = None,
             anchor_positions_m: np.ndarray | None = None, ranges_m: np.ndarray | None = None,
             tag_height_m: np.ndarray | None = None, exclude: np.ndarray | None = None,
             tag_height_sigma_m: np.ndarray | None = None) -> None:
        """The ``n_reports`` reports the last ``segment`` located: ``residuals``, those of the
        reports' own fixes where they are LOS-screened least squares (:func:`fix_residuals`),
        and ``ranges_m`` (rows in report order, with their heights, ``exclude`` and height
        sigmas), reports whose fixes are not: their residuals come from fits of the whole
        block's such reports (:func:`redundant_residuals`, at most 128 of them) when it is
        complete."""
        if residuals is not None:
            self._pending_z.append(np.asarray(residuals, dtype=float).ravel())
        if ranges_m is not None and np.shape(ranges_m)[0]:
            r = np.asarray(ranges_m, dtype=float)
            n = r.shape[0]
            h = np.broadcast_to(np.asarray(tag_height_m, dtype=float), (n,))
            # A height's sigma (0 where known) travels with its report into the block's fits.
            hs = np.zeros(n) if tag_height_sigma_m is None else np.broadcast_to(
                np.asarray(tag_height_sigma_m, dtype=float), (n,))
            ex = np.zeros(r.shape, dtype=bool) if exclude is None else np.asarray(exclude, dtype=bool)
            self._anchors = anchor_positions_m
            self._pending_reports.append((r, h, ex, hs))
        self._n_pending += int(n_reports)
        if self._n_pending < self._block_size():
            return
        z = list(self._pending_z)
        if self._pending_reports:
            r, h, ex, hs = (np.concatenate(column) for column in zip(*self._pending_reports))
            z.append(redundant_residuals(self._anchors, r, tag_height_m=h, exclude=ex,
                                         tag_height_sigma_m=hs if (hs > 0).any() else None))
        self.add(np.concatenate(z) if z else np.zeros(0))
        self._pending_z, self._pending_reports, self._n_pending = [], [], 0
        self._blocks += 1

    def add(self, z: np.ndarray) -> None:
        self._z.extend(np.asarray(z, dtype=float).ravel().tolist())
        self._estimate = None

    def estimate(self) -> NoiseEstimate:
        if self._estimate is None:
            n = len(self._z)
            if n >= self.min_residuals:
                sigma = trimmed_sigma(np.fromiter(self._z, dtype=float, count=n))
                self._estimate = NoiseEstimate(max(sigma, MIN_SIGMA_M), n, "residuals")
            elif self._prior is not None:
                self._estimate = NoiseEstimate(self._prior[0], self._prior[1], "survey")
            else:
                self._estimate = NoiseEstimate(None, n, None)
        return self._estimate
