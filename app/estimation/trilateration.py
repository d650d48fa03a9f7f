"""Range-based position solvers on batches of reports.

Every function takes the anchors of one site, ``anchor_positions_m`` of shape (m, 3), and a
batch of reports, ``ranges_m`` of shape (n, m) with NaN where an anchor was not measured.
The one-report call is the batch of one. Nothing here loops over reports in Python: reports
with different NaN masks are solved together through masked (weighted) normal equations.

Frame: a site's local frame in metres, x east, y north, z up from the floor.

References
----------
seed 000 (FAUL): eq. 2 (range-form least squares), eq. 2' (weighted form).
seed 003: eqs. 5-11 (linearised least squares, LLSE), eq. 18 (weighted centroid, WCE).
METHODS.md "Physical limit": the CRLB / GDOP of a 2D fix.
Ghilani, "Adjustment Computations" (6th ed., Wiley 2017): the a-posteriori reference
variance ``S0^2 = v^T W v / (n - u)`` and error ellipses from it through the F
distribution (the "Error Ellipse" chapter); see ``variance_factor``.
Tag height (issue 10 item 4): a Gaussian prior on z as one more observation (MAP; Van Trees,
"Detection, Estimation and Modulation Theory" I, 1968, the Bayesian bound of eq. 2.264 in
``crlb_rmse_unknown_height``), the xy marginal of a 3D fix as the fixed-height covariance
plus ``v v^T var(z)`` (the Schur complement, ``solve_ranges``), and a fixed height's error
propagated to second order (``_height_error_covariance``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

import numpy as np

from app.estimation.contract import STATUS, Estimate, RangeBatch, SolveStatus, Survey
from app.estimation.checks import as_anchors as _as_anchors
from app.estimation.checks import as_per_report as _as_per_report
from app.estimation.checks import as_ranges as _as_ranges
from app.estimation.checks import check_positive as _check_positive

__all__ = [
    "LinearLeastSquares",
    "RangeLeastSquares",
    "WeightedCentroid",
    "SolveStatus",
    "RangeSolution",
    "llse",
    "solve_ranges",
    "crlb_rmse_2d",
    "crlb_rmse_unknown_height",
    "variance_factor",
    "vertical_sigma_m",
    "weighted_centroid",
]

# Above this normal-matrix condition number a fix is called degenerate.
_MAX_CONDITION = 1e10
# Anchors whose spread across their principal line (plane in 3D) is below this fraction of
# the spread along it are collinear (coplanar): the fix has a mirror ambiguity.
_MIN_SPREAD_RATIO = 1e-3
# "auto" solves in 3D only when the used anchors span more than this height.
_MIN_Z_SPREAD_3D_M = 1.0
# Used anchors whose heights differ by less than this lie in one horizontal plane: a 3D fix
# and its reflection across that plane fit alike, and the fix is kept on the side of the
# tag's prior height.
_PLANE_Z_SPREAD_M = 1e-3
_MIN_DISTANCE_M = 1e-12


@dataclass(frozen=True)
class RangeSolution:
    """Batch of range fixes.

    Attributes
    ----------
    position_m : (n, 3) float
        Estimated positions. NaN rows where the status is TOO_FEW_RANGES or
        DEGENERATE_GEOMETRY; NOT_CONVERGED rows keep the last iterate.
    covariance_m2 : (n, 3, 3) float
        Position covariance ``variance_factor * sigma^2 (J^T W J)^-1`` (sigma the assumed
        unit-weight ``range_sigma_m``; J^T W J with the height prior's weight on zz for a
        MAP 3D fix); the z row and column are 0 when z was fixed (2D solve), and a 2D fix at
        a height with ``tag_height_sigma_m`` > 0 adds that height's error to the xy block
        (``_height_error_covariance``). NaN where the status is not OK or NOT_CONVERGED.
    status : (n,) int8
        ``SolveStatus`` values.
    residual_rms_m : (n,) float
        RMS of the range residuals ``||a_i - p|| - d_i`` over the used ranges.
    gdop : (n,) float
        Horizontal dilution of precision from the unit vectors anchor -> tag at the fix,
        ``sqrt(tr_xy((U^T U)^-1))``.
    n_ranges : (n,) int
        Number of ranges used (finite and with a positive weight).
    n_iterations : (n,) int
        Gauss-Newton / Levenberg-Marquardt iterations taken.
    dimension : (n,) int8
        2 (z fixed to the tag height) or 3.
    variance_factor : (n,) float >= 1
        The a-posteriori scale of the covariance (see ``variance_factor``); 1 where the
        residuals are consistent with ``range_sigma_m`` or the covariance is the prior's
        (``covariance="prior"``); NaN where the covariance is NaN.
    z_sigma_m : (n,) float
        1-sigma of z: ``sqrt(cov_zz)`` of a 3D fix; the given ``tag_height_sigma_m`` of a 2D
        fix (z is then that height); NaN where no height sigma was given or the fix failed.
    """

    position_m: np.ndarray
    covariance_m2: np.ndarray
    status: np.ndarray
    residual_rms_m: np.ndarray
    gdop: np.ndarray
    n_ranges: np.ndarray
    n_iterations: np.ndarray
    dimension: np.ndarray
    variance_factor: np.ndarray
    z_sigma_m: np.ndarray

    @property
    def accuracy_m(self) -> np.ndarray:
        """(n,) 1-sigma horizontal radius (DRMS) ``sqrt(cov_xx + cov_yy)``; NaN unless OK."""
        drms = np.sqrt(self.covariance_m2[:, 0, 0] + self.covariance_m2[:, 1, 1])
        return np.where(self.status == STATUS.OK, drms, np.nan)

    @property
    def ok(self) -> np.ndarray:
        """(n,) bool, status == OK."""
        return self.status == STATUS.OK

    def take(self, rows) -> RangeSolution:
        """The rows ``rows`` (indices or a boolean mask)."""
        return RangeSolution(**{f.name: getattr(self, f.name)[rows] for f in fields(self)})

    def where(self, rows, other: RangeSolution) -> RangeSolution:
        """This solution with ``rows`` (indices or a mask) replaced by ``other``'s rows
        (``other`` has exactly those rows)."""
        def put(name):
            out = getattr(self, name).copy()
            out[rows] = getattr(other, name)
            return out

        return RangeSolution(**{f.name: put(f.name) for f in fields(self)})


# --------------------------------------------------------------------------- validation


def _as_weights(weights, shape: tuple[int, int]) -> np.ndarray:
    if weights is None:
        return np.ones(shape)
    w = np.asarray(weights, dtype=float)
    if w.ndim == 1 and shape[0] == 1:
        w = w[None, :]
    if w.shape != shape:
        raise ValueError(f"Expected weights of shape {shape}, got {w.shape}")
    if (w < 0).any() or np.isinf(w).any():
        raise ValueError("Expected finite non-negative weights, got a negative or inf value")
    return np.nan_to_num(w, nan=0.0)


# --------------------------------------------------------------------------- small algebra
# The solvers keep vectors and symmetric matrices as tuples of (n,) arrays ("structure of
# arrays"): for 2x2 and 3x3 systems closed forms over whole columns beat batched LAPACK.


def _eig2(a: np.ndarray, b: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (min, max) of the symmetric 2x2 matrices [[a, b], [b, d]]."""
    half_tr = 0.5 * (a + d)
    root = np.sqrt(np.maximum(0.25 * (a - d) ** 2 + b * b, 0.0))
    return half_tr - root, half_tr + root


def _cond2(a: np.ndarray, b: np.ndarray, d: np.ndarray) -> np.ndarray:
    lo, hi = _eig2(a, b, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(lo > 0, hi / lo, np.inf)


def _cond3(S: tuple[np.ndarray, ...]) -> np.ndarray:
    """Condition numbers of symmetric 3x3 matrices given as (xx, xy, xz, yy, yz, zz)."""
    eig = np.linalg.eigvalsh(_stack_sym3(S))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(eig[:, 0] > 0, eig[:, -1] / eig[:, 0], np.inf)


def _stack_sym3(S: tuple[np.ndarray, ...]) -> np.ndarray:
    xx, xy, xz, yy, yz, zz = S
    return np.stack(
        [np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1), np.stack([xz, yz, zz], -1)],
        axis=-2,
    )


def _inv_sym3(S: tuple[np.ndarray, ...]) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """Inverse of symmetric 3x3 matrices by the adjugate; returns (inverse, determinant)."""
    a, b, c, d, e, f = S
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    c11 = a * f - c * c
    c12 = b * c - a * e
    c22 = a * d - b * b
    det = a * c00 + b * c01 + c * c02
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = 1.0 / det
        return (c00 * inv, c01 * inv, c02 * inv, c11 * inv, c12 * inv, c22 * inv), det


def _solve_sym3(S, g) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    (i00, i01, i02, i11, i12, i22), _ = _inv_sym3(S)
    gx, gy, gz = g
    with np.errstate(invalid="ignore", over="ignore"):
        return (
            i00 * gx + i01 * gy + i02 * gz,
            i01 * gx + i11 * gy + i12 * gz,
            i02 * gx + i12 * gy + i22 * gz,
        )


