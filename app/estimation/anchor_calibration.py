"""Anchor self-calibration: anchor-to-anchor ranges in, every anchor's position out.

Most UWB anchors can range each other. Given many range samples per pair (optionally with
the DW1000 channel diagnostics) and a few anchors whose coordinates are trusted ("pins"),
:func:`calibrate_anchors` estimates every other anchor's position, its uncertainty and the
links that disagree with the rest.

Frame: a site's local frame in metres, x east, y north, z up from the floor. Anchors are
numbered 0..n-1; a link is an unordered pair (i, j), i < j.

Method
------
1. **Links.** Samples are grouped per pair. A sample is NLOS by power when
   ``rx - fp > power_threshold_db`` (the rule of ``app.estimation.nlos``); a link whose
   diagnosed samples are mostly NLOS is *NLOS by power*, otherwise it keeps its other
   samples. A link's distance is the mean of its samples within 4 robust sigmas of their
   median, with variance ``sigma^2 / n + link_sigma_floor_m^2``; sigma (one sample's LOS
   noise) is pooled from the within-link spread. A link whose spread fails the variance
   ratio test ``s^2 / sigma^2 > chi2_0.999(n - 1) / (n - 1)`` is *NLOS by spread* (the
   positive NLOS excess varies from round to round, LOS noise does not).
2. **Initial layout**, from every link (NLOS ones down-weighted: their excess is small
   beside what they say about which side of its neighbours an anchor is on), in the floor
   plane with known height differences removed, two ways: classical MDS (Torgerson 1952)
   of the distances completed by shortest paths over the measured pairs (MDS-MAP: Shang,
   Ruml, Zhang and Fromherz, "Localization from mere connectivity", MobiHoc 2003), then
   SMACOF on the measured pairs only (Borg and Groenen, "Modern Multidimensional Scaling",
   2nd ed. 2005, ch. 8: the weighted Guttman transform, which handles missing pairs); and
   incremental multilateration from the best-shaped triangle (Savvides, Han and
   Srivastava, MobiCom 2001). Each layout, in both mirror images, is moved onto the pins by
   the rotation and translation that fit the pinned coordinates best and refined robustly
   (step 3); the lowest robust cost wins.
3. **Refinement.** Weighted nonlinear least squares over the free coordinates,
   ``min sum_l w_l (d_l - ||p_i - p_j||)^2 + sum_i (h_i - z_i)^2 / height_sigma^2``
   (Levenberg-Marquardt, analytic Jacobian): first IRLS with a redescending loss, Tukey's
   biweight for links that measured long (as NLOS does) and Cauchy's for links that
   measured short, with graduated non-convexity (the scale halves from the start's
   residual spread down to the a-priori sigma); links beyond ``rejection_threshold``
   robust sigmas of that fit are rejected. NLOS links then leave the fit wherever both of
   their anchors are placed without them (enough other links, and not all to anchors on
   one line, which would leave a mirror position open); those that must stay are
   corrected by the mean NLOS excess measured on the others and given its spread. Then
   Baarda's data snooping (Baarda, "A testing procedure for use in geodetic networks",
   1968): the links whose standardised residual ``r_l sqrt(w_l) / (s sqrt(1 - h_l))``
   exceeds ``rejection_threshold`` (s a robust scale >= 1, h_l the leverage) are
   rejected, the locally worst first, and the fit is repeated, until none is. Anchors
   left with too few links, flexible (a null direction of ``J^T W J``) or flip-ambiguous
   are taken out with a status.
4. **Uncertainty.** ``C = f (J^T W J)^-1`` over the free coordinates, f the a-posteriori
   variance factor of the fit (``trilateration.variance_factor``: ``max(1, S0^2)``
   calibrated through F(2, nu), ~S0^2 at the redundancy of a network); an anchor's
   ``sigma_m = sqrt(tr C_i)`` (the 3D RMS error radius; 0 for pinned coordinates). The
   bound of step 3 at the true positions is :func:`calibration_crlb` (Patwari, Hero,
   Perkins, Correal and O'Dea, "Relative location estimation in wireless sensor
   networks", IEEE Trans. Signal Process. 51(8), 2003, eq. 7: the Fisher information of
   the free coordinates given the known ones).

Pins and heights
----------------
``pinned_m`` holds trusted coordinates (NaN = free). The floor plane's frame has three
continuous degrees of freedom (x, y, rotation) and discrete ones: pin at least an origin
(x and y of one anchor), an axis (x or y of a second) and a side (a third pinned anchor off
their line, or a rough position in ``side_hint_m``, which only picks among the placements
the pins allow: the mirror image, and the half-turn an axis of one coordinate leaves open),
or three anchors off one line. Heights: ranges between anchors at one height say nothing
on z to first order (a distance depends on dz^2), so a known mount height (``heights_m``,
within ``height_sigma_m``) is held where the links barely see z and is a prior where they
do (anchors at several heights); a pinned z is fixed; an anchor with neither has its z
solved, which the geometry must allow (else "heights" is raised).

Which anchors are placed
------------------------
An anchor needs ``links_needed`` links (its free coordinates + 1, so 3 in the plane) or the
call raises; after the fit, anchors left short by rejected links are TOO_FEW_LINKS, and
anchors that another placement fits as well are NOT_RIGID: not connected to the pins,
flexible, all links to anchors on one line (a mirror position), or in a part of the
network that is not globally rigid (cut off by two anchors, or held by a single link).
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import linalg
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, shortest_path
from scipy.stats import chi2

from app.estimation.nlos import DEFAULT_POWER_THRESHOLD_DB
from app.estimation.trilateration import variance_factor

__all__ = [
    "AnchorStatus",
    "LinkStatus",
    "CalibrationError",
    "AnchorCalibration",
    "calibrate_anchors",
    "calibration_crlb",
    "links_needed",
]

# Tuning constants of 95 % efficiency at the normal (Holland and Welsch 1977).
_CAUCHY_C = 2.385
_TUKEY_C = 4.685
# Spread test: a link is NLOS by spread above this quantile of chi2(n-1)/(n-1).
_SPREAD_QUANTILE = 0.999
# Samples further than this many robust sigmas from their link's median are dropped.
_TRIM_SIGMAS = 4.0
# When fewer within-link degrees of freedom than this exist, sigma is range_sigma_m.
_MIN_POOL_DOF = 10
_DEFAULT_RANGE_SIGMA_M = 0.05
_MIN_DISTANCE_M = 1e-9
# Relative eigenvalue of J^T W J below which a direction is not observed at all.
_NULL_EIGENVALUE = 1e-11
# A solved height whose 1-sigma exceeds this is not observed by the geometry.
_MAX_FREE_HEIGHT_SIGMA_M = 0.5
# Pins that another placement of the layout (mirror image, half-turn) fits this well do
# not fix the frame.
_FRAME_TOLERANCE_M = 0.1
# An anchor whose mirror image across its neighbours' line fits its links within this much
# of its own (a chi-square margin in the fit's unit-weight variance) is flip-ambiguous.
_FLIP_MARGIN = 25.0
_SMACOF_ITERATIONS = 300


class AnchorStatus(enum.IntEnum):
    """What became of an anchor (a status on the result, never an exception)."""

    PLACED = 0  #: solved (some of its coordinates may be pinned)
    PINNED = 1  #: every coordinate pinned: taken as given
    TOO_FEW_LINKS = 2  #: the links that disagree were rejected, too few are left to place it
    NOT_RIGID = 3  #: its links do not fix it: not tied to the pins, flexible, or it fits elsewhere as well
    NO_RANGES = 4  #: not in the problem: no range to another calibrated anchor


class LinkStatus(enum.IntEnum):
    """What became of a link."""

    USED = 0  #: in the final fit
    NLOS_POWER = 1  #: rejected: most of its samples are NLOS by rx - fp
    NLOS_SPREAD = 2  #: rejected: its samples spread more than LOS noise does
    RESIDUAL = 3  #: rejected: its standardised residual exceeded the threshold
    UNUSED = 4  #: not used: an end could not be placed

    @classmethod
    def rejected(cls) -> tuple[LinkStatus, ...]:
        return (cls.NLOS_POWER, cls.NLOS_SPREAD, cls.RESIDUAL)


class CalibrationError(ValueError):
    """Input that cannot be calibrated, with what is wrong.

    ``problem``: "pins" (too few, or they do not fix the frame or its mirror), "links" (an
    anchor has too few links to place it), "heights" (nothing fixes z, or a solved height
    is not observable), "input" (malformed arrays). ``anchors``: the anchor indices
    concerned.
    """

    def __init__(self, problem: str, message: str, *, anchors: Sequence[int] = ()):
        super().__init__(message)
        self.problem = problem
        self.anchors = tuple(int(a) for a in anchors)


@dataclass(frozen=True)
class AnchorCalibration:
    """Result of :func:`calibrate_anchors`.

    Attributes
    ----------
    position_m : (n, 3) float
        Estimated positions; pinned coordinates as given; NaN rows where the status is
        not PLACED or PINNED.
    covariance_m2 : (n, 3, 3) float
        Position covariance ``f (J^T W J)^-1`` (rows and columns of pinned coordinates are
        0); NaN where not placed.
    sigma_m : (n,) float
        ``sqrt(trace(covariance_m2))``, the 3D RMS error radius; 0 for PINNED.
    status : (n,) int8, ``AnchorStatus`` values.
    links_used : (n,) int, links of each anchor in the final fit.
    link_pairs : (L,) x 2 int, the links (i < j), one per measured pair.
    link_distance_m : (L,) float, the link's averaged distance.
    link_samples : (L,) int, samples that entered the average.
    link_sigma_m : (L,) float, a-priori 1-sigma of the averaged distance.
    link_residual_m : (L,) float
        ``link_distance_m - ||p_i - p_j||`` at the solution (positive: the link measured
        long, as NLOS does); NaN where an end is not placed.
    link_status : (L,) int8, ``LinkStatus`` values.
    link_nlos_power : (L,) bool, most diagnosed samples NLOS by rx - fp.
    rmse_m : float, RMS of the residuals of the USED links (m; kept NLOS links corrected).
    variance_factor : float >= 1, the scale applied to the covariance.
    range_sigma_m : float, one sample's LOS noise (pooled, or as given).
    dof : int, redundancy of the final fit (observations - unknowns).
    iterations : int, Levenberg-Marquardt iterations over every stage.
    converged : bool, the final fit converged.
    nlos_excess_m, nlos_excess_sigma_m : float
        Mean and spread of the NLOS excess measured on dropped NLOS links between anchors
        placed from LOS links; NLOS links that had to stay (their anchors have too few
        others) were corrected by the mean and given the spread. NaN where none was needed
        or fewer than 5 links could measure it.
    """

    position_m: np.ndarray
    covariance_m2: np.ndarray
    sigma_m: np.ndarray
    status: np.ndarray
    links_used: np.ndarray
    link_pairs: np.ndarray
    link_distance_m: np.ndarray
    link_samples: np.ndarray
    link_sigma_m: np.ndarray
    link_residual_m: np.ndarray
    link_status: np.ndarray
    link_nlos_power: np.ndarray
    rmse_m: float
    variance_factor: float
    range_sigma_m: float
    dof: int
    iterations: int
    converged: bool
    nlos_excess_m: float
    nlos_excess_sigma_m: float

    @property
    def placed(self) -> np.ndarray:
        """(n,) bool, PLACED or PINNED."""
        return np.isin(self.status, (AnchorStatus.PLACED, AnchorStatus.PINNED))

    @property
    def links_rejected(self) -> np.ndarray:
        """Indices of the links that disagree (NLOS by power or spread, or by residual)."""
        return np.flatnonzero(np.isin(self.link_status, LinkStatus.rejected()))


# --------------------------------------------------------------------------- validation


def _name(i: int, anchor_ids: Sequence[str] | None) -> str:
    return repr(anchor_ids[i]) if anchor_ids is not None else f"#{i}"


def _names(idx, anchor_ids) -> str:
    return ", ".join(_name(int(i), anchor_ids) for i in idx)


def _as_float(value, shape: tuple[int, ...], name: str, *, allow_nan: bool = True) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != shape:
        raise CalibrationError("input", f"Expected {name} of shape {shape}, got {a.shape}")
    if np.isinf(a).any() or (not allow_nan and np.isnan(a).any()):
        raise CalibrationError("input", f"Expected finite {name}{'' if allow_nan else ' without NaN'}")
    return a


def _positive(value: float, name: str, *, zero: bool = False) -> float:
    v = float(value)
    if not np.isfinite(v) or v < 0 or (v == 0 and not zero):
        raise CalibrationError("input", f"Expected {name} {'>=' if zero else '>'} 0, got {value}")
    return v


def links_needed(free_coordinates: np.ndarray) -> np.ndarray:
    """Links an anchor needs to be placed: its free coordinates + 1 (0 when fully pinned).

    With as many links as free coordinates the position is fixed only up to a mirror
    (two circles cross twice), so one more is needed; with it a bad link shows in the
    residuals but cannot be told from the others, one more still tells it (the README's
    "links per anchor" measures what a site needs).

    free_coordinates : (n,) int, free coordinates of each anchor (x, y, and z where no
    height is known).
    """
    f = np.asarray(free_coordinates, dtype=int)
    return np.where(f > 0, f + 1, 0)


# --------------------------------------------------------------------------- links


@dataclass
class _Links:
    pairs: np.ndarray  # (L, 2) int, i < j
    distance_m: np.ndarray  # (L,)
    n_samples: np.ndarray  # (L,) samples averaged
    sigma_m: np.ndarray  # (L,) a-priori sigma of the mean
    nlos_power: np.ndarray  # (L,) bool
    nlos_spread: np.ndarray  # (L,) bool
    range_sigma_m: float


def _group_median(values: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
    """Median of ``values`` per group (groups 0..n_groups-1, each non-empty)."""
    order = np.lexsort((values, group))
    v = values[order]
    counts = np.bincount(group, minlength=n_groups)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    lo = v[starts + (counts - 1) // 2]
    hi = v[starts + counts // 2]
    return 0.5 * (lo + hi)


def _build_links(
    pairs: np.ndarray,
    distance_m: np.ndarray,
    rx: np.ndarray,
    fp: np.ndarray,
    *,
    n_anchors: int,
    power_threshold_db: float,
    range_sigma_m: float | None,
    link_sigma_floor_m: float,
) -> _Links:
    i = pairs.min(axis=1)
    j = pairs.max(axis=1)
    key = i * n_anchors + j
    keys, link = np.unique(key, return_inverse=True)
    L = keys.size
    has_diag = np.isfinite(rx) & np.isfinite(fp)
    with np.errstate(invalid="ignore"):
        nlos_sample = has_diag & (rx - fp > power_threshold_db)
    n_diag = np.bincount(link, weights=has_diag, minlength=L)
    n_nlos = np.bincount(link, weights=nlos_sample, minlength=L)
    nlos_power = n_nlos > 0.5 * n_diag
    # A link that is mostly LOS keeps its LOS samples (a person passing spoils a few); a
    # link that is mostly NLOS keeps them all, to be judged as a whole.
    keep = ~nlos_sample | nlos_power[link]

    idx = np.flatnonzero(keep)
    lk, d = link[idx], distance_m[idx]
    med = _group_median(d, lk, L)
    mad = _group_median(np.abs(d - med[lk]), lk, L)
    robust = 1.4826 * mad
    counts = np.bincount(lk, minlength=L)
    # One sample's LOS noise, first from the median robust spread of the links.
    multi = counts >= 3
    if range_sigma_m is not None:
        sigma = range_sigma_m
    elif multi.sum() >= 3 and np.median(robust[multi]) > 0:
        sigma = float(np.median(robust[multi & ~nlos_power] if (multi & ~nlos_power).sum() >= 3 else robust[multi]))
    else:
        sigma = _DEFAULT_RANGE_SIGMA_M
    inside = np.abs(d - med[lk]) <= _TRIM_SIGMAS * np.maximum(sigma, robust[lk])
    lk, d = lk[inside], d[inside]
    n = np.bincount(lk, minlength=L).astype(float)
    mean = np.bincount(lk, weights=d, minlength=L) / n
    ss = np.bincount(lk, weights=(d - mean[lk]) ** 2, minlength=L)
    dof = np.maximum(n - 1, 0)
    s2 = np.where(dof > 0, ss / np.maximum(dof, 1), np.nan)

    # Pool sigma^2 over the links that pass the spread test, twice (the test needs sigma).
    nlos_spread = np.zeros(L, dtype=bool)
    with np.errstate(invalid="ignore"):
        limit = np.where(dof > 0, chi2.ppf(_SPREAD_QUANTILE, np.maximum(dof, 1)) / np.maximum(dof, 1), np.inf)
    for _ in range(3):
        with np.errstate(invalid="ignore"):
            nlos_spread = (dof > 0) & (s2 / sigma**2 > limit)
        pool = (dof > 0) & ~nlos_spread & ~nlos_power
        if range_sigma_m is None and dof[pool].sum() >= _MIN_POOL_DOF:
            sigma = float(np.sqrt(ss[pool].sum() / dof[pool].sum()))
        elif range_sigma_m is None and dof[pool].sum() == 0 and dof.sum() == 0:
            sigma = _DEFAULT_RANGE_SIGMA_M
    sigma = max(sigma, 1e-6)
    with np.errstate(invalid="ignore"):
        nlos_spread = (dof > 0) & (s2 / sigma**2 > limit)
    link_sigma = np.sqrt(sigma**2 / n + link_sigma_floor_m**2)
    return _Links(
        pairs=np.column_stack([keys // n_anchors, keys % n_anchors]).astype(np.int64),
        distance_m=mean,
        n_samples=n.astype(np.int64),
        sigma_m=link_sigma,
        nlos_power=nlos_power,
        nlos_spread=nlos_spread & ~nlos_power,
        range_sigma_m=float(sigma),
    )


# --------------------------------------------------------------------------- initial layout


def _classical_mds_2d(D: np.ndarray) -> np.ndarray:
    """Torgerson's classical MDS: (k, k) complete distances -> (k, 2) coordinates."""
    k = D.shape[0]
    J = np.eye(k) - 1.0 / k
    B = -0.5 * J @ (D**2) @ J
    vals, vecs = np.linalg.eigh(B)
    top = np.argsort(vals)[::-1][:2]
    return vecs[:, top] * np.sqrt(np.maximum(vals[top], 0.0))