_add_reduce = np.add.reduce


def _sum0(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sum over anchors (axis 0) of a * b, (m, n) -> (n,), without the product temporary.

    The same products added in the same order as ``np.sum(a * b, axis=0)`` for
    C-contiguous arrays of two or more columns; one column takes ``np.sum`` itself (einsum
    then adds the products in another order).
    """
    if a.shape[1] == 1:
        return _add_reduce(a * b, axis=0)  # np.sum's own reduction, without its Python wrapper
    return np.einsum("ij,ij->j", a, b)


# --------------------------------------------------------------------------- geometry helpers


def _spread_ratio(points: np.ndarray, used: np.ndarray) -> np.ndarray:
    """sqrt(lambda_min / lambda_max) of the scatter of the used points, per report.

    points : (m, k) with k = 2 or 3, used : (n, m) bool -> (n,) float; near 0 for collinear
    (k = 2) or coplanar (k = 3) points.
    """
    if used.shape[0] > 1 and (used == used[0]).all():  # one mask for all: solve it once
        return np.repeat(_spread_ratio(points, used[:1]), used.shape[0])
    pts = points - points.mean(axis=0)
    w = used.astype(float)
    count = np.maximum(w.sum(axis=1), 1.0)
    mean = (w @ pts) / count[:, None]
    k = pts.shape[1]

    def moment(i, j):
        return w @ (pts[:, i] * pts[:, j]) - count * mean[:, i] * mean[:, j]

    if k == 2:
        lo, hi = _eig2(moment(0, 0), moment(0, 1), moment(1, 1))
    else:
        S = (moment(0, 0), moment(0, 1), moment(0, 2), moment(1, 1), moment(1, 2), moment(2, 2))
        eig = np.linalg.eigvalsh(_stack_sym3(S))
        lo, hi = eig[:, 0], eig[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.sqrt(np.clip(lo, 0, None) / hi)
    return np.nan_to_num(ratio, nan=0.0)


def _choose_dimension(anchors: np.ndarray, used: np.ndarray, dimension: str) -> np.ndarray:
    """(n,) bool, True where the report is solved in 3D."""
    n = used.shape[0]
    if dimension == "2d":
        return np.zeros(n, dtype=bool)
    if dimension == "3d":
        return np.ones(n, dtype=bool)
    z = anchors[None, :, 2]
    spread = np.max(np.where(used, z, -np.inf), axis=1) - np.min(np.where(used, z, np.inf), axis=1)
    return (spread > _MIN_Z_SPREAD_3D_M) & (used.sum(axis=1) >= 4)


def _geometry_status(anchors: np.ndarray, used: np.ndarray, three_d: np.ndarray) -> np.ndarray:
    """(n,) int8 status from range counts and anchor collinearity (before any solve)."""
    n_used = used.sum(axis=1)
    status = np.zeros(used.shape[0], dtype=np.int8)
    status[n_used < np.where(three_d, 4, 3)] = STATUS.TOO_FEW_RANGES
    check = status == STATUS.OK
    degenerate = np.zeros_like(check)
    two = check & ~three_d
    if two.any():
        degenerate[two] = _spread_ratio(anchors[:, :2], used[two]) < _MIN_SPREAD_RATIO
    three = check & three_d
    if three.any():
        degenerate[three] = _spread_ratio(anchors, used[three]) < _MIN_SPREAD_RATIO
    status[degenerate] = STATUS.DEGENERATE_GEOMETRY
    return status


def _horizontal_ranges(
    anchors: np.ndarray, ranges: np.ndarray, tag_height_m: np.ndarray
) -> np.ndarray:
    """Horizontal distances sqrt(d^2 - dz^2), clipped at 0 (METHODS.md, seed 000)."""
    dz = anchors[None, :, 2] - tag_height_m[:, None]
    return np.sqrt(np.clip(ranges**2 - dz**2, 0.0, None))


# --------------------------------------------------------------------------- LLSE


def _llse_solve(
    coords: np.ndarray, dist: np.ndarray, ranges: np.ndarray, used: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Masked LLSE in k = 2 or 3 dimensions (seed 003 eqs. 5-11), batched.

    coords : (m, k) anchor coordinates; dist : (n, m) distances in that space (horizontal
    in 2D); ranges : (n, m) the measured ranges (their noise sets the weights);
    used : (n, m) bool. Returns position (n, k) and the condition number (n,).

    The reference anchor N of eq. 5 is each report's nearest used anchor; every other used
    anchor i gives the row ``2 (c_N - c_i) . p = d_i^2 - d_N^2 + |c_N|^2 - |c_i|^2``.
    Eq. 11 is solved as generalised least squares: to first order the right-hand sides
    carry the noise ``2 d_i e_i - 2 d_N e_N``, covariance ``C ~ diag(d_i^2) + d_N^2 1 1^T``,
    whose inverse is applied in closed form (Sherman-Morrison). Without it the shared
    reference noise and the far anchors' noisy squared ranges leave LLSE 5-15 % above the
    CRLB; with it LLSE is within a few per cent of it.
    """
    n, m = dist.shape
    k = coords.shape[1]
    cols = np.arange(n)
    origin = coords.mean(axis=0)
    c = coords - origin  # centring keeps the squared norms small (less cancellation)
    # (m, n) layout: sums over anchors add contiguous rows (see _Evaluation).
    usedT = np.ascontiguousarray(used.T)
    h = np.where(usedT, dist.T, 0.0)
    rng = np.where(usedT, np.maximum(ranges.T, 1e-3), 1.0)
    # argmin over the anchors (the first of equal minima), a row at a time: faster than
    # np.argmin along the short axis 0.
    hu = np.where(usedT, h, np.inf)
    ref = np.zeros(n, dtype=np.intp)
    best = hu[0].copy()
    for i in range(1, m):
        closer = hu[i] < best
        ref[closer] = i
        np.minimum(best, hu[i], out=best)
    c_ref = c[ref]  # (n, k)
    h_ref = h[ref, cols]
    r_ref = rng[ref, cols]
    rows = [2.0 * (c_ref[None, :, i] - c[:, i : i + 1]) for i in range(k)]  # k x (m, n)
    rhs = h * h - h_ref[None, :] ** 2 + np.sum(c_ref**2, axis=1)[None, :] - np.sum(c**2, axis=1)[:, None]
    w = np.where(usedT, 1.0 / (rng * rng), 0.0)  # diag(C)^-1
    w[ref, cols] = 0.0
    shrink = r_ref**2 / (1.0 + r_ref**2 * w.sum(axis=0))  # Sherman-Morrison factor
    wr = [w * row for row in rows]
    sum_a = [x.sum(axis=0) for x in wr]
    sum_b = _sum0(w, rhs)

    def M(i, j):
        return _sum0(wr[i], rows[j]) - shrink * sum_a[i] * sum_a[j]

    v = [_sum0(wr[i], rhs) - shrink * sum_a[i] * sum_b for i in range(k)]
    if k == 2:
        a, b, d = M(0, 0), M(0, 1), M(1, 1)
        cond = _cond2(a, b, d)
        with np.errstate(divide="ignore", invalid="ignore"):
            det = a * d - b * b
            p = np.column_stack([(d * v[0] - b * v[1]) / det, (a * v[1] - b * v[0]) / det])
    else:
        S = (M(0, 0), M(0, 1), M(0, 2), M(1, 1), M(1, 2), M(2, 2))
        cond = _cond3(S)
        p = np.column_stack(_solve_sym3(S, v))
    p[~(cond < _MAX_CONDITION)] = np.nan
    return p + origin, cond


def _select(mask: np.ndarray):
    """Index for the rows of ``mask``: a slice (views, no copies) when it holds every row."""
    return slice(None) if mask.all() else mask


def _llse_masked(
    anchors: np.ndarray,
    ranges: np.ndarray,
    used: np.ndarray,
    tag_height: np.ndarray | None,
    three_d: np.ndarray,
    status: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """LLSE of a batch; ``status`` is the geometry status when already known."""
    n = ranges.shape[0]
    status = _geometry_status(anchors, used, three_d) if status is None else status.copy()
    position = np.full((n, 3), np.nan)
    todo = status == STATUS.OK
    two = todo & ~three_d
    if two.any():
        sel = _select(two)
        if tag_height is None:
            # Without a known height: differencing cancels the common z term of coplanar
            # anchors, so the xy solve on raw ranges is exact there; z is unobservable (NaN).
            h = ranges[sel]
            z = np.full(two.sum(), np.nan)
        else:
            h = _horizontal_ranges(anchors, ranges[sel], tag_height[sel])
            z = tag_height[sel]
        xy, cond = _llse_solve(anchors[:, :2], h, ranges[sel], used[sel])
        position[sel] = np.column_stack([xy, z])
        status[np.flatnonzero(two)[~(cond < _MAX_CONDITION)]] = STATUS.DEGENERATE_GEOMETRY
    three = todo & three_d
    if three.any():
        sel = _select(three)
        xyz, cond = _llse_solve(anchors, ranges[sel], ranges[sel], used[sel])
        position[sel] = xyz
        status[np.flatnonzero(three)[~(cond < _MAX_CONDITION)]] = STATUS.DEGENERATE_GEOMETRY
    position[status != STATUS.OK] = np.nan
    return position, status


def llse(
    anchor_positions_m: np.ndarray,
    ranges_m: np.ndarray,
    *,
    tag_height_m: float | np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Linearised least squares (LLSE; seed 003 eqs. 5-11), batched over reports.

    Subtracts the nearest anchor's circle (sphere) equation from the others and solves the
    linear system ``A p = b`` (eq. 6) by generalised least squares (eq. 11 with the
    first-order covariance of ``b``; see ``_llse_solve``).

    Parameters
    ----------
    anchor_positions_m : (m, 3) float
    ranges_m : (n, m) float, NaN where not measured.
    tag_height_m : float, (n,) float or None
        Known tag height: a 2D solve on horizontal distances ``sqrt(d^2 - dz^2)`` (clipped
        at 0) with z fixed to it. None: 3D where the used anchors span more than 1 m in
        height and there are >= 4 ranges; otherwise a 2D solve on the raw ranges (exact for
        coplanar anchors) with z = NaN, since z is then unobservable.

    Returns
    -------
    position_m : (n, 3) float, NaN rows where the status is not OK.
    status : (n,) int8 ``SolveStatus`` (OK, TOO_FEW_RANGES or DEGENERATE_GEOMETRY).
    """
    anchors = _as_anchors(anchor_positions_m)
    ranges = _as_ranges(ranges_m, anchors.shape[0])
    n = ranges.shape[0]
    used = np.isfinite(ranges)
    if tag_height_m is None:
        three_d = _choose_dimension(anchors, used, "auto")
        height = None
    else:
        three_d = np.zeros(n, dtype=bool)
        height = _as_per_report(tag_height_m, n, "tag_height_m")
    return _llse_masked(anchors, ranges, used, height, three_d)


# --------------------------------------------------------------------------- robust losses


def _loss_rho(z: np.ndarray, loss: str) -> tuple[np.ndarray, np.ndarray]:
    """rho(z) and rho'(z) for z = (r / c)^2, scipy.optimize.least_squares conventions."""
    if loss == "linear":
        return z, np.ones_like(z)
    if loss == "huber":
        big = z > 1.0
        sz = np.sqrt(z)
        return np.where(big, 2.0 * sz - 1.0, z), np.where(big, 1.0 / np.maximum(sz, 1.0), 1.0)
    t = np.sqrt(1.0 + z)  # soft_l1
    return 2.0 * (t - 1.0), 1.0 / t


# --------------------------------------------------------------------------- Gauss-Newton / LM

# Reports are solved in chunks of this many rows: the (m, chunk) work arrays then stay in
# the L2 cache, which is worth more than the per-chunk Python overhead. Every quantity is
# per report, so the chunking changes no result.
_CHUNK_ROWS = 4096
# Rows that converged are frozen (a zero step leaves their iterate and evaluation exactly
# as they were) while most rows still iterate; once fewer than this fraction of the rows
# in the work arrays are active, the arrays are compacted to the active rows.
_COMPACT_BELOW = 0.5


class _Evaluation:
    """Residuals r = ||p - a|| - d (seed 000 eq. 2), unit vectors and IRLS terms at a batch
    of points.

    Arrays are (m, n), anchors first: sums over anchors then add contiguous rows, which is
    several times faster than reducing a short last axis. ``uz`` is None in 2D (the z
    column of J is 0 there). ``rw`` are the IRLS weights ``w rho'`` (None for the linear
    loss, where they are the weights themselves), ``rr = rw r`` and ``cost`` the per-report
    cost ``sum(w rho(r^2))``.
    """

    __slots__ = ("r", "ux", "uy", "uz", "rw", "rr", "cost")

    def __init__(self, anc, px, py, pz, d, dz2, w, loss, scale):
        dx = px[None, :] - anc[0]
        dy = py[None, :] - anc[1]
        dist = dx * dx
        dist += dy * dy
        if dz2 is None:  # 3D: z moves
            dz = pz[None, :] - anc[2]
            dist += dz * dz
        else:  # 2D: z is fixed, dz^2 is computed once
            dz = None
            dist += dz2
        np.sqrt(dist, out=dist)
        inv = np.maximum(dist, _MIN_DISTANCE_M)
        np.divide(1.0, inv, out=inv)
        dist -= d  # unused ranges carry d = 0 and weight 0
        self.r = r = dist
        dx *= inv
        dy *= inv
        self.ux, self.uy = dx, dy
        if dz is None:
            self.uz = None
        else:
            dz *= inv
            self.uz = dz
        if loss == "linear":
            self.rw = None
            self.rr = rr = w * r
            self.cost = _sum0(rr, r)
        else:
            rho, drho = _loss_rho((r / scale) ** 2, loss)
            self.cost = _sum0(w, rho) * scale**2
            self.rw = rw = w * drho
            self.rr = rw * r

    def arrays(self) -> tuple[str, ...]:
        """Names of the (m, n) arrays held."""
        return tuple(k for k in ("r", "ux", "uy", "uz", "rw", "rr") if getattr(self, k) is not None)

    def take(self, keep: np.ndarray) -> "_Evaluation":
        """A new evaluation of only the columns (reports) ``keep``."""
        ev = _Evaluation.__new__(_Evaluation)
        ev.uz = ev.rw = None
        for k in self.arrays():
            setattr(ev, k, np.take(getattr(self, k), keep, axis=1))
        ev.cost = self.cost[keep]
        return ev


def _gram(ev: _Evaluation, rw: np.ndarray) -> tuple[np.ndarray, ...]:
    """J^T W J as (xx, xy, xz, yy, yz, zz); the z terms are None in 2D."""
    wx, wy = rw * ev.ux, rw * ev.uy
    xx, xy, yy = _sum0(wx, ev.ux), _sum0(wx, ev.uy), _sum0(wy, ev.uy)
    if ev.uz is None:
        return xx, xy, None, yy, None, None
    wz = rw * ev.uz
    return xx, xy, _sum0(wx, ev.uz), yy, _sum0(wy, ev.uz), _sum0(wz, ev.uz)


def _lm_step(ev: _Evaluation, w: np.ndarray, lam: np.ndarray, prior_z=None):
    """Damped Gauss-Newton step (sx, sy, sz); sz is None in 2D. Non-finite steps are 0.

    ``prior_z``: (w_z, z - z_0) of a height prior in 3D (a pseudo-observation of z)."""
    rw = w if ev.rw is None else ev.rw
    xx, xy, xz, yy, yz, zz = _gram(ev, rw)
    gx, gy = _sum0(ev.rr, ev.ux), _sum0(ev.rr, ev.uy)
    # Marquardt damping scaled by the diagonal; a 1 on the z diagonal of 2D rows, whose
    # z column is 0, makes their z step exactly 0.
    damp = 1.0 + lam
    tiny = 1e-12 * lam
    a, d = xx * damp + tiny, yy * damp + tiny
    if zz is None:
        # The 3x3 adjugate solve of [[a, b, 0], [b, d, 0], [0, 0, f]] with its zero terms
        # dropped (the same floating-point operations otherwise); f = tiny + 1.
        f = tiny + 1.0
        c00, c01, c11 = d * f, -(xy * f), a * f
        det = a * c00 + xy * c01
        inv = 1.0 / det
        sx = (c00 * inv) * gx + (c01 * inv) * gy
        sy = (c01 * inv) * gx + (c11 * inv) * gy
        bad = ~np.isfinite(inv)
        for s in (sx, sy):
            s[bad | ~np.isfinite(s)] = 0.0
            np.negative(s, out=s)
        return sx, sy, None
    gz = _sum0(ev.rr, ev.uz)
    if prior_z is not None:
        wz, rz = prior_z
        zz = zz + wz
        gz = gz + wz * rz
    g = (gx, gy, gz)
    steps = _solve_sym3((a, xy, xz, d, yz, zz * damp + tiny), g)
    for s in steps:
        s[~np.isfinite(s)] = 0.0
        np.negative(s, out=s)
    return steps


def _lm_chunk(anc, p, d, w, two_d, loss, scale, max_iterations, tol, prior=None):
    """Levenberg-Marquardt on one chunk of reports (all 2D or all 3D).

    p : (c, 3) starting points; d, w : (m, c). ``prior`` (3D only): (z_0, w_z), (c,) each,
    a pseudo-observation ``z = z_0`` of weight ``w_z`` added to each cost (MAP with a
    Gaussian height prior). Returns (qx, qy, qz), the evaluation at them (all c columns),
    the iterations taken and whether each row converged.
    """
    c = d.shape[1]
    qx, qy, qz = p[:, 0].copy(), p[:, 1].copy(), p[:, 2].copy()
    dz2 = None
    if two_d:
        dz = qz[None, :] - anc[2]
        dz2 = dz * dz
    n_iter = np.zeros(c, dtype=np.int64)
    converged = np.zeros(c, dtype=bool)
    z0 = wz = None
    if prior is not None and not two_d:
        z0, wz = prior
    ev = _Evaluation(anc, qx, qy, qz, d, dz2, w, loss, scale)
    if wz is not None:
        ev.cost = ev.cost + wz * (qz - z0) ** 2
    lam = np.full(c, 1e-3)
    sub = None  # chunk columns of the work arrays once compacted (None: all, in order)
    active = np.ones(c, dtype=bool)
    n_active = c
    out_ev, out_q = None, None
    for _ in range(int(max_iterations)):
        if n_active == 0:
            break
        sx, sy, sz = _lm_step(ev, w, lam, None if wz is None else (wz, qz - z0))
        if n_active < active.size:  # frozen rows: a zero step
            frozen = ~active
            sx[frozen] = 0.0
            sy[frozen] = 0.0
            if sz is not None:
                sz[frozen] = 0.0
        tx, ty = qx + sx, qy + sy
        tz = qz if sz is None else qz + sz
        ev_new = _Evaluation(anc, tx, ty, tz, d, dz2, w, loss, scale)
        if wz is not None:
            ev_new.cost = ev_new.cost + wz * (tz - z0) ** 2
        accept = ev_new.cost <= ev.cost
        if not accept.all():
            reject = np.flatnonzero(~accept)
            for k in ev.arrays():
                getattr(ev_new, k)[:, reject] = getattr(ev, k)[:, reject]
            ev_new.cost[reject] = ev.cost[reject]
            tx[reject], ty[reject] = qx[reject], qy[reject]
            if sz is not None:
                tz[reject] = qz[reject]
        ev, qx, qy, qz = ev_new, tx, ty, tz
        lam = np.where(accept, np.maximum(lam * 0.1, 1e-12), lam * 10.0)
        step2 = sx * sx + sy * sy
        if sz is not None:
            step2 += sz * sz
        done = step2 < tol * tol
        done &= active
        if sub is None:
            n_iter += active
            converged |= done
        else:
            n_iter[sub] += active
            converged[sub[done]] = True
        active &= ~done
        n_active = int(np.count_nonzero(active))
        if 0 < n_active < _COMPACT_BELOW * active.size:
            out_ev, out_q = _store(ev, (qx, qy, qz), sub, out_ev, out_q)
            keep = np.flatnonzero(active)
            sub = keep if sub is None else sub[keep]
            qx, qy, qz, lam = qx[keep], qy[keep], qz[keep], lam[keep]
            w, d = np.take(w, keep, axis=1), np.take(d, keep, axis=1)
            if dz2 is not None:
                dz2 = np.take(dz2, keep, axis=1)
            if wz is not None:
                z0, wz = z0[keep], wz[keep]
            ev = ev.take(keep)
            active = np.ones(keep.size, dtype=bool)
    out_ev, out_q = _store(ev, (qx, qy, qz), sub, out_ev, out_q)
    return out_q, out_ev, n_iter, converged


def _store(ev, q, sub, out_ev, out_q):
    """Write the work arrays' rows to the chunk's output (taken as is before compaction)."""
    if sub is None:
        return ev, q
    for k in ev.arrays():
        getattr(out_ev, k)[:, sub] = getattr(ev, k)
    for o, v in zip(out_q, q):
        o[sub] = v
    return out_ev, out_q


# --------------------------------------------------------------------------- covariance scale


def variance_factor(
    weighted_ss_m2: np.ndarray,
    dof: np.ndarray,
    *,
    range_sigma_m: float,
) -> np.ndarray:
    """A-posteriori variance factor of a batch of fixes, calibrated for its own uncertainty.

    ``max(1, c(nu) S0^2 / sigma^2)`` where ``S0^2 = sum(w r^2) / nu`` is the a-posteriori
    variance of unit weight (Ghilani, "Adjustment Computations": the reference variance) on
    ``nu = n_ranges - n_unknowns`` degrees of freedom, sigma the assumed unit-weight range
    noise and ``c(nu) = nu / 2 (exp(2 / nu) - 1)`` the (1 - 1/e) quantile of F(2, nu).
    Equivalently ``max(1, sum(w r^2) (exp(2 / nu) - 1) / (2 sigma^2))``; 1 where nu <= 0.

    Why c(nu). With sigma known, the DRMS circle ``sigma sqrt(tr Q_xy)`` of a Gaussian fix
    holds 1 - 1/e = 63.2 % of the errors when Q_xy is isotropic (up to 68.3 % as it
    flattens to a line). With sigma replaced by S0 from nu degrees of freedom the error is
    Student-t: ``e^T Q_xy^-1 e / (2 S0^2) ~ F(2, nu)`` (Koch, "Parameter Estimation and
    Hypothesis Testing in Linear Models", 1999, confidence regions; Ghilani, "Error
    Ellipse": ellipses from the a-posteriori S0 use 2 F(2, nu) where the a-priori sigma uses
    chi^2(2)). The plain S0 circle would hold only ``1 - (1 + 2/nu)^(-nu/2)``: 42 % at nu = 1,
    50 % at 2, 58 % at 6. c(nu) (3.19, 1.72, 1.42, 1.19 at nu = 1, 2, 3, 6; -> 1 + 1/nu)
    restores 63.2 % at every nu; F(2, nu)'s CDF ``1 - (1 + 2x/nu)^(-nu/2)`` gives it in
    closed form. The horizontal marginal of a 3D fix is F(2, nu) too (nu = n - 3).

    Why the floor at 1 (the assumed sigma is a lower bound, never scaled down): residuals
    see only the part of the range errors orthogonal to the columns of J; the rest moves
    the position and leaves no residual. At 1-2 degrees of freedom (3-4 ranges in 2D) a
    biased (NLOS) set of ranges can fit itself closely, and one small chi^2(1) draw would
    otherwise shrink the covariance arbitrarily. The price: with the right sigma the factor
    is a little above 1 (median 1.06 for 8 ranges in 2D, 1.4 for 3) and the DRMS circle
    holds 71 % (8 ranges) to 80 % (3) rather than 63-68 %; with noise above sigma it holds
    about 63 % at any nu (``bench/coverage.py``).
    Shrinking S0^2 towards sigma^2 (a conjugate prior counting sigma as nu0 pseudo-
    observations) was rejected: at nu = 1 one pseudo-observation halves the inflation a
    10x noise needs (coverage 40 % instead of 62 %), and residuals already err low.

    Parameters
    ----------
    weighted_ss_m2 : (n,) float, ``sum_i w_i r_i^2`` over the used ranges (m^2); NaN passes.
    dof : (n,) int, ``n_ranges - n_unknowns`` (2 in 2D, 3 in 3D).
    range_sigma_m : float > 0, the assumed range noise of weight 1.

    Returns
    -------
    factor : (n,) float >= 1, NaN where ``weighted_ss_m2`` is NaN.
    """
    sigma = _check_positive(range_sigma_m, "range_sigma_m")
    ss = np.asarray(weighted_ss_m2, dtype=float)
    nu = np.asarray(dof, dtype=float)
    if ss.shape != nu.shape:
        raise ValueError(
            f"Expected weighted_ss_m2 and dof of the same shape, got {ss.shape} and {nu.shape}"
        )
    if (ss < 0).any():
        raise ValueError(f"Expected weighted_ss_m2 >= 0, got minimum {np.nanmin(ss)}")
    redundant = nu > 0
    with np.errstate(over="ignore"):
        c_over_nu = 0.5 * np.expm1(2.0 / np.where(redundant, nu, 1.0))
    factor = np.where(redundant, np.maximum(1.0, ss * c_over_nu / sigma**2), 1.0)
    return np.where(np.isnan(ss), np.nan, factor)


def solve_ranges(
    anchor_positions_m: np.ndarray,
    ranges_m: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    tag_height_m: float | np.ndarray = 1.0,
    tag_height_sigma_m: float | np.ndarray | None = None,
    dimension: Literal["auto", "2d", "3d"] = "auto",
    range_sigma_m: float = 0.05,
    loss: Literal["linear", "huber", "soft_l1"] = "linear",
    loss_scale_m: float = 0.1,
    initial_position_m: np.ndarray | None = None,
    max_iterations: int = 25,
    tolerance_m: float = 1e-6,
    covariance: Literal["posterior", "prior"] = "posterior",
) -> RangeSolution:
    """Nonlinear least-squares trilateration of a batch of reports (seed 000 eqs. 2, 2').

    Minimises ``sum_i w_i rho((||a_i - p|| - d_i)^2)`` per report with one vectorised
    Levenberg-Marquardt iteration for the whole batch (normal equations in closed form,
    per-report damping and convergence). Robust losses enter as IRLS weights ``rho'``.

    Parameters
    ----------
    anchor_positions_m : (m, 3) float
    ranges_m : (n, m) float, NaN where not measured.
    weights : (n, m) float >= 0 or None
        Per-range weights (FAUL eq. 2': 3 for a measured, 1 for a virtual distance). A zero
        weight means the range is not used. A weight w means a range standard deviation of
        ``range_sigma_m / sqrt(w)``.
    tag_height_m : float or (n,) float
        z of the tag in 2D mode (the residual still uses the 3D distance); with
        ``tag_height_sigma_m``, the prior height.
    tag_height_sigma_m : float, (n,) float >= 0 or None
        1-sigma of ``tag_height_m`` (0: the height is known). Given, "auto" decides per
        report whether the ranges observe z better than the prior does, and a 2D fix carries
        the height's uncertainty (see ``_height_error_covariance``); None: the rule below.
    dimension : "auto", "2d" or "3d"
        "auto" without ``tag_height_sigma_m``: 3D only where the used anchors span more than
        1 m in height and there are >= 4 ranges; otherwise 2D with z fixed.
        "auto" with ``tag_height_sigma_m``: every report is solved in 2D at its prior height
        first; where it has >= 4 ranges and the vertical sigma a 3D fix would have there
        (``range_sigma_m * VDOP``, from the 3D Jacobian) is below the prior's, it is solved
        in 3D from that fix, and the 3D fix stands where its own posterior sigma of z is
        still below the prior's. To first order this minimises the horizontal error too: the
        xy marginal of a 3D fix is the fixed-height covariance plus ``v v^T var(z)``
        (``v = dp/dz``, the Schur complement), the 2D fix's the same with the prior's
        ``var(z)``. This holds for anchors all at one height as well, where z is observed
        through the tag's offset from the anchors' plane (``dz / d`` per range) and the 3D
        fix is kept on the prior's side of that plane.
    range_sigma_m : float > 0
        Standard deviation of a unit-weight range; the floor of the covariance scale.
    loss : "linear", "huber" or "soft_l1"
    loss_scale_m : float > 0, the robust loss's soft margin (scipy's ``f_scale``).
    initial_position_m : (n, 3) float or None
        Starting points; None (or NaN rows) starts from LLSE.
    max_iterations : int >= 1
    tolerance_m : float > 0, step length that ends the iteration.
    covariance : "posterior" or "prior"
        "posterior": ``variance_factor * range_sigma_m^2 (J^T W J)^-1``, the a-posteriori
        factor from the residuals (>= 1; calibrated so the DRMS circle holds ~63 % of the
        errors when the ranges are noisier than assumed). "prior":
        ``range_sigma_m^2 (J^T W J)^-1`` (the CRLB at the fix). Positions do not depend on it.

    Returns
    -------
    RangeSolution
        Statuses: TOO_FEW_RANGES (< 3 ranges in 2D, < 4 in 3D); DEGENERATE_GEOMETRY
        (anchors collinear in xy (2D) or coplanar (3D), or cond(J^T W J) > 1e10);
        NOT_CONVERGED (the last iterate is returned). W are the weights (IRLS weights
        ``w rho'`` for a robust loss, which also weight the residual sum of squares).
    """
    anchors = _as_anchors(anchor_positions_m)
    ranges = _as_ranges(ranges_m, anchors.shape[0])
    n, m = ranges.shape
    w = _as_weights(weights, (n, m))
    height = _as_per_report(tag_height_m, n, "tag_height_m")
    if dimension not in ("auto", "2d", "3d"):
        raise ValueError(f"Expected dimension in ('auto', '2d', '3d'), got {dimension!r}")
    if loss not in ("linear", "huber", "soft_l1"):
        raise ValueError(f"Expected loss in ('linear', 'huber', 'soft_l1'), got {loss!r}")
    sigma = _check_positive(range_sigma_m, "range_sigma_m")
    scale = _check_positive(loss_scale_m, "loss_scale_m")
    tol = _check_positive(tolerance_m, "tolerance_m")
    if int(max_iterations) < 1:
        raise ValueError(f"Expected max_iterations >= 1, got {max_iterations}")
    if covariance not in ("posterior", "prior"):
        raise ValueError(f"Expected covariance in ('posterior', 'prior'), got {covariance!r}")
    p0 = None
    if initial_position_m is not None:
        p0 = np.asarray(initial_position_m, dtype=float)
        if p0.ndim == 1 and n == 1:
            p0 = p0[None, :]
        if p0.shape != (n, 3):
            raise ValueError(f"Expected initial_position_m of shape ({n}, 3), got {p0.shape}")

    height_sigma = None
    if tag_height_sigma_m is not None:
        height_sigma = _as_per_report(tag_height_sigma_m, n, "tag_height_sigma_m")
        if not (np.isfinite(height_sigma) & (height_sigma >= 0)).all():
            raise ValueError(f"Expected finite tag_height_sigma_m >= 0, got minimum {np.min(height_sigma)}")

    used = np.isfinite(ranges) & (w > 0)
    w = used.astype(float) if weights is None else np.where(used, w, 0.0)
    d = np.where(used, ranges, 0.0)
    by_height = height_sigma is not None and dimension == "auto"
    three_d = _choose_dimension(anchors, used, "2d" if by_height else dimension)
    status = _geometry_status(anchors, used, three_d)
    n_ranges = used.sum(axis=1)
    solved = _solve_rows(anchors, ranges, used, w, d, height, p0, three_d, status, n_ranges,
                         loss, scale, sigma, max_iterations, tol, covariance == "posterior")
    if by_height:
        solved, three_d = _by_height(anchors, ranges, used, w, d, height, height_sigma, solved, three_d,
                                     n_ranges, loss, scale, sigma, max_iterations, tol, covariance == "posterior")
    position, cov, status_out, gdop, rms, n_iter, factor = solved
    fine = (status_out == STATUS.OK) | (status_out == STATUS.NOT_CONVERGED)
    z_sigma = np.where(three_d, np.sqrt(np.maximum(cov[:, 2, 2], 0.0)),
                       np.nan if height_sigma is None else height_sigma)
    z_sigma[~fine] = np.nan
    if height_sigma is not None:
        # A 2D fix at an uncertain height: the horizontal covariance carries that height's error.
        two = np.flatnonzero(fine & ~three_d & (height_sigma > 0))
        if two.size:
            cov[two, :2, :2] += _height_error_covariance(anchors, position[two], used[two], w[two],
                                                         height_sigma[two])

    return RangeSolution(
        position_m=position,
        covariance_m2=cov,
        status=status_out.astype(np.int8),
        residual_rms_m=rms,
        gdop=gdop,
        n_ranges=n_ranges.astype(np.int64),
        n_iterations=n_iter,
        dimension=np.where(three_d, 3, 2).astype(np.int8),
        variance_factor=factor,
        z_sigma_m=z_sigma,
    )


def _solve_rows(anchors, ranges, used, w, d, height, p0, three_d, status, n_ranges,
                loss, scale, sigma, max_iterations, tol, posterior, prior_w=None):
    """The OK rows of ``status`` solved in chunks, 2D and 3D apart; returns (position, cov,
    status, gdop, rms, n_iterations, variance_factor) for all rows. ``prior_w`` (n,) or
    None: 3D rows are MAP fixes with the pseudo-observation ``z = height`` of that weight."""
    n = ranges.shape[0]
    position = np.full((n, 3), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    gdop = np.full(n, np.nan)
    rms = np.full(n, np.nan)
    factor = np.full(n, np.nan)
    n_iter = np.zeros(n, dtype=np.int64)
    status_out = status.copy()
    anc = tuple(np.ascontiguousarray(anchors[:, i : i + 1]) for i in range(3))  # (m, 1)
    ok = status == STATUS.OK
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for three in (False, True):
            rows_all = np.flatnonzero(ok & (three_d == three))
            for start in range(0, rows_all.size, _CHUNK_ROWS):
                rows = rows_all[start : start + _CHUNK_ROWS]
                if rows.size == n:
                    rows = slice(None)  # the whole batch: views, not copies
                out = _solve_chunk(
                    anchors, anc, ranges[rows], used[rows], w[rows], d[rows], height[rows],
                    None if p0 is None else p0[rows], three, n_ranges[rows],
                    loss, scale, sigma, max_iterations, tol, posterior,
                    None if prior_w is None else prior_w[rows],
                )
                (position[rows], cov[rows], status_out[rows], gdop[rows], rms[rows],
                 n_iter[rows], factor[rows]) = out
    return position, cov, status_out, gdop, rms, n_iter, factor


def vertical_sigma_m(
    anchor_positions_m: np.ndarray,
    position_m: np.ndarray,
    used_mask: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    range_sigma_m: float,
) -> np.ndarray:
    """1-sigma of z a 3D fix at ``position_m`` would have: ``range_sigma_m * VDOP``.

    ``VDOP = sqrt(((J^T W J)^-1)_zz)`` with J the (n_used, 3) unit vectors anchor -> tag
    (the CRLB of z at that point, METHODS.md "Physical limit" in 3D). The z column of J is
    ``dz_i / d_i``: z is observed through the anchors' spread in height and the tag's
    offset from them, against the horizontal distances; anchors all at the tag's height
    leave it unobservable (inf).

    Parameters
    ----------
    anchor_positions_m : (m, 3) float
    position_m : (n, 3) float
    used_mask : (n, m) bool
    weights : (n, m) float or None (1 for every used range)
    range_sigma_m : float > 0

    Returns
    -------
    sigma_z_m : (n,) float, inf where J^T W J is singular.
    """
    anchors = _as_anchors(anchor_positions_m)
    sigma = _check_positive(range_sigma_m, "range_sigma_m")
    p = np.atleast_2d(np.asarray(position_m, dtype=float))
    used = np.asarray(used_mask, dtype=bool)
    w = used.astype(float) if weights is None else np.where(used, np.asarray(weights, dtype=float), 0.0)
    diff = p[:, None, :] - anchors[None, :, :]
    dist = np.maximum(np.linalg.norm(diff, axis=2), _MIN_DISTANCE_M)
    u = diff / dist[..., None]
    wu = w[..., None] * u
    S = tuple(np.einsum("nm,nm->n", wu[..., i], u[..., j]) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))
    (_, _, _, _, _, izz), det = _inv_sym3(S)
    # det / (trace/3)^3 = the eigenvalues' product over their mean cubed: small when singular.
    scale = ((S[0] + S[3] + S[5]) / 3.0) ** 3
    with np.errstate(invalid="ignore", divide="ignore"):
        out = sigma * np.sqrt(np.maximum(izz, 0.0))
        regular = det > scale / _MAX_CONDITION
    return np.where(np.isfinite(out) & regular, out, np.inf)


def _by_height(anchors, ranges, used, w, d, height, height_sigma, solved, three_d, n_ranges,
               loss, scale, sigma, max_iterations, tol, posterior):
    """"auto" with a height prior: 3D where it observes z better than the prior (see
    ``solve_ranges``); returns the updated solution arrays and dimensions."""
    from app.estimation.mirror import MAX_SPREAD_RATIO

    position, cov, status, gdop, rms, n_iter, factor = (a.copy() for a in solved)
    ok = (status == STATUS.OK) & (n_ranges >= 4) & (height_sigma > 0)
    rows = np.flatnonzero(ok)
    if not rows.size:
        return solved, three_d
    # Anchors nearly on one line in plan leave a 3D fix free to turn about that line (the
    # mirror of app.estimation.mirror, made continuous); the height prior alone would have
    # to hold it. They stay 2D, where the mirror check sees both branches.
    rows = rows[_spread_ratio(anchors[:, :2], used[rows]) >= MAX_SPREAD_RATIO]
    if not rows.size:
        return solved, three_d
    predicted = vertical_sigma_m(anchors, position[rows], used[rows], weights=w[rows], range_sigma_m=sigma)
    rows = rows[predicted < height_sigma[rows]]
    if not rows.size:
        return solved, three_d
    start = position[rows]
    out = _solve_rows(anchors, ranges[rows], used[rows], w[rows], d[rows], height[rows], start,
                      np.ones(rows.size, dtype=bool), np.zeros(rows.size, dtype=np.int8), n_ranges[rows],
                      loss, scale, sigma, max_iterations, tol, posterior,
                      prior_w=(sigma / height_sigma[rows]) ** 2)
    p3, c3, s3 = out[0], out[1], out[2]
    # Anchors in one horizontal plane: the fix and its reflection fit alike; keep the prior's side.
    zu = np.where(used[rows], anchors[None, :, 2], np.nan)
    z_lo, z_hi = np.nanmin(zu, axis=1), np.nanmax(zu, axis=1)
    plane = 0.5 * (z_lo + z_hi)
    flip = ((z_hi - z_lo) < _PLANE_Z_SPREAD_M) & (np.sign(p3[:, 2] - plane) != np.sign(height[rows] - plane))
    if flip.any():
        p3[flip, 2] = 2 * plane[flip] - p3[flip, 2]
        c3[flip, 0:2, 2] *= -1
        c3[flip, 2, 0:2] *= -1
    keep = (s3 == STATUS.OK) & (np.sqrt(np.maximum(c3[:, 2, 2], 0.0)) < height_sigma[rows])
    take = rows[keep]
    for full, part in zip((position, cov, status, gdop, rms, n_iter, factor), out):
        full[take] = part[keep]
    three_d = three_d.copy()
    three_d[take] = True
    return (position, cov, status, gdop, rms, n_iter, factor), three_d


def _height_error_covariance(anchors, position, used, w, height_sigma):
    """(k, 2, 2) horizontal covariance a 2D fix owes to its assumed height's error.

    A height error e (true z = assumed + e) lengthens range i by ``(dz_i e + e^2 / 2) / d_i``
    to second order (``dz_i`` = assumed z - anchor z, ``d_i`` the range at the fix), and the
    fix moves by ``K`` times that, ``K = (J^T W J)^-1 J^T W`` (J: the horizontal unit
    vectors). With ``E[e^2] = s^2``, ``E[e^3] = 0``, ``E[e^4] = 3 s^4`` (Gaussian) that is
    ``s^2 v1 v1^T + 3/4 s^4 v2 v2^T``, ``v1 = K (dz / d)``, ``v2 = K (1 / d)``: the
    geometry effect of the first order, and the ``e^2 / (2 h)`` of a tag near the anchors'
    height, where the first order vanishes.
    """
    diff = position[:, None, :] - anchors[None, :, :]
    dist = np.maximum(np.linalg.norm(diff, axis=2), _MIN_DISTANCE_M)
    ux, uy = diff[..., 0] / dist, diff[..., 1] / dist
    wu = np.where(used, w, 0.0)
    a, b, c = (wu * ux * ux).sum(1), (wu * ux * uy).sum(1), (wu * uy * uy).sum(1)
    det = a * c - b * b
    g = diff[..., 2] / dist
    q = 1.0 / dist
    out = np.zeros((position.shape[0], 2, 2))
    s2 = height_sigma**2
    with np.errstate(divide="ignore", invalid="ignore"):
        for vec, scale in ((g, s2), (q, 0.75 * s2 * s2)):
            fx, fy = (wu * ux * vec).sum(1), (wu * uy * vec).sum(1)
            vx, vy = (c * fx - b * fy) / det, (a * fy - b * fx) / det
            v = np.nan_to_num(np.column_stack([vx, vy]))
            out += scale[:, None, None] * v[:, :, None] * v[:, None, :]
    return out


def _solve_chunk(anchors, anc, ranges, used, w, d, height, p0, three, n_ranges,
                 loss, scale, sigma, max_iterations, tol, posterior, prior_w=None):
    """Start, iterate and finish one chunk of OK reports of one dimension; ``prior_w`` (c,)
    (3D only): the weight of the pseudo-observation ``z = height`` (see ``_lm_chunk``)."""
    c = ranges.shape[0]
    three_d = np.full(c, three)
    p = _starting_points(anchors, ranges, used, height, three_d, p0)
    wT, dT = np.ascontiguousarray(w.T), np.ascontiguousarray(d.T)  # (m, c), see _Evaluation
    prior = None if prior_w is None or not three else (np.asarray(height, dtype=float), prior_w)
    (px, py, pz), ev, n_iter, converged = _lm_chunk(
        anc, p, dT, wT, not three, loss, scale, max_iterations, tol, prior
    )
    return _finish(px, py, pz, ev, wT, three, converged, n_ranges, n_iter, sigma, posterior, prior)


def _starting_points(anchors, ranges, used, height, three_d, p0):
    """Given starting points, else LLSE, else the centroid of the used anchors; z fixed in 2D.

    All rows have the OK geometry status.
    """
    n = ranges.shape[0]
    if p0 is None:
        p = np.full((n, 3), np.nan)
        need = np.ones(n, dtype=bool)
    else:
        p = p0.copy()
        need = ~np.isfinite(p).all(axis=1)
    if need.all():
        p, _ = _llse_masked(anchors, ranges, used, height, three_d,
                            np.zeros(n, dtype=np.int8))
    elif need.any():
        p[need], _ = _llse_masked(anchors, ranges[need], used[need], height[need],
                                  three_d[need], np.zeros(int(need.sum()), dtype=np.int8))
    need = ~np.isfinite(p).all(axis=1)
    if need.any():
        u = used[need].astype(float)
        p[need] = (u @ anchors) / np.maximum(u.sum(axis=1), 1.0)[:, None]
    p[~three_d, 2] = height[~three_d]
    return p


def _finish(px, py, pz, ev, wT, three, converged, n_ranges, n_iter, sigma, posterior, prior=None):
    """Statuses, covariance, DOP and residuals of one chunk at its last iterate; a height
    ``prior`` (z_0, w_z) is one more observation (of z) in the covariance and its factor."""
    c = px.size
    rw = wT if ev.rw is None else ev.rw
    H = _gram(ev, rw)
    prior_ss, prior_n = 0.0, 0
    if prior is not None:
        z0, wz = prior
        H = (*H[:5], H[5] + wz)
        prior_ss, prior_n = wz * (pz - z0) ** 2, 1
    if three:
        cond = _cond3(H)
    else:
        cond = _cond2(H[0], H[1], H[3])
        zero = np.zeros(c)
        H = (H[0], H[1], zero, H[3], zero, zero)
    status = np.full(c, STATUS.OK, dtype=np.int8)
    status[~(cond <= _MAX_CONDITION)] = STATUS.DEGENERATE_GEOMETRY
    status[(status == STATUS.OK) & ~converged] = STATUS.NOT_CONVERGED
    solved = (status == STATUS.OK) | (status == STATUS.NOT_CONVERGED)

    r2 = ev.r**2
    if posterior:
        factor = variance_factor(_sum0(rw, r2) + prior_ss, n_ranges + prior_n - (3 if three else 2),
                                 range_sigma_m=sigma)
    else:
        factor = np.ones(c)
    one = 0.0 if three else 1.0  # unit z diagonal for 2D rows; their z row/col is zeroed
    fz = 1.0 if three else 0.0
    (cxx, cxy, cxz, cyy, cyz, czz), _ = _inv_sym3((H[0], H[1], H[2], H[3], H[4], H[5] + one))
    cov = _stack_sym3((cxx, cxy, cxz * fz, cyy, cyz * fz, czz * fz))
    cov *= (sigma**2 * factor)[:, None, None]
    cov[~solved] = np.nan
    factor[~solved] = np.nan

    usedT = wT > 0  # = used.T (w is 0 where a range is not used)
    ev_unit = _Evaluation.__new__(_Evaluation)
    ev_unit.ux, ev_unit.uy, ev_unit.uz = ev.ux, ev.uy, ev.uz
    G = _gram(ev_unit, usedT.astype(float))
    gz = np.zeros(c) if G[2] is None else None
    G = G if gz is None else (G[0], G[1], gz, G[3], gz, gz)
    (gxx, _, _, gyy, _, _), _ = _inv_sym3((G[0], G[1], G[2], G[3], G[4], G[5] + one))
    gdop = np.where(solved, np.sqrt(np.clip(gxx + gyy, 0, None)), np.nan)

    rms = np.sqrt(np.add.reduce(np.where(usedT, r2, 0.0), axis=0) / n_ranges)
    position = np.column_stack([px, py, pz])
    position[~solved] = np.nan
    rms[~solved] = np.nan
    return position, cov, status, gdop, rms, n_iter, factor


# --------------------------------------------------------------------------- bounds, WCE


def crlb_rmse_2d(
    anchor_positions_m: np.ndarray,
    position_m: np.ndarray,
    *,
    range_sigma_m: float,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """Lower bound on the horizontal RMSE of an unbiased 2D fix (METHODS.md "Physical limit").

    ``sigma * sqrt(trace((U^T U)^-1))`` with U the (n_used, 2) horizontal components of the
    unit vectors anchor -> tag, i.e. the Jacobian of the ranges with respect to x, y with
    the tag height known (they are the plane unit vectors when anchors and tag share a
    height, or when ``position_m`` has only x, y).

    Parameters
    ----------
    anchor_positions_m : (m, 3) float
    position_m : (n, 3) or (n, 2) float, the true tag positions.
    range_sigma_m : float > 0
    mask : (n, m) bool or None (all anchors).

    Returns
    -------
    rmse_m : (n,) float, inf where the anchors used do not fix a 2D position.
    """
    anchors = _as_anchors(anchor_positions_m)
    sigma = _check_positive(range_sigma_m, "range_sigma_m")
    pos = np.atleast_2d(np.asarray(position_m, dtype=float))
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise ValueError(f"Expected position_m of shape (n, 2) or (n, 3), got {pos.shape}")
    n, m = pos.shape[0], anchors.shape[0]
    if mask is None:
        mask = np.ones((n, m), dtype=bool)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != (n, m):
        raise ValueError(f"Expected mask of shape ({n}, {m}), got {mask.shape}")
    k = pos.shape[1]
    diff = pos[:, None, :] - anchors[None, :, :k]
    dist = np.maximum(np.linalg.norm(diff, axis=2), _MIN_DISTANCE_M)
    U = diff[:, :, :2] / dist[..., None]
    mk = mask.astype(float)
    fxx = np.sum(mk * U[..., 0] ** 2, axis=1)
    fxy = np.sum(mk * U[..., 0] * U[..., 1], axis=1)
    fyy = np.sum(mk * U[..., 1] ** 2, axis=1)
    F = np.stack([np.stack([fxx, fxy], -1), np.stack([fxy, fyy], -1)], -2)
    det = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        tr = np.where(det > 1e-12 * (F[:, 0, 0] + F[:, 1, 1]) ** 2,
                      (F[:, 0, 0] + F[:, 1, 1]) / det, np.inf)
    return sigma * np.sqrt(tr)


def crlb_rmse_unknown_height(
    anchor_positions_m: np.ndarray,
    position_m: np.ndarray,
    *,
    range_sigma_m: float,
    height_sigma_m: float | np.ndarray | None = None,
    mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Lower bounds on the horizontal and vertical RMSE of a fix whose height is not known.

    The 3D Fisher information ``U^T U / sigma^2`` (U the (n_used, 3) unit vectors anchor ->
    tag at the true position) with, given ``height_sigma_m``, a Gaussian prior on z of that
    sigma added to its zz entry (the Bayesian bound, Van Trees, "Detection, Estimation and
    Modulation Theory" I, 1968, eq. 2.264); its inverse's xy trace and zz entry. With
    ``height_sigma_m`` = 0 the horizontal bound is :func:`crlb_rmse_2d`'s.

    Parameters
    ----------
    anchor_positions_m : (m, 3) float
    position_m : (n, 3) float, the true tag positions.
    range_sigma_m : float > 0
    height_sigma_m : float, (n,) float >= 0 or None (no prior: z free)
    mask : (n, m) bool or None (all anchors).

    Returns
    -------
    (horizontal_rmse_m, vertical_rmse_m) : (n,) float each, inf where unobservable.
    """
    anchors = _as_anchors(anchor_positions_m)
    sigma = _check_positive(range_sigma_m, "range_sigma_m")
    pos = np.atleast_2d(np.asarray(position_m, dtype=float))
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"Expected position_m of shape (n, 3), got {pos.shape}")
    n, m = pos.shape[0], anchors.shape[0]
    mask = np.ones((n, m), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if mask.shape != (n, m):
        raise ValueError(f"Expected mask of shape ({n}, {m}), got {mask.shape}")
    hs = None if height_sigma_m is None else _as_per_report(height_sigma_m, n, "height_sigma_m")
    diff = pos[:, None, :] - anchors[None]
    dist = np.maximum(np.linalg.norm(diff, axis=2), _MIN_DISTANCE_M)
    U = diff / dist[..., None]
    F = np.einsum("nm,nmi,nmj->nij", mask.astype(float), U, U)
    known = np.zeros(n, dtype=bool) if hs is None else hs == 0
    if hs is not None:
        F[:, 2, 2] += np.where(known, 0.0, (sigma / np.where(known, 1.0, hs)) ** 2)
    S = (F[:, 0, 0], F[:, 0, 1], F[:, 0, 2], F[:, 1, 1], F[:, 1, 2], F[:, 2, 2])
    (ixx, _, _, iyy, _, izz), _ = _inv_sym3(S)
    good = _cond3(S) < _MAX_CONDITION
    with np.errstate(invalid="ignore"):
        h = np.where(good, sigma * np.sqrt(np.maximum(ixx + iyy, 0.0)), np.inf)
        v = np.where(good, sigma * np.sqrt(np.maximum(izz, 0.0)), np.inf)
    if known.any():
        h[known] = crlb_rmse_2d(anchors, pos[known], range_sigma_m=sigma, mask=mask[known])
        v[known] = 0.0
    return h, v


def weighted_centroid(
    anchor_positions_m: np.ndarray,
    ranges_m: np.ndarray,
    *,
    exponent: float = 1.0,
) -> np.ndarray:
    """Weighted centroid (WCE; seed 003 eq. 18, seed 002 ``w_j = 1 / d_j^g``), batched.

    A range-free fallback: the mean of the measured anchors weighted by ``1 / d^exponent``.
    A range of 0 puts the tag on that anchor.

    Parameters
    ----------
    anchor_positions_m : (m, 3) float
    ranges_m : (n, m) float, NaN where not measured.
    exponent : float >= 0

    Returns
    -------
    position_m : (n, 3) float, NaN rows for reports without any range.
    """
    anchors = _as_anchors(anchor_positions_m)
    ranges = _as_ranges(ranges_m, anchors.shape[0])
    g = float(exponent)
    if not np.isfinite(g) or g < 0:
        raise ValueError(f"Expected exponent >= 0, got {exponent}")
    used = np.isfinite(ranges)
    d = np.where(used, np.maximum(ranges, 1e-9), 1.0)
    # Scale by each report's smallest range so 1/d^g cannot overflow.
    dmin = np.min(np.where(used, d, np.inf), axis=1, keepdims=True)
    dmin = np.where(np.isfinite(dmin), dmin, 1.0)
    w = np.where(used, (dmin / d) ** g, 0.0)
    total = w.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (w @ anchors) / total[:, None]


# --------------------------------------------------------------------------- the methods


def estimate_from_solution(sol: RangeSolution, used_mask: np.ndarray, nlos_mask: np.ndarray, labels,
                           *, los_only: np.ndarray | None = None, quality: dict | None = None,
                           extra_quality: dict | None = None) -> Estimate:
    """A :class:`RangeSolution` in the core's one result shape (NOT_CONVERGED rows fail)."""
    ok = sol.status == STATUS.OK
    position = np.where(ok[:, None], sol.position_m, np.nan)
    covariance = np.where(ok[:, None, None], sol.covariance_m2[:, :2, :2], np.nan)
    n = ok.size
    z_sigma = np.where(ok, sol.z_sigma_m, np.nan)
    if np.isfinite(z_sigma).any():  # the 1-sigma of z (3D fix or uncertain height); CONTRACT §4 has no field
        extra_quality = {"z_sigma_m": z_sigma, **(extra_quality or {})}
    return Estimate(
        position_m=position, covariance_m2=covariance, status=sol.status.astype(np.int8),
        method=np.broadcast_to(np.asarray(labels, dtype=object), (n,)).copy(),
        used_mask=used_mask & ok[:, None], nlos_mask=nlos_mask & ok[:, None],
        los_only=np.zeros(n, dtype=bool) if los_only is None else los_only & ok,
        quality={**({"gdop": sol.gdop, "residual_rms_m": sol.residual_rms_m} if quality is None else quality),
                 **(extra_quality or {})},
    )


class _RangingMethod:
    """fit keeps the floor's anchors; nothing else to learn."""

    kind = "uwb"
    requires_survey = False
    # Its LOS-only fixes are least squares on LOS-screened ranges (their residuals measure
    # the ranging noise: app.estimation.ranging_noise.fix_residuals).
    screens_los = False

    def fit(self, survey: Survey):
        self.anchor_positions_m_ = _as_anchors(survey.anchor_positions_m)
        return self

    def get_params(self) -> dict:
        from app.estimation.contract import get_params

        return get_params(self)

    def _anchors(self, batch: RangeBatch) -> np.ndarray:
        if not hasattr(self, "anchor_positions_m_"):
            raise ValueError(f"Expected a fitted {type(self).__name__}: call fit before predict")
        _as_ranges(batch.ranges_m, self.anchor_positions_m_.shape[0])
        return self.anchor_positions_m_


class RangeLeastSquares(_RangingMethod):
    """``lss``: plain range least squares on every range, no screen (seed 001's LSS; seed 000
    eq. 2), by :func:`solve_ranges`. range_sigma_m : the unit-weight range sigma (m).

    One guard the papers' LSS has not: a report whose fit leaves a residual above
    ``consensus.GROSS_RANGE_ERROR_M`` holds a wild range, and is solved on its consistent
    subset instead (:func:`app.estimation.consensus.consistent_ranges`), or gets
    INCONSISTENT_RANGES; every other report is plain LSS."""

    def __init__(self, *, range_sigma_m: float = 0.05):
        self.range_sigma_m = range_sigma_m

    def predict(self, batch: RangeBatch) -> Estimate:
        from app.estimation.consensus import consistent_ranges
        from app.estimation.mirror import check_mirror

        anchors = self._anchors(batch)
        sigma = batch.sigma_or(self.range_sigma_m)
        sol = solve_ranges(anchors, batch.ranges_m, tag_height_m=batch.tag_height_m, range_sigma_m=sigma)
        valid = np.isfinite(batch.ranges_m)
        consensus = consistent_ranges(anchors, batch.ranges_m, tag_height_m=batch.tag_height_m,
                                      position_m=sol.position_m, converged_mask=sol.ok)
        sol, used = _resolve_on_consensus(anchors, batch, sol, consensus, sigma)
        mirror = check_mirror(anchors, batch.ranges_m, used.astype(float), sol, tag_height_m=batch.tag_height_m,
                              range_sigma_m=sigma)
        return estimate_from_solution(mirror.solution, used, np.zeros_like(valid), "lss",
                                      extra_quality=mirror.quality())


def _resolve_on_consensus(anchors, batch: RangeBatch, sol: RangeSolution, consensus, sigma: float):
    """``sol`` with the rows whose subsets were searched solved again on their consistent
    subset, and INCONSISTENT_RANGES where there is none; returns (solution, used mask)."""
    valid = np.isfinite(batch.ranges_m)
    redo = np.flatnonzero(consensus.searched & ~consensus.inconsistent)
    if redo.size:
        sub = solve_ranges(anchors, np.where(consensus.used_mask[redo], batch.ranges_m[redo], np.nan),
                           tag_height_m=batch.tag_height_m[redo], range_sigma_m=sigma)
        sol = _put_rows(sol, redo, sub)
    if consensus.inconsistent.any():
        status = sol.status.copy()
        status[consensus.inconsistent] = STATUS.INCONSISTENT_RANGES
        sol = _replace(sol, status=status)
    return sol, valid & consensus.used_mask


def _replace(sol: RangeSolution, **changes) -> RangeSolution:
    from dataclasses import replace

    return replace(sol, **changes)


def _put_rows(sol: RangeSolution, rows: np.ndarray, sub: RangeSolution) -> RangeSolution:
    """``sol`` with ``rows`` replaced by the rows of ``sub`` (same order)."""
    out = {}
    for name in RangeSolution.__dataclass_fields__:
        values = getattr(sol, name).copy()
        values[rows] = getattr(sub, name)
        out[name] = values
    return RangeSolution(**out)


class LinearLeastSquares(_RangingMethod):
    """``llse``: linearised least squares only (seed 003 eqs. 5-11), its covariance the CRLB
    at the fix (isotropic, sigma = ``range_sigma_m``).

    Guarded as ``lss`` is: where the LLSE fix leaves a residual above
    ``consensus.GROSS_RANGE_ERROR_M``, LLSE on the consistent subset, or INCONSISTENT_RANGES."""

    def __init__(self, *, range_sigma_m: float = 0.05):
        self.range_sigma_m = range_sigma_m

    def predict(self, batch: RangeBatch) -> Estimate:
        from app.estimation.consensus import consistent_ranges
        from app.estimation.fusion import isotropic_covariance

        anchors = self._anchors(batch)
        sigma = batch.sigma_or(self.range_sigma_m)
        ranges = batch.ranges_m
        position, status = llse(anchors, ranges, tag_height_m=batch.tag_height_m)
        # Consistency is the ranges' (their least-squares fit's), not the linearisation's: an
        # LLSE fix of 3 NLOS ranges may leave a residual its LS fit does not.
        consensus = consistent_ranges(anchors, ranges, tag_height_m=batch.tag_height_m)
        redo = np.flatnonzero(consensus.searched & ~consensus.inconsistent)
        if redo.size:
            position[redo], status[redo] = llse(anchors, np.where(consensus.used_mask[redo], ranges[redo], np.nan),
                                                tag_height_m=batch.tag_height_m[redo])
        status[consensus.inconsistent] = STATUS.INCONSISTENT_RANGES
        valid = np.isfinite(ranges) & consensus.used_mask
        ok = status == STATUS.OK
        position[~ok] = np.nan
        sigma = crlb_rmse_2d(anchors, np.where(ok[:, None], position, 0.0), range_sigma_m=sigma, mask=valid)
        covariance = np.where(ok[:, None, None], isotropic_covariance(sigma), np.nan)
        n = ok.size
        return Estimate(position_m=position, covariance_m2=covariance, status=status.astype(np.int8),
                        method=np.full(n, "llse", dtype=object), used_mask=valid & ok[:, None],
                        nlos_mask=np.zeros_like(valid), los_only=np.zeros(n, dtype=bool))


class WeightedCentroid(_RangingMethod):
    """``wce``: weighted centroid of the measured anchors, ``1 / d^exponent`` weights (seed 003
    eq. 18; range-free, so no covariance); z is the tag height."""

    def __init__(self, *, exponent: float = 1.0):
        self.exponent = exponent

    def predict(self, batch: RangeBatch) -> Estimate:
        anchors = self._anchors(batch)
        position = weighted_centroid(anchors, batch.ranges_m, exponent=self.exponent)
        valid = np.isfinite(batch.ranges_m)
        ok = valid.any(axis=1)
        position = np.where(ok[:, None], position, np.nan)
        position[:, 2] = np.nan
        n = ok.size
        return Estimate(position_m=position, covariance_m2=np.full((n, 2, 2), np.nan),
                        status=np.where(ok, STATUS.OK, STATUS.TOO_FEW_RANGES).astype(np.int8),
                        method=np.full(n, "wce", dtype=object), used_mask=valid, nlos_mask=np.zeros_like(valid),
                        los_only=np.zeros(n, dtype=bool))