def _smacof(X: np.ndarray, D: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Weighted SMACOF (Borg and Groenen 2005, eq. 8.29): minimise
    ``sum_{i<j} W_ij (D_ij - ||x_i - x_j||)^2`` over the measured pairs (W = 0 elsewhere)."""
    V = -W.copy()
    np.fill_diagonal(V, W.sum(axis=1))
    Vp = np.linalg.pinv(V + 1.0 / V.shape[0]) - 1.0 / V.shape[0]
    stress = np.inf
    for _ in range(_SMACOF_ITERATIONS):
        dist = np.linalg.norm(X[:, None, :] - X[None, :, :], axis=2)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(dist > _MIN_DISTANCE_M, W * D / dist, 0.0)
        Bm = -ratio
        np.fill_diagonal(Bm, ratio.sum(axis=1))
        X = Vp @ Bm @ X
        dist = np.linalg.norm(X[:, None, :] - X[None, :, :], axis=2)
        new = float((W * (D - dist) ** 2).sum())
        if stress - new < 1e-10 * max(new, 1e-12):
            break
        stress = new
    return X


def _rotation(theta: float, mirror: int) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]]) @ np.diag([1.0, float(mirror)])


def _alignments(Y: np.ndarray, pins_xy: np.ndarray, mirror: int) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """Every rotation + translation (after ``mirror``) of the layout ``Y`` (k, 2) that fits
    the pinned coordinates ``pins_xy`` (k, 2, NaN free) locally best, the best first: one
    for pinned points, two when a single coordinate gives the axis (a half-turn keeps it).
    Each is (the moved layout, the RMS misfit, the (n_pinned, 3) Jacobian of the pin
    residuals w.r.t. (theta, tx, ty))."""
    rows, cols = np.nonzero(np.isfinite(pins_xy))
    target = pins_xy[rows, cols]
    Q = Y @ np.diag([1.0, float(mirror)])

    def at(th):
        P = Q @ _rotation(th, 1).T
        t = np.array([np.mean(target[cols == c] - P[rows[cols == c], c]) if (cols == c).any() else 0.0
                      for c in (0, 1)])
        res = P[rows, cols] + t[cols] - target
        dP = Q @ np.array([[-np.sin(th), -np.cos(th)], [np.cos(th), -np.sin(th)]]).T
        J = np.column_stack([dP[rows, cols], cols == 0, cols == 1]).astype(float)
        return P + t, res, J

    found: list[tuple[float, tuple]] = []
    for t0 in np.arange(8) * np.pi / 4:
        th = float(t0)
        for _ in range(50):  # Gauss-Newton in (theta, tx, ty), t eliminated
            _, res, J = at(th)
            step = np.linalg.lstsq(J, -res, rcond=None)[0][0]
            th += step
            if abs(step) < 1e-12:
                break
        th = float(np.mod(th, 2 * np.pi))
        if any(abs(np.angle(np.exp(1j * (th - o)))) < 1e-4 for o, _ in found):
            continue
        moved, res, J = at(th)
        found.append((th, (moved, float(np.sqrt(np.mean(res**2))), J)))
    return sorted((f for _, f in found), key=lambda f: f[1])


def _trilaterate_2d(P: np.ndarray, d: np.ndarray) -> np.ndarray:
    """A point from ranges ``d`` (m,) to known points ``P`` (m, 2), m >= 3: Cauchy-robust
    least squares (0.1 m scale), Gauss-Newton from the LLSE start and the circle crossings
    of the first four points' pairs, all starts at once; the lowest robust cost wins."""
    A = 2.0 * (P[1:] - P[0])
    b = (P[1:] ** 2).sum(axis=1) - (P[0] ** 2).sum() - d[1:] ** 2 + d[0] ** 2
    starts = [np.linalg.lstsq(A, b, rcond=None)[0]]
    first = min(P.shape[0], 4)
    for a in range(first):
        for c in range(a + 1, first):
            base = P[c] - P[a]
            L = np.linalg.norm(base)
            if L < 1e-6:
                continue
            x = (d[a] ** 2 - d[c] ** 2 + L**2) / (2 * L)
            h = np.sqrt(max(d[a] ** 2 - x**2, 0.0))
            e = base / L
            nrm = np.array([-e[1], e[0]])
            starts += [P[a] + x * e + h * nrm, P[a] + x * e - h * nrm]
    x = np.array(starts)  # (S, 2)
    for _ in range(30):  # IRLS Gauss-Newton, Cauchy weights at 0.1 m, 2 x 2 normal equations
        diff = x[:, None, :] - P[None, :, :]
        rng = np.maximum(np.linalg.norm(diff, axis=2), _MIN_DISTANCE_M)
        r = d[None, :] - rng
        w = 1.0 / (1.0 + (r / 0.1) ** 2)
        J = -diff / rng[..., None]
        a11 = np.sum(w * J[..., 0] ** 2, axis=1) + 1e-9
        a12 = np.sum(w * J[..., 0] * J[..., 1], axis=1)
        a22 = np.sum(w * J[..., 1] ** 2, axis=1) + 1e-9
        g1 = np.sum(w * J[..., 0] * r, axis=1)
        g2 = np.sum(w * J[..., 1] * r, axis=1)
        det = a11 * a22 - a12**2
        det = np.where(np.abs(det) > 1e-18, det, np.inf)
        step = -np.column_stack([a22 * g1 - a12 * g2, a11 * g2 - a12 * g1]) / det[:, None]
        x = x + step
        if np.abs(step).max() < 1e-7:
            break
    r = d[None, :] - np.linalg.norm(x[:, None, :] - P[None, :, :], axis=2)
    cost = np.sum(np.log1p((r / 0.1) ** 2), axis=1)
    return x[int(np.argmin(cost))]


def _build_up(D: np.ndarray, linked: np.ndarray) -> np.ndarray:
    """Incremental multilateration in a local frame (Savvides, Han and Srivastava, "Dynamic
    fine-grained localization in ad-hoc networks of sensors", MobiCom 2001): the
    best-shaped linked triangle first, then, one at a time, the anchor with the most links
    to placed ones (>= 3) by robust trilateration. D, linked: (k, k) horizontal distances
    and which pairs are measured. Returns (k, 2), NaN where it could not be placed."""
    k = D.shape[0]
    Y = np.full((k, 2), np.nan)
    best, quality = None, 0.0
    ii, jj = np.nonzero(np.triu(linked, 1))
    for a, b in zip(ii, jj):
        common = np.flatnonzero(linked[a] & linked[b])
        if common.size == 0:
            continue
        dab, dac, dbc = D[a, b], D[a, common], D[b, common]
        s = 0.5 * (dab + dac + dbc)
        area = np.sqrt(np.maximum(s * (s - dab) * (s - dac) * (s - dbc), 0.0))
        q = area / np.maximum((dab + dac + dbc) ** 2, 1e-12)  # 0.048 for an equilateral triangle
        c = int(np.argmax(q))
        if q[c] > quality:
            best, quality = (int(a), int(b), int(common[c])), float(q[c])
    if best is None:
        return Y
    a, b, c = best
    Y[a] = (0.0, 0.0)
    Y[b] = (D[a, b], 0.0)
    x = (D[a, c] ** 2 - D[b, c] ** 2 + D[a, b] ** 2) / (2 * D[a, b])
    Y[c] = (x, np.sqrt(max(D[a, c] ** 2 - x**2, 0.0)))
    placed = np.zeros(k, dtype=bool)
    placed[[a, b, c]] = True
    while not placed.all():
        count = (linked[:, placed]).sum(axis=1)
        count[placed] = -1
        nxt = int(np.argmax(count))
        if count[nxt] < 3:
            break
        nb = np.flatnonzero(linked[nxt] & placed)
        Y[nxt] = _trilaterate_2d(Y[nb], D[nxt, nb])
        placed[nxt] = True
    return Y


def _fill_from(Y: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """``Y`` with its NaN rows taken from layout ``Z``, moved onto ``Y`` by the rigid
    motion (with mirror) that best fits the rows both have (Procrustes)."""
    missing = np.isnan(Y).any(axis=1)
    if not missing.any():
        return Y
    both = ~missing
    if both.sum() < 3:
        return Z.copy()
    A, B = Z[both], Y[both]
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    R = U @ Vt  # may include a reflection: layouts have no handedness yet
    out = Y.copy()
    out[missing] = (Z[missing] - ca) @ R + cb
    return out


def _articulation_points(adj: list[set[int]], *, removed: int) -> list[int]:
    """Articulation points of the graph ``adj`` without vertex ``removed`` (Hopcroft and
    Tarjan 1973, iterative depth-first search)."""
    k = len(adj)
    disc = [-1] * k
    low = [0] * k
    points = set()
    timer = 0
    for root in range(k):
        if root == removed or disc[root] >= 0:
            continue
        disc[root] = low[root] = timer
        timer += 1
        children = 0
        stack = [(root, -1, iter(adj[root]))]
        while stack:
            node, parent, it = stack[-1]
            advanced = False
            for nxt in it:
                if nxt == removed or nxt == parent:
                    continue
                if disc[nxt] < 0:
                    disc[nxt] = low[nxt] = timer
                    timer += 1
                    if node == root:
                        children += 1
                    stack.append((nxt, node, iter(adj[nxt])))
                    advanced = True
                    break
                low[node] = min(low[node], disc[nxt])
            if not advanced:
                stack.pop()
                if stack:
                    up = stack[-1][0]
                    low[up] = min(low[up], low[node])
                    if up != root and low[node] >= disc[up]:
                        points.add(up)
        if children > 1:
            points.add(root)
    return sorted(points)


def _components(adj: list[set[int]], *, removed: tuple[int, ...]) -> list[np.ndarray]:
    """Connected components of ``adj`` without the ``removed`` vertices."""
    seen = set(removed)
    parts = []
    for start in range(len(adj)):
        if start in seen:
            continue
        part, todo = [], [start]
        seen.add(start)
        while todo:
            node = todo.pop()
            part.append(node)
            for nxt in adj[node]:
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        parts.append(np.array(part, dtype=np.int64))
    return parts


# --------------------------------------------------------------------------- refinement


@dataclass
class _Problem:
    """The free coordinates of the active anchors and what constrains them."""

    pindex: np.ndarray  # (k, 3) int: parameter of each coordinate, p where fixed
    p: int
    li: np.ndarray  # (L,) local anchor indices of the links in the fit
    lj: np.ndarray
    d: np.ndarray
    w: np.ndarray  # 1 / sigma^2 of each link
    zi: np.ndarray  # anchors with a height prior
    zval: np.ndarray
    zw: np.ndarray


def _residuals(X: np.ndarray, pr: _Problem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    diff = X[pr.li] - X[pr.lj]
    rng = np.maximum(np.linalg.norm(diff, axis=1), _MIN_DISTANCE_M)
    return pr.d - rng, diff / rng[:, None], pr.zval - X[pr.zi, 2]


def _normal_equations(X: np.ndarray, pr: _Problem, w: np.ndarray):
    """``N = J^T W J`` and ``g = J^T W r`` over the free coordinates (fixed ones land in the
    dropped slot p), assembled in one bincount per matrix."""
    r, u, rz = _residuals(X, pr)
    p1 = pr.p + 1
    Pi, Pj = pr.pindex[pr.li], pr.pindex[pr.lj]  # (L, 3)
    wuu = w[:, None, None] * u[:, :, None] * u[:, None, :]
    rows = np.concatenate([Pi[:, :, None] + 0 * Pi[:, None, :], Pj[:, :, None] + 0 * Pj[:, None, :],
                           Pi[:, :, None] + 0 * Pj[:, None, :], Pj[:, :, None] + 0 * Pi[:, None, :]])
    cols = np.concatenate([0 * Pi[:, :, None] + Pi[:, None, :], 0 * Pj[:, :, None] + Pj[:, None, :],
                           0 * Pi[:, :, None] + Pj[:, None, :], 0 * Pj[:, :, None] + Pi[:, None, :]])
    vals = np.concatenate([wuu, wuu, -wuu, -wuu])
    N = np.bincount((rows * p1 + cols).ravel(), weights=vals.ravel(), minlength=p1 * p1).astype(float).reshape(p1, p1)
    wr = (w * r)[:, None] * u
    g = np.bincount(np.concatenate([Pi.ravel(), Pj.ravel()]), weights=np.concatenate([-wr.ravel(), wr.ravel()]),
                    minlength=p1).astype(float)
    pz = pr.pindex[pr.zi, 2]
    N[pz, pz] += pr.zw
    np.add.at(g, pz, -pr.zw * rz)
    return N[: pr.p, : pr.p], g[: pr.p], r, rz


def _cost(X: np.ndarray, pr: _Problem, w: np.ndarray) -> float:
    r, _, rz = _residuals(X, pr)
    return 0.5 * float(np.sum(w * r**2) + np.sum(pr.zw * rz**2))


def _update(X: np.ndarray, pr: _Problem, delta: np.ndarray) -> np.ndarray:
    flat = X.ravel().copy()
    free = np.flatnonzero(pr.pindex.ravel() < pr.p)
    flat[free] += delta[pr.pindex.ravel()[free]]
    return flat.reshape(X.shape)


def _lm(X: np.ndarray, pr: _Problem, w: np.ndarray, *, max_iterations: int = 100, tol_m: float = 1e-10):
    """Levenberg-Marquardt on ``1/2 sum w r^2`` (+ the height priors) with fixed weights."""
    lam = 1e-4
    cost = _cost(X, pr, w)
    if pr.p == 0:
        return X, cost, 0, True
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        N, g, _, _ = _normal_equations(X, pr, w)
        diag = np.maximum(np.diag(N), 1e-12 * max(np.max(np.diag(N)), 1e-300))
        improved = False
        while lam < 1e12:
            try:
                c = linalg.cho_factor(N + lam * np.diag(diag), check_finite=False)
                delta = linalg.cho_solve(c, -g, check_finite=False)
            except linalg.LinAlgError:
                lam *= 10
                continue
            X_new = _update(X, pr, delta)
            new = _cost(X_new, pr, w)
            if new <= cost:
                improved = True
                break
            lam *= 10
        if not improved:
            converged = True  # no descent direction left at this precision
            break
        step = float(np.max(np.abs(delta))) if delta.size else 0.0
        small = cost - new <= 1e-15 * max(cost, 1e-300)
        X, cost = X_new, new
        lam = max(lam / 10, 1e-12)
        if step < tol_m or small:
            converged = True
            break
    return X, cost, it, converged


def _robust_scale(z: np.ndarray) -> float:
    """Robust scale of whitened residuals, never below 1 (the a-priori sigma)."""
    return max(1.0, 1.4826 * float(np.median(np.abs(z)))) if z.size else 1.0


def _robust_weights(z: np.ndarray, s: float) -> np.ndarray:
    """IRLS weights of whitened residuals ``z`` (measured - modelled) at scale ``s``:
    Tukey's biweight (c = 4.685 s, 95 % efficiency) for links that measured long, as NLOS
    links do (their excess is positive), Cauchy's (c = 2.385 s) for links that measured
    short, which NLOS cannot explain, so a layout that shortens good links to fit NLOS
    ones pays for it."""
    long = z > 0
    t = z / (_TUKEY_C * s)
    tukey = np.where(np.abs(t) < 1.0, (1.0 - t**2) ** 2, 0.0)
    cauchy = 1.0 / (1.0 + (z / (_CAUCHY_C * s)) ** 2)
    return np.where(long, tukey, cauchy)


def _robust_cost(X: np.ndarray, pr: _Problem, s: float) -> float:
    """The objective whose IRLS weights are :func:`_robust_weights` (+ the height priors)."""
    r, _, rz = _residuals(X, pr)
    z = r * np.sqrt(pr.w)
    ct, cc = _TUKEY_C * s, _CAUCHY_C * s
    t2 = np.minimum((z / ct) ** 2, 1.0)
    tukey = ct**2 / 6.0 * (1.0 - (1.0 - t2) ** 3)
    cauchy = 0.5 * cc**2 * np.log1p((z / cc) ** 2)
    return float(np.sum(np.where(z > 0, tukey, cauchy)) + 0.5 * np.sum(pr.zw * rz**2))


def _irls(X: np.ndarray, pr: _Problem, *, outer: int = 40) -> tuple[np.ndarray, float, int]:
    """IRLS on :func:`_robust_weights` with graduated non-convexity: the scale s starts at
    the robust scale of the start's residuals and halves each round down to 1 (the
    a-priori sigma); re-estimating s from the residuals instead lets a compromise that
    spreads the outliers' error over every link keep a large scale and stay (Blake and
    Zisserman, "Visual Reconstruction", 1987). Returns the positions, the robust scale of
    the final residuals and the LM iterations taken."""
    iterations = 0
    prev = None
    r, _, _ = _residuals(X, pr)
    s = _robust_scale(r * np.sqrt(pr.w))
    for _ in range(outer):
        r, _, _ = _residuals(X, pr)
        rw = _robust_weights(r * np.sqrt(pr.w), s)
        X, _, it, _ = _lm(X, pr, pr.w * rw, max_iterations=20)
        iterations += it
        if s == 1.0 and prev is not None and np.max(np.abs(rw - prev)) < 1e-3:
            break
        prev = rw
        s = max(1.0, 0.5 * s)
    r, _, _ = _residuals(X, pr)
    return X, _robust_scale(r * np.sqrt(pr.w)), iterations


def _padded_inverse(N: np.ndarray) -> np.ndarray:
    """``N^-1`` with a zero row and column appended (the slot of fixed coordinates)."""
    p = N.shape[0]
    C = np.zeros((p + 1, p + 1))
    if p:
        try:
            C[:p, :p] = linalg.cho_solve(linalg.cho_factor(N, check_finite=False), np.eye(p), check_finite=False)
        except linalg.LinAlgError:
            C[:p, :p] = np.linalg.pinv(N, hermitian=True)
    return C


def _leverage(X: np.ndarray, pr: _Problem, C: np.ndarray, w: np.ndarray) -> np.ndarray:
    """h_l = w_l J_l C J_l^T of each link in the fit."""
    _, u, _ = _residuals(X, pr)
    Pi, Pj = pr.pindex[pr.li], pr.pindex[pr.lj]
    Cii = C[Pi[:, :, None], Pi[:, None, :]]
    Cjj = C[Pj[:, :, None], Pj[:, None, :]]
    Cij = C[Pi[:, :, None], Pj[:, None, :]]
    M = Cii + Cjj - Cij - np.swapaxes(Cij, 1, 2)
    return w * np.einsum("li,lij,lj->l", u, M, u)


# --------------------------------------------------------------------------- the entry


def calibrate_anchors(
    pairs: np.ndarray,
    distance_m: np.ndarray,
    *,
    n_anchors: int,
    pinned_m: np.ndarray,
    heights_m: np.ndarray | None = None,
    height_sigma_m: float = 0.05,
    side_hint_m: np.ndarray | None = None,
    rx_power_dbm: np.ndarray | None = None,
    fp_power_dbm: np.ndarray | None = None,
    power_threshold_db: float = DEFAULT_POWER_THRESHOLD_DB,
    range_sigma_m: float | None = None,
    link_sigma_floor_m: float = 0.0,
    nlos_sigma_m: float = 0.3,
    rejection_threshold: float = 4.0,
    anchor_ids: Sequence[str] | None = None,
) -> AnchorCalibration:
    """Every anchor's position from anchor-to-anchor range samples (see the module docstring
    for the method and its references).

    Parameters
    ----------
    pairs : (k, 2) int
        The two anchors (0..n_anchors-1) of each range sample, in either order.
    distance_m : (k,) float >= 0, finite
        Each sample's measured distance (m). Many samples per pair are expected.
    n_anchors : int
        Number of anchors; anchors without a sample get status NO_RANGES.
    pinned_m : (n, 3) float
        Trusted coordinates (m), NaN where a coordinate is free. At least an origin, an
        axis and a side in the floor plane (see "Pins and heights"), or three anchors.
    heights_m : (n,) float or None
        Known heights z (m) above the floor, NaN where unknown; they constrain z within
        ``height_sigma_m`` where no z is pinned.
    height_sigma_m : float > 0
        1-sigma of the known heights (m).
    side_hint_m : (n, 2) float or None
        Rough x, y of some anchors (NaN elsewhere), used only to pick the layout's mirror
        image when the pins leave it open.
    rx_power_dbm, fp_power_dbm : (k,) float or None
        Each sample's total and first-path power (NaN where not reported).
    power_threshold_db : float
        ``rx - fp`` above this marks a sample NLOS (default 4 dB, as ``nlos_from_power``).
    range_sigma_m : float > 0 or None
        One sample's LOS noise (m); None pools it from the within-link spread (0.05 m when
        there are fewer than 10 degrees of freedom to pool).
    link_sigma_floor_m : float >= 0
        The part of a link's error that averaging cannot remove (antenna delay, static
        multipath), added in quadrature to ``sigma / sqrt(n)``; it keeps a link with many
        samples from outweighing the rest. The variance factor absorbs a uniform excess.
    nlos_sigma_m : float > 0
        1-sigma given to an NLOS link that has to be kept (its anchors have too few others).
    rejection_threshold : float > 0
        Standardised residual above which a link is rejected (default 4).
    anchor_ids : sequence of n str or None
        Names for the messages (default ``#i``).

    Returns
    -------
    AnchorCalibration
        Anchors that cannot be placed carry a status (TOO_FEW_LINKS, NOT_RIGID,
        NO_RANGES); that is not an exception.

    Raises
    ------
    CalibrationError (a ValueError)
        Malformed arrays; too few pins or pins that do not fix the frame or its mirror
        (``problem="pins"``); an anchor with fewer links than :func:`links_needed`
        (``"links"``, naming it and its links); nothing fixing the heights, or a solved
        height the geometry does not observe (``"heights"``).
    """
    n = int(n_anchors)
    if n < 1:
        raise CalibrationError("input", f"Expected n_anchors >= 1, got {n_anchors}")
    if anchor_ids is not None and len(anchor_ids) != n:
        raise CalibrationError("input", f"Expected {n} anchor_ids, got {len(anchor_ids)}")
    P = np.asarray(pairs)
    if P.ndim != 2 or P.shape[1] != 2 or P.shape[0] < 1:
        raise CalibrationError("input", f"Expected pairs of shape (k, 2) with k >= 1, got {P.shape}")
    if not np.issubdtype(P.dtype, np.integer):
        raise CalibrationError("input", f"Expected integer anchor indices in pairs, got {P.dtype}")
    if P.min() < 0 or P.max() >= n:
        bad = int(P.max()) if P.max() >= n else int(P.min())
        raise CalibrationError("input", f"pairs holds anchor index {bad}, but n_anchors = {n}")
    if (P[:, 0] == P[:, 1]).any():
        k = int(np.flatnonzero(P[:, 0] == P[:, 1])[0])
        raise CalibrationError("input", f"sample {k} ranges anchor {_name(int(P[k, 0]), anchor_ids)} to itself")
    k = P.shape[0]
    d = _as_float(distance_m, (k,), "distance_m", allow_nan=False)
    if (d < 0).any():
        raise CalibrationError("input", f"Expected distance_m >= 0, got minimum {d.min()}")
    pins = _as_float(pinned_m, (n, 3), "pinned_m")
    heights = np.full(n, np.nan) if heights_m is None else _as_float(heights_m, (n,), "heights_m")
    hints = np.full((n, 2), np.nan) if side_hint_m is None else _as_float(side_hint_m, (n, 2), "side_hint_m")
    rx = np.full(k, np.nan) if rx_power_dbm is None else _as_float(rx_power_dbm, (k,), "rx_power_dbm")
    fp = np.full(k, np.nan) if fp_power_dbm is None else _as_float(fp_power_dbm, (k,), "fp_power_dbm")
    height_sigma = _positive(height_sigma_m, "height_sigma_m")
    floor_sigma = _positive(link_sigma_floor_m, "link_sigma_floor_m", zero=True)
    nlos_sigma = _positive(nlos_sigma_m, "nlos_sigma_m")
    threshold = _positive(rejection_threshold, "rejection_threshold")
    given_sigma = None if range_sigma_m is None else _positive(range_sigma_m, "range_sigma_m")
    if not np.isfinite(float(power_threshold_db)):
        raise CalibrationError("input", f"Expected a finite power_threshold_db, got {power_threshold_db}")

    links = _build_links(P.astype(np.int64), d, rx, fp, n_anchors=n, power_threshold_db=float(power_threshold_db),
                         range_sigma_m=given_sigma, link_sigma_floor_m=floor_sigma)
    return _Calibration(links, n=n, pins=pins, heights=heights, height_sigma=height_sigma, hints=hints,
                        nlos_sigma=nlos_sigma, threshold=threshold, ids=anchor_ids).run()


class _Calibration:
    """The stages of :func:`calibrate_anchors` over validated input."""

    def __init__(self, links: _Links, *, n, pins, heights, height_sigma, hints, nlos_sigma, threshold, ids):
        self.links, self.n, self.pins, self.heights = links, n, pins, heights
        self.height_sigma, self.hints, self.nlos_sigma, self.threshold, self.ids = (
            height_sigma, hints, nlos_sigma, threshold, ids)
        L = links.pairs.shape[0]
        self.link_status = np.full(L, LinkStatus.UNUSED, dtype=np.int8)
        self.status = np.full(n, AnchorStatus.NO_RANGES, dtype=np.int8)
        self.iterations = 0
        pinned = np.isfinite(pins)
        self.z_known = pinned[:, 2] | np.isfinite(heights)
        # Free coordinates: x and y unless pinned; z unless pinned or its height is known.
        self.free_count = (~pinned[:, 0]).astype(int) + (~pinned[:, 1]) + (~self.z_known)
        self.fully_pinned = pinned.all(axis=1)
        # Known heights the ranges cannot observe (level links) are held at their value.
        self.z_held = np.zeros(n, dtype=bool)
        self.d = links.distance_m.copy()  # the distances fitted (kept NLOS links corrected)
        self.kept_nlos = np.zeros(L, dtype=bool)
        self.suffices = np.zeros(n, dtype=bool)
        self.nlos_excess = (np.nan, np.nan)

    # ----------------------------------------------------------------- checks

    def _degree(self, mask: np.ndarray, active: np.ndarray) -> np.ndarray:
        pr = self.links.pairs[mask]
        both = active[pr[:, 0]] & active[pr[:, 1]]
        return np.bincount(pr[both].ravel(), minlength=self.n)

    def _check_links(self, active: np.ndarray) -> None:
        degree = self._degree(np.ones(self.links.pairs.shape[0], bool), active)
        need = links_needed(self.free_count)
        short = np.flatnonzero(active & (degree < need))
        if short.size:
            parts = []
            for a in short:
                pr = self.links.pairs[(self.links.pairs == a).any(axis=1)]
                others = [int(b) for b in pr.ravel() if b != a and active[b]]
                to = f" (to {_names(others, self.ids)})" if others else ""
                count = int(degree[a])
                parts.append(f"anchor {_name(int(a), self.ids)} has {count} link{'s' * int(count != 1)}{to}, "
                             f"needs at least {need[a]}")
            raise CalibrationError(
                "links",
                "too few links to place every anchor: " + "; ".join(parts)
                + " (ranges to that many other anchors; or leave the anchor out)",
                anchors=short,
            )

    # ----------------------------------------------------------------- stages

    def run(self) -> AnchorCalibration:
        n, links = self.n, self.links
        in_ranges = np.zeros(n, dtype=bool)
        in_ranges[links.pairs.ravel()] = True
        self._check_links(in_ranges)

        # The connected part of the network that holds the most pinned coordinates.
        L = links.pairs.shape[0]
        graph = coo_matrix((np.ones(L), (links.pairs[:, 0], links.pairs[:, 1])), shape=(n, n))
        _, comp = connected_components(graph, directed=False)
        pinned_count = np.bincount(comp, weights=np.isfinite(self.pins[:, :2]).sum(axis=1) * in_ranges,
                                   minlength=comp.max() + 1)
        main = int(np.argmax(pinned_count))
        active = in_ranges & (comp == main)
        self.status[in_ranges & ~active] = AnchorStatus.NOT_RIGID
        self._check_frame(active)

        # The rough layout uses every link, NLOS ones down-weighted: their excess is small
        # beside what they tell about which side of its neighbours an anchor is on.
        nlos = links.nlos_power | links.nlos_spread
        inside = active[links.pairs[:, 0]] & active[links.pairs[:, 1]]
        self.fit = inside.copy()
        self.sigma = np.where(nlos, np.hypot(links.sigma_m, self.nlos_sigma), links.sigma_m)
        X = self._initial(active)

        # Then NLOS links leave the fit wherever both of their anchors are placed without
        # them: enough other links, not all to anchors on one line.
        need = links_needed(self.free_count)
        good = ~nlos & inside
        degree = self._degree(good, active)
        self.sigma = links.sigma_m.copy()
        suffices = active & (degree >= need)
        for a in np.flatnonzero(suffices & (self.free_count >= 2) & ~np.isfinite(self.pins[:, :2]).any(axis=1)):
            if self._flip_ambiguous(X, a, good):
                suffices[a] = False
        keep_nlos = nlos & inside & ~(suffices[links.pairs[:, 0]] & suffices[links.pairs[:, 1]])
        # Nor where dropping them leaves part of the network free to swing (a hinge).
        act = np.flatnonzero(active)
        self.sigma = np.where(keep_nlos, np.hypot(links.sigma_m, self.nlos_sigma), links.sigma_m)
        pr = self._problem(X, active, good | keep_nlos)
        swinging = np.zeros(n, dtype=bool)
        swinging[act[self._null_moves(_normal_equations(X[act], pr, pr.w)[0], pr).any(axis=1)]] = True
        suffices &= ~swinging
        keep_nlos |= nlos & inside & (swinging[links.pairs[:, 0]] | swinging[links.pairs[:, 1]])
        self.fit = good | keep_nlos
        self.kept_nlos = keep_nlos
        self.suffices = suffices
        self.sigma = np.where(keep_nlos, np.hypot(links.sigma_m, self.nlos_sigma), links.sigma_m)
        self.link_status[inside & links.nlos_power & ~keep_nlos] = LinkStatus.NLOS_POWER
        self.link_status[inside & links.nlos_spread & ~keep_nlos] = LinkStatus.NLOS_SPREAD

        # Known heights that the links barely see (under a tenth of the prior's information)
        # are held at their value: second-order pulls would move them on noise.
        z_info, _ = self._level_information(X, active, self.fit)
        self.z_held = (active & np.isfinite(self.heights) & ~np.isfinite(self.pins[:, 2])
                       & (z_info < 0.1 / self.height_sigma**2))
        X = X.copy()
        X[self.z_held, 2] = self.heights[self.z_held]
        return self._refine(X, active)

    def _flip_ambiguous(self, X: np.ndarray, a: int, fit: np.ndarray, scale: float = 1.0, *, dims: int = 2) -> bool:
        """Could anchor ``a`` sit mirrored across the line (``dims=2``, in the floor plane)
        or plane (``dims=3``) of its neighbours (the links in ``fit``) and fit them nearly
        as well? Two circles cross twice, and two spheres' circle pierces a plane twice:
        when every neighbour is on one line (plane), the ranges cannot tell the sides
        apart. A mirror image closer than 3 sigma across is left to the covariance."""
        pr = self.links.pairs
        sel = fit & (pr == a).any(axis=1)
        other = np.where(pr[sel, 0] == a, pr[sel, 1], pr[sel, 0])
        if other.size < dims:
            return True
        Q, d, w = X[other], self.d[sel], 1.0 / self.sigma[sel] ** 2
        c = Q[:, :dims].mean(axis=0)
        _, _, Vt = np.linalg.svd(Q[:, :dims] - c)
        normal = Vt[dims - 1]
        p = X[a].copy()
        off = float((p[:dims] - c) @ normal)
        diff = p - Q
        u = diff / np.maximum(np.linalg.norm(diff, axis=1), _MIN_DISTANCE_M)[:, None]
        F = (u[:, :dims].T * w) @ u[:, :dims]
        try:
            sigma_normal = float(np.sqrt(normal @ np.linalg.inv(F) @ normal))
        except np.linalg.LinAlgError:
            return True
        if not np.isfinite(sigma_normal):
            return True
        if 2.0 * abs(off) <= 3.0 * sigma_normal:
            return False

        def cost(q):
            return float(np.sum(w * (d - np.linalg.norm(q - Q, axis=1)) ** 2))

        m = p.copy()
        m[:dims] = p[:dims] - 2.0 * off * normal
        for _ in range(20):  # Gauss-Newton on the mirror side (z held in 2D)
            diff = m - Q
            rng = np.maximum(np.linalg.norm(diff, axis=1), _MIN_DISTANCE_M)
            J = -diff[:, :dims] / rng[:, None]
            r = d - rng
            step = np.linalg.lstsq((J.T * w) @ J, -(J.T * w) @ r, rcond=None)[0]
            m[:dims] += step
            if np.abs(step).max() < 1e-9:
                break
        # Gauss-Newton may slide back to p: then the mirror side holds no second minimum.
        distinct = float(np.linalg.norm(m[:dims] - p[:dims])) > abs(off)
        return distinct and cost(m) - cost(p) < _FLIP_MARGIN * scale**2

    def _check_frame(self, active: np.ndarray) -> None:
        pinned_xy = np.isfinite(self.pins[:, :2]) & active[:, None]
        count = int(pinned_xy.sum())
        holders = np.flatnonzero(pinned_xy.any(axis=1))
        if count < 3:
            unlinked = np.flatnonzero(np.isfinite(self.pins[:, :2]).any(axis=1) & ~active)
            extra = (f"; pinned {_names(unlinked, self.ids)} ha{'s' if unlinked.size == 1 else 've'} no ranges "
                     "to the calibrated anchors") if unlinked.size else ""
            raise CalibrationError(
                "pins",
                f"too few pins: {count} pinned coordinate{'s' * int(count != 1)} in the floor plane "
                f"({_names(holders, self.ids) or 'none'}); the frame needs at least an origin (x and y of one "
                f"anchor), an axis (x or y of a second) and a side (a third anchor, or a side hint){extra}",
                anchors=holders,
            )
        if not (self.z_known & active).any():
            raise CalibrationError(
                "heights",
                "nothing fixes the heights: give the known mount height of at least one anchor (most are "
                "near-coplanar, so give every one you know) or pin a z",
            )

    def _initial(self, active: np.ndarray) -> np.ndarray:
        """Initial positions of every anchor (n, 3), NaN outside ``active``, in the site's frame."""
        links = self.links
        act = np.flatnonzero(active)
        local = np.full(self.n, -1)
        local[act] = np.arange(act.size)
        k = act.size
        z0 = np.where(np.isfinite(self.pins[:, 2]), self.pins[:, 2], self.heights)
        z_fill = float(np.nanmedian(z0[act])) if np.isfinite(z0[act]).any() else 0.0
        z_init = np.where(np.isfinite(z0), z0, z_fill)

        # Horizontal distances of the links (known height differences removed).
        use = self.fit.copy()
        pr = links.pairs
        dz = z_init[pr[:, 0]] - z_init[pr[:, 1]]
        dh = np.sqrt(np.maximum(links.distance_m**2 - dz**2, 0.0))
        # Connected by the fit's links? If not, let every link in for the layout alone.
        g = coo_matrix((np.ones(use.sum()), (local[pr[use, 0]], local[pr[use, 1]])), shape=(k, k))
        if connected_components(g, directed=False)[0] > 1:
            use = active[pr[:, 0]] & active[pr[:, 1]]
        li, lj = local[pr[use, 0]], local[pr[use, 1]]
        D = np.zeros((k, k))
        W = np.zeros((k, k))
        D[li, lj] = D[lj, li] = dh[use]
        W[li, lj] = W[lj, li] = 1.0
        graph = coo_matrix((np.maximum(dh[use], 1e-6), (li, lj)), shape=(k, k))
        Dc = shortest_path(graph.tocsr(), directed=False)

        Y_mds = _smacof(_classical_mds_2d(Dc), D, W)
        Y_build = _build_up(D, W > 0)
        Y_build = _fill_from(Y_build, Y_mds)

        pins_xy = self.pins[act, :2]
        holders = act[np.isfinite(pins_xy).any(axis=1)]

        def placed(moved: np.ndarray) -> np.ndarray:
            X = np.full((self.n, 3), np.nan)
            X[act, :2] = moved
            X[act, 2] = z_init[act]
            X[act] = np.where(np.isfinite(self.pins[act]), self.pins[act], X[act])
            return self._free_heights(X, active)

        def robust(X: np.ndarray) -> tuple[np.ndarray, float, _Problem]:
            pr_ = self._problem(X, active, self.fit)
            Xl, s, it = _irls(X[act], pr_)
            self.iterations += it
            X = X.copy()
            X[act] = Xl
            return X, s, pr_

        # Both layouts, both mirror images, each refined robustly; the lowest cost wins
        # (costs compared at one scale, the best fit's).
        fits = []
        for Y in (Y_mds, Y_build):
            for mirror in (1, -1):
                moved, _, J = _alignments(Y, pins_xy, mirror)[0]
                sv = np.linalg.svd(J, compute_uv=False)
                if sv.size < 3 or sv[-1] < 1e-6 * max(sv[0], 1.0):
                    raise CalibrationError(
                        "pins",
                        f"the pins do not fix the frame: the pinned coordinates of {_names(holders, self.ids)} "
                        "leave a translation or rotation of the floor plane open; pin x and y of one anchor (the "
                        "origin) and x or y of another anchor away from it (the axis)",
                        anchors=holders,
                    )
                fits.append(robust(placed(moved)))
        s = min(f[1] for f in fits)
        best = min(fits, key=lambda f: _robust_cost(f[0][act], f[2], s))[0]

        # Do the pins fix the layout? Not if it can be moved onto them another way too: its
        # mirror image (pinned points on one line), or a half-turn (an axis given by one
        # coordinate of one anchor).
        Yb = best[act, :2]
        others = [moved for mirror in (1, -1) for moved, misfit, _ in _alignments(Yb, pins_xy, mirror)
                  if misfit < _FRAME_TOLERANCE_M and np.abs(moved - Yb).max() > _FRAME_TOLERANCE_M]
        if not others:
            return best
        hinted = act[np.isfinite(self.hints[act]).all(axis=1)]
        if hinted.size == 0:
            raise CalibrationError(
                "pins",
                f"the pins leave the layout's mirror image open: the pinned coordinates of "
                f"{_names(holders, self.ids)} hold the layout {len(others) + 1} ways (mirrored across their line, "
                "or turned half round when one coordinate gives the axis); pin a third anchor off their line, or "
                "give a side (a rough position of an anchor away from the pinned ones picks the way)",
                anchors=holders,
            )
        candidates = [best] + [robust(placed(moved))[0] for moved in others]
        miss = np.array([np.sqrt(np.mean(np.sum((X[hinted, :2] - self.hints[hinted]) ** 2, axis=1)))
                         for X in candidates])
        order = np.argsort(miss)
        if miss[order[1]] < max(2.0 * miss[order[0]], miss[order[0]] + 0.5):
            raise CalibrationError(
                "pins",
                f"the side given ({_names(hinted, self.ids)}) does not pick one of the {len(candidates)} ways the "
                f"pins hold the layout (it is {miss[order[0]]:.2f} m from one and {miss[order[1]]:.2f} m from "
                "another): give the rough position of an anchor away from the pinned ones and from their line",
                anchors=hinted,
            )
        return candidates[order[0]]

    def _free_heights(self, X: np.ndarray, active: np.ndarray) -> np.ndarray:
        """Start each unknown height at the best of a 1D grid over its links (a height
        exactly in its neighbours' plane has no gradient)."""
        free = np.flatnonzero(active & ~self.z_known)
        if free.size == 0:
            return X
        X = X.copy()
        known = X[active & self.z_known, 2]
        grid = np.arange(known.min() - 10.0, known.max() + 10.0 + 1e-9, 0.05)
        grid = grid[grid >= 0.0] if (grid >= 0.0).any() else grid
        pr = self.links.pairs
        for a in free:
            sel = self.fit & (pr == a).any(axis=1)
            other = np.where(pr[sel, 0] == a, pr[sel, 1], pr[sel, 0])
            dh = np.linalg.norm(X[other, :2] - X[a, :2], axis=1)
            pred = np.sqrt(dh[None, :] ** 2 + (grid[:, None] - X[other, 2][None, :]) ** 2)
            cost = np.sum((pred - self.d[sel][None, :]) ** 2 / self.sigma[sel] ** 2, axis=1)
            X[a, 2] = grid[int(np.argmin(cost))]
        return X

    def _problem(self, X: np.ndarray, active: np.ndarray, fit: np.ndarray) -> _Problem:
        act = np.flatnonzero(active)
        local = np.full(self.n, -1)
        local[act] = np.arange(act.size)
        free = ~np.isfinite(self.pins[act])
        free[:, 2] &= ~self.z_held[act]
        p = int(free.sum())
        pindex = np.full((act.size, 3), p, dtype=np.int64)
        pindex[free] = np.arange(p)
        pr = self.links.pairs[fit]
        zsel = act[np.isfinite(self.heights[act]) & free[:, 2]]
        return _Problem(
            pindex=pindex, p=p, li=local[pr[:, 0]], lj=local[pr[:, 1]], d=self.d[fit],
            w=1.0 / self.sigma[fit] ** 2, zi=local[zsel], zval=self.heights[zsel],
            zw=np.full(zsel.size, 1.0 / self.height_sigma**2),
        )

    def _snoop(self, X: np.ndarray, active: np.ndarray, fit: np.ndarray, *, robust: bool):
        """Fit, then reject links and drop anchors until every link fits and every anchor
        is placed rigidly. Returns (X, active, fit, converged)."""
        links = self.links
        robust_done = not robust
        converged = False
        while True:
            act = np.flatnonzero(active)
            pr = self._problem(X, active, fit)
            Xl = X[act]
            if not robust_done:
                # Links far off the robust fit leave before any least-squares compromise.
                Xl, s, it = _irls(Xl, pr)
                self.iterations += it
                robust_done = True
                X = X.copy()
                X[act] = Xl
                r, _, _ = _residuals(Xl, pr)
                far = np.abs(r * np.sqrt(pr.w)) > self.threshold * s
                if far.any():
                    idx = np.flatnonzero(fit)[far]
                    fit[idx] = False
                    self.link_status[idx] = LinkStatus.RESIDUAL
                    active, fit = self._drop(np.zeros(0, dtype=np.int64), AnchorStatus.TOO_FEW_LINKS, active, fit, X)
                    continue
            Xl, _, it, converged = _lm(Xl, pr, pr.w)
            self.iterations += it
            X = X.copy()
            X[act] = Xl
            N, _, r, _ = _normal_equations(Xl, pr, pr.w)
            C = _padded_inverse(N)

            # Directions nothing observes: anchors that are not rigidly placed.
            flexible = self._flexible(N, pr, act)
            if flexible.size:
                active, fit = self._drop(flexible, AnchorStatus.NOT_RIGID, active, fit, X)
                continue

            # Data snooping: reject the locally worst links above the threshold.
            h = np.clip(_leverage(Xl, pr, C, pr.w), 0.0, 1.0 - 1e-9)
            z = r * np.sqrt(pr.w)
            s = _robust_scale(z)
            u = np.abs(z) / (s * np.sqrt(1.0 - h))
            idx = np.flatnonzero(fit)
            over = u > self.threshold
            if over.any():
                worst = np.zeros(self.n)
                ends = links.pairs[idx]
                np.maximum.at(worst, ends[:, 0], u)
                np.maximum.at(worst, ends[:, 1], u)
                pick = over & (u >= worst[ends[:, 0]]) & (u >= worst[ends[:, 1]])
                if not pick.any():
                    pick = u == u.max()
                fit[idx[pick]] = False
                self.link_status[idx[pick]] = LinkStatus.RESIDUAL
                active, fit = self._drop(np.zeros(0, dtype=np.int64), AnchorStatus.TOO_FEW_LINKS, active, fit, X)
                continue

            # Anchors whose remaining links all run to anchors on one line could sit mirrored.
            free_xy = act[(self.free_count[act] >= 2) & ~np.isfinite(self.pins[act, :2]).any(axis=1)]
            flipped = np.array([a for a in free_xy if self._flip_ambiguous(X, a, fit, s)], dtype=np.int64)
            if flipped.size:
                active, fit = self._drop(flipped, AnchorStatus.NOT_RIGID, active, fit, X)
                continue

            # Parts of the network that fit the ranges as well elsewhere: not globally rigid.
            sigma = np.sqrt(np.maximum(np.trace(C[pr.pindex[:, :, None], pr.pindex[:, None, :]], axis1=1, axis2=2),
                                       0.0)) * s
            loose = self._not_globally_rigid(X, active, fit, pr, N, h, sigma)
            if loose.size:
                active, fit = self._drop(loose, AnchorStatus.NOT_RIGID, active, fit, X)
                continue
            return X, active, fit, converged

    def _nlos_excess(self, X: np.ndarray, active: np.ndarray, fit: np.ndarray) -> tuple[float, float] | None:
        """Mean and spread of the NLOS excess, measured on the dropped NLOS links between
        anchors that their other links place (None below 5 such links)."""
        pr = self.links.pairs
        clean = active & self.suffices
        calib = (np.isin(self.link_status, (LinkStatus.NLOS_POWER, LinkStatus.NLOS_SPREAD))
                 & clean[pr[:, 0]] & clean[pr[:, 1]])
        if calib.sum() < 5:
            return None
        excess = self.links.distance_m[calib] - np.linalg.norm(X[pr[calib, 0]] - X[pr[calib, 1]], axis=1)
        med = float(np.median(excess))
        spread = 1.4826 * float(np.median(np.abs(excess - med)))
        inlier = np.abs(excess - med) <= 4.0 * max(spread, 1e-3)
        return float(np.mean(excess[inlier])), float(np.std(excess[inlier]))

    def _refine(self, X: np.ndarray, active: np.ndarray) -> AnchorCalibration:
        links = self.links
        X, active, fit, converged = self._snoop(X, active, self.fit.copy(), robust=True)
        # NLOS links that had to stay: correct them by the excess the other NLOS links show
        # and give them its spread, then fit again.
        if (fit & self.kept_nlos).any() and (model := self._nlos_excess(X, active, fit)) is not None:
            self.nlos_excess = model
            mean, spread = model
            self.d = np.where(self.kept_nlos, links.distance_m - mean, links.distance_m)
            self.sigma = np.where(self.kept_nlos, np.hypot(links.sigma_m, spread), links.sigma_m)
            X, active, fit, converged = self._snoop(X, active, fit, robust=False)

        # Final statistics.
        act = np.flatnonzero(active)
        pr = self._problem(X, active, fit)
        Xl = X[act]
        N, _, r, rz = _normal_equations(Xl, pr, pr.w)
        C = _padded_inverse(N)
        ss = float(np.sum(pr.w * r**2) + np.sum(pr.zw * rz**2))
        dof = int(r.size + rz.size - pr.p)
        factor = float(variance_factor(np.array([ss]), np.array([dof]), range_sigma_m=1.0)[0])
        cov = np.full((self.n, 3, 3), np.nan)
        blocks = C[pr.pindex[:, :, None], pr.pindex[:, None, :]] * factor
        cov[act] = blocks
        cov[self.z_held & active, 2, 2] = self.height_sigma**2  # the prior's, which alone holds them
        self.status[act] = np.where(self.fully_pinned[act], AnchorStatus.PINNED, AnchorStatus.PLACED)

        # A solved height that nothing observes is missing input, not a position.
        blind = self._blind_heights(X, active, fit, cov, factor)
        if blind.size:
            raise CalibrationError(
                "heights",
                f"the heights of {_names(blind, self.ids)} are not observable from these ranges (their links "
                "run nearly level): give their mount heights or pin their z",
                anchors=blind,
            )

        self.link_status[fit] = LinkStatus.USED
        position = np.where(np.isin(self.status, (AnchorStatus.PLACED, AnchorStatus.PINNED))[:, None], X, np.nan)
        pi, pj = links.pairs[:, 0], links.pairs[:, 1]
        residual = links.distance_m - np.linalg.norm(position[pi] - position[pj], axis=1)
        sigma = np.sqrt(np.maximum(np.trace(cov, axis1=1, axis2=2), 0.0))
        used_r = (self.d - np.linalg.norm(position[pi] - position[pj], axis=1))[fit]
        return AnchorCalibration(
            position_m=position,
            covariance_m2=cov,
            sigma_m=sigma,
            status=self.status.copy(),
            links_used=np.bincount(links.pairs[fit].ravel(), minlength=self.n).astype(np.int64),
            link_pairs=links.pairs.copy(),
            link_distance_m=links.distance_m.copy(),
            link_samples=links.n_samples.copy(),
            link_sigma_m=self.sigma.copy(),
            link_residual_m=residual,
            link_status=self.link_status.copy(),
            link_nlos_power=links.nlos_power.copy(),
            rmse_m=float(np.sqrt(np.mean(used_r**2))) if used_r.size else float("nan"),
            variance_factor=factor,
            range_sigma_m=links.range_sigma_m,
            dof=dof,
            iterations=self.iterations,
            converged=bool(converged),
            nlos_excess_m=self.nlos_excess[0],
            nlos_excess_sigma_m=self.nlos_excess[1],
        )

    def _level_information(self, X: np.ndarray, active: np.ndarray, fit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,) information on z and (n,) mean information on x, y that each anchor's links
        carry in the most level configuration the known heights allow: every height moved
        towards a common level m (the median pinned z, else the median known height) by up
        to 3 of its sigmas (pinned z stay; unknown heights reach m). Ranges between anchors
        at one height say nothing on z to first order (a distance depends on dz^2), so
        only height differences the heights are sure of make z observable."""
        known_z = np.where(np.isfinite(self.pins[:, 2]), self.pins[:, 2], self.heights)
        pinned_z = np.isfinite(self.pins[:, 2]) & active
        known = self.z_known & active
        m = float(np.median(known_z[pinned_z] if pinned_z.any() else known_z[known])) if known.any() else 0.0
        slack = np.where(pinned_z, 0.0, np.where(np.isfinite(self.heights), 3.0 * self.height_sigma, np.inf))
        delta = np.where(known, known_z - m, 0.0)
        flat = X.copy()
        flat[:, 2] = m + np.sign(delta) * np.maximum(np.abs(delta) - slack, 0.0)
        pr = self.links.pairs[fit]
        diff = flat[pr[:, 0]] - flat[pr[:, 1]]
        u2 = (diff / np.maximum(np.linalg.norm(diff, axis=1), _MIN_DISTANCE_M)[:, None]) ** 2
        w = 1.0 / self.sigma[fit] ** 2
        ends = np.concatenate([pr[:, 0], pr[:, 1]])
        z_info = np.bincount(ends, weights=np.tile(w * u2[:, 2], 2), minlength=self.n)
        xy_info = np.bincount(ends, weights=np.tile(w * 0.5 * (u2[:, 0] + u2[:, 1]), 2), minlength=self.n)
        return z_info, xy_info

    def _blind_heights(self, X: np.ndarray, active: np.ndarray, fit: np.ndarray, cov: np.ndarray,
                       factor: float) -> np.ndarray:
        """Anchors whose height is solved but not observed: ranges between anchors at one
        height carry no first-order information on z (d depends on dz^2), so a solved z
        must be observable with the unknown heights laid flat at the known ones' median,
        be within ``_MAX_FREE_HEIGHT_SIGMA_M``, and not fit as well mirrored across its
        neighbours' plane."""
        act = np.flatnonzero(active)
        free_z = act[~self.z_known[act]]
        if free_z.size == 0:
            return free_z
        z_info, xy_info = self._level_information(X, active, fit)
        flat_blind = z_info[free_z] <= 1e-6 * xy_info[free_z]
        sz = np.sqrt(np.maximum(cov[free_z, 2, 2], 0.0))
        mirrored = np.array([self._flip_ambiguous(X, a, fit, np.sqrt(factor), dims=3) for a in free_z])
        return free_z[flat_blind | ~(sz <= _MAX_FREE_HEIGHT_SIGMA_M) | mirrored]

    def _drop(self, anchors: np.ndarray, status: AnchorStatus, active: np.ndarray, fit: np.ndarray,
              X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Take ``anchors`` out with ``status``, then every anchor left with fewer links
        than it needs (TOO_FEW_LINKS), until none is; ``X`` rows become NaN."""
        need = links_needed(self.free_count)
        pr = self.links.pairs
        active = active.copy()
        while True:
            self.status[anchors] = status
            active[anchors] = False
            X[anchors] = np.nan
            fit = fit & active[pr[:, 0]] & active[pr[:, 1]]
            anchors = np.flatnonzero(active & (self._degree(fit, active) < need))
            status = AnchorStatus.TOO_FEW_LINKS
            if anchors.size == 0:
                return active, fit

    def _not_globally_rigid(self, X, active, fit, pr: _Problem, N, h, sigma) -> np.ndarray:
        """Anchors (global indices) that another placement fits as well. In the plane a
        generic network has one realisation iff it is 3-connected and redundantly rigid
        (Jackson and Jordan, "Connected rigidity matroids and unique realizations of
        graphs", J. Comb. Theory B 94, 2005); the pinned anchors count as one rigid body.
        So: (1) a part that two anchors cut off from the pinned ones can be reflected
        across their line, every range kept; it is ambiguous where that moves an anchor by
        more than 3 sigma. (2) A part that one link alone holds rigid (leverage 1) can
        swing to another place that fits that link too."""
        act = np.flatnonzero(active)
        k = act.size
        local = np.full(self.n, -1)
        local[act] = np.arange(k)
        ends = local[self.links.pairs[fit]]
        pinned = np.isfinite(self.pins[act, :2]).all(axis=1)
        adj: list[set[int]] = [set() for _ in range(k)]
        for a, b in ends:
            adj[a].add(int(b))
            adj[b].add(int(a))
        ground = np.flatnonzero(pinned)
        for a in ground:  # the pinned anchors are one rigid body
            adj[a].update(int(b) for b in ground if b != a)
        loose = np.zeros(k, dtype=bool)
        xy = X[act, :2]
        for u in range(k):
            for v in _articulation_points(adj, removed=u):
                if v < u:
                    continue
                line = xy[v] - xy[u]
                length = np.linalg.norm(line)
                if length < 1e-9:
                    continue
                e = line / length
                for part in _components(adj, removed=(u, v)):
                    if pinned[part].any():
                        continue
                    rel = xy[part] - xy[u]
                    off = rel @ np.array([-e[1], e[0]])
                    if (2.0 * np.abs(off) > 3.0 * sigma[part] + 1e-9).any():
                        loose[part] = True
        # (2) links whose leverage is 1: take each out, see what swings.
        critical = np.flatnonzero(h > 1.0 - 1e-6)
        for c in critical:
            keep = np.ones(pr.li.size, dtype=bool)
            keep[c] = False
            sub = _Problem(pindex=pr.pindex, p=pr.p, li=pr.li[keep], lj=pr.lj[keep], d=pr.d[keep], w=pr.w[keep],
                           zi=pr.zi, zval=pr.zval, zw=pr.zw)
            N_c, _, _, _ = _normal_equations(X[act], sub, sub.w)
            loose |= self._null_moves(N_c, sub)[:, :2].any(axis=1)
        return act[loose]

    def _null_moves(self, N: np.ndarray, pr: _Problem) -> np.ndarray:
        """(k, 3) bool: coordinates (of the active anchors, in ``pr``'s order) that a null
        direction of ``N`` moves."""
        moved = np.zeros(pr.pindex.shape, dtype=bool)
        if N.shape[0] == 0:
            return moved
        scale = np.sqrt(np.maximum(np.diag(N), 1e-300))
        vals, vecs = np.linalg.eigh(N / scale[:, None] / scale[None, :])
        null = vals < _NULL_EIGENVALUE * max(vals[-1], 1e-300)
        if not null.any():
            return moved
        weight = np.zeros(pr.p + 1)
        weight[: pr.p] = np.abs(vecs[:, null]).max(axis=1)
        return weight[pr.pindex] > 1e-3

    def _flexible(self, N: np.ndarray, pr: _Problem, act: np.ndarray) -> np.ndarray:
        """Anchors (global indices) that a null direction of ``N`` moves. A null direction
        through a height nothing fixes is missing input: that raises."""
        moved = self._null_moves(N, pr)
        blind = act[moved[:, 2] & ~self.z_known[act]]
        if blind.size:
            raise CalibrationError(
                "heights",
                f"the heights of {_names(blind, self.ids)} are not observable from these ranges (their links "
                "run nearly level): give their mount heights or pin their z",
                anchors=blind,
            )
        return act[moved.any(axis=1)]


# --------------------------------------------------------------------------- the bound


def calibration_crlb(
    position_m: np.ndarray,
    link_pairs: np.ndarray,
    link_sigma_m: np.ndarray,
    *,
    pinned: np.ndarray,
    height_sigma_m: np.ndarray | float | None = None,
) -> np.ndarray:
    """Cramer-Rao bound on the anchors' position covariance given the pinned coordinates.

    ``F = sum_l g_l g_l^T / sigma_l^2 (+ 1 / height_sigma^2 on each z with a known
    height)``, g_l the gradient of link l's distance w.r.t. the free coordinates (Patwari
    et al. 2003, eq. 7, with the known coordinates removed instead of reference nodes);
    the bound is ``F^-1``.

    Parameters
    ----------
    position_m : (n, 3) float, the true positions.
    link_pairs : (L, 2) int, the links measured.
    link_sigma_m : (L,) float > 0, each link's 1-sigma (``sigma / sqrt(n_samples)`` for n
        averaged samples of noise sigma).
    pinned : (n, 3) bool, coordinates that are known.
    height_sigma_m : float, (n,) float (NaN or inf = no prior) or None (no height priors)

    Returns
    -------
    covariance_m2 : (n, 3, 3) float, 0 in pinned rows and columns; inf on the diagonal
        where F is singular.
    """
    X = _as_float(position_m, np.shape(position_m), "position_m", allow_nan=False)
    if X.ndim != 2 or X.shape[1] != 3:
        raise CalibrationError("input", f"Expected position_m of shape (n, 3), got {X.shape}")
    n = X.shape[0]
    pairs = np.asarray(link_pairs, dtype=np.int64).reshape(-1, 2)
    sig = _as_float(link_sigma_m, (pairs.shape[0],), "link_sigma_m", allow_nan=False)
    fixed = np.asarray(pinned, dtype=bool)
    if fixed.shape != (n, 3):
        raise CalibrationError("input", f"Expected pinned of shape ({n}, 3), got {fixed.shape}")
    hs = np.full(n, np.inf) if height_sigma_m is None else np.broadcast_to(
        np.asarray(height_sigma_m, dtype=float), (n,)).copy()
    hs = np.where(np.isfinite(hs) & (hs > 0), hs, np.inf)
    free = ~fixed
    p = int(free.sum())
    pindex = np.full((n, 3), p, dtype=np.int64)
    pindex[free] = np.arange(p)
    zprior = np.flatnonzero(np.isfinite(hs) & free[:, 2])
    pr = _Problem(pindex=pindex, p=p, li=pairs[:, 0], lj=pairs[:, 1],
                  d=np.linalg.norm(X[pairs[:, 0]] - X[pairs[:, 1]], axis=1), w=1.0 / sig**2,
                  zi=zprior, zval=X[zprior, 2], zw=1.0 / hs[zprior] ** 2)
    N, _, _, _ = _normal_equations(X, pr, pr.w)
    vals = np.linalg.eigvalsh(N) if p else np.ones(1)
    cov = np.zeros((n, 3, 3))
    if p and vals[0] <= _NULL_EIGENVALUE * vals[-1]:
        cov[:] = 0.0
        for a in range(n):
            for c in range(3):
                if free[a, c]:
                    cov[a, c, c] = np.inf
        return cov
    C = _padded_inverse(N)
    return C[pindex[:, :, None], pindex[:, None, :]]
