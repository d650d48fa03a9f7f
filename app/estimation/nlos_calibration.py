"""A site's own rx - fp threshold, fitted without labels from the ranges it has seen.

The power rule ``rx_power_dbm - fp_power_dbm > 4 dB => NLOS`` (``nlos.nlos_from_power``) was
chosen on one radio in one flat. Another chip reports the gap with its own offset and scale,
dense multipath off metal raises and widens the LOS gap, and the rule then calls most LOS
ranges NLOS (a +3 dB offset: 51-82 % right on the simulated sites of
``app.simulation.nlos_sites``, against 92-97 % with the site's own threshold;
``bench/nlos_generalise.py``).

What does not move between sites is the shape: blocking only ever takes more from the first
path than from the total, so a site's gaps are a LOS peak with NLOS mass to its right.

1. The LOS peak: the lowest mode of a Gaussian kernel density of the gaps (bandwidth
   ``bandwidth_db``) holding at least ``min_peak`` of the highest density. Its left flank is
   (nearly) LOS only, so its spread is the half-normal MAD of the gaps below the mode
   (``sigma = 1.4826 median(mode - x)``) and its share twice the share below the mode.
2. A mixture refined by EM (Dempster, Laird and Rubin 1977): one LOS Gaussian and 1-4
   NLOS Gaussians (as many as BIC prefers: walls of different kinds and counts make NLOS
   bumps) whose means stay at least one LOS sigma above the LOS mean (NLOS only adds to
   the gap).
3. The threshold: where the LOS posterior first falls below 1/2 above the LOS mean (the
   maximum a posteriori decision under the fitted mixture).

It falls back to the fixed rule when there are too few gaps, when one Gaussian explains
them better by BIC (Schwarz 1978) than the mixture, when the LOS and NLOS parts are not
separated (Ashman's D = sqrt(2) |mu_1 - mu_2| / sqrt(s_1^2 + s_2^2) < ``min_separation``;
Ashman, Bird and Zepf 1994, AJ 108), or when either part holds less than ``min_share``: a
site that is (nearly) all LOS or all NLOS has no second mode to find, and the fixed rule
is then the better guess (a mixture forced on one peak would split it and call half of it
NLOS).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from app.estimation.nlos import DEFAULT_POWER_THRESHOLD_DB

__all__ = ["PowerThresholdCalibration", "PowerThresholdFit", "SITE_FEATURES", "SiteDiagnosticsClassifier",
           "SiteNormalisation", "SiteScaleCalibration", "fit_power_threshold"]

_SQRT_2PI = np.sqrt(2.0 * np.pi)
#: NLOS components tried when ``n_nlos_components`` is None (the lowest BIC wins).
MAX_NLOS_COMPONENTS = (1, 2, 3, 4)
#: Reports per block of :meth:`PowerThresholdCalibration.feed` (then the last one repeats).
BLOCK_SIZES = (64, 128, 256, 512, 1024)


@dataclass(frozen=True)
class PowerThresholdFit:
    """Result of :func:`fit_power_threshold`.

    threshold_db : the rx - fp threshold to use (the fallback where ``adapted`` is False).
    adapted : True where the site's own mixture gave it.
    reason : "fitted", "too_few", "unimodal", "not_separated" or "share".
    n : gaps used. los_mean_db, los_sigma_db, los_share : the LOS component (NaN if none),
    separation : Ashman's D between the LOS and the pooled NLOS components.
    """

    threshold_db: float
    adapted: bool
    reason: str
    n: int
    los_mean_db: float = float("nan")
    los_sigma_db: float = float("nan")
    los_share: float = float("nan")
    separation: float = float("nan")

    def to_dict(self) -> dict:
        def r(v):
            return None if not np.isfinite(v) else round(float(v), 3)
        return {"threshold_db": round(self.threshold_db, 3), "adapted": self.adapted, "reason": self.reason,
                "n": self.n, "los_mean_db": r(self.los_mean_db), "los_sigma_db": r(self.los_sigma_db),
                "los_share": r(self.los_share), "separation": r(self.separation)}


def _normal_pdf(x: np.ndarray, mean, sigma) -> np.ndarray:
    return np.exp(-0.5 * ((x - mean) / sigma) ** 2) / (sigma * _SQRT_2PI)


def _los_peak(x: np.ndarray, bandwidth_db: float, min_peak: float) -> tuple[float, float, float]:
    """(mode, sigma, share) of the lowest density peak, from its left flank."""
    grid = np.arange(x.min() - 3 * bandwidth_db, x.max() + 3 * bandwidth_db, bandwidth_db / 8)
    # Binned KDE: the gaps on the grid, then one convolution with the kernel.
    counts = np.bincount(np.clip(np.round((x - grid[0]) / (bandwidth_db / 8)).astype(int), 0, grid.size - 1),
                         minlength=grid.size).astype(float)
    k = np.arange(-24, 25) / 8.0
    density = np.convolve(counts, np.exp(-0.5 * k**2), mode="same")
    inner = (density[1:-1] > density[:-2]) & (density[1:-1] >= density[2:])
    peaks = np.flatnonzero(inner) + 1
    peaks = peaks[density[peaks] >= min_peak * density.max()]
    mode = float(grid[peaks[0]]) if peaks.size else float(np.median(x))
    below = mode - x[x < mode]
    sigma = float(1.4826 * np.median(below)) if below.size >= 5 else float(np.std(x))
    sigma = max(sigma, 0.2)
    share = float(min(max(2.0 * below.size / x.size, 0.02), 0.98))
    return mode, sigma, share


def _binned(x: np.ndarray, width_db: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """(centres, counts) of the occupied bins of ``width_db``: EM on a site's 20,000 gaps then
    costs what it costs on a few hundred bins (the rounding is far below any radio's noise)."""
    index = np.round(x / width_db).astype(np.int64)
    values, counts = np.unique(index, return_counts=True)
    return values * width_db, counts.astype(float)


def _em(x: np.ndarray, centres: np.ndarray, counts: np.ndarray, mode: float, sigma: float, share: float,
        n_nlos: int, iterations: int):
    """LOS + n_nlos NLOS Gaussians by EM (on the binned gaps) from the peak's start, NLOS
    means kept >= LOS mean + LOS sigma. (Holding the LOS mean and sigma at the left flank's
    was tried: it fails where a noisy first path widens the LOS peak beyond its flank, 0.67
    on the noisy factory hall.)"""
    rest = x[x > mode + 2.0 * sigma]
    if rest.size < 2 * n_nlos:
        rest = x[x > mode]
    if rest.size < 2:
        rest = np.array([mode + 2 * sigma, mode + 4 * sigma])
    means = np.r_[mode, np.quantile(rest, np.linspace(0.25, 0.75, n_nlos))]
    sds = np.r_[sigma, np.full(n_nlos, max(float(np.std(rest)), sigma) / n_nlos)]
    w = np.r_[share, np.full(n_nlos, (1.0 - share) / n_nlos)]
    floor = 0.1
    c, n = centres[:, None], counts.sum()
    for _ in range(iterations):
        dens = w * _normal_pdf(c, means, sds)
        resp = counts[:, None] * dens / np.maximum(dens.sum(axis=1, keepdims=True), 1e-300)
        nk = resp.sum(axis=0) + 1e-9
        new_w = nk / n
        new_means = (resp * c).sum(axis=0) / nk
        new_sds = np.maximum(np.sqrt((resp * (c - new_means) ** 2).sum(axis=0) / nk), floor)
        new_means[1:] = np.maximum(new_means[1:], new_means[0] + new_sds[0])
        done = np.max(np.abs(new_means - means)) < 1e-6 and np.max(np.abs(new_w - w)) < 1e-8
        w, means, sds = new_w, new_means, new_sds
        if done:
            break
    loglik = float((counts * np.log(np.maximum((w * _normal_pdf(c, means, sds)).sum(axis=1), 1e-300))).sum())
    return w, means, sds, loglik


def fit_power_threshold(
    rx_minus_fp_db: np.ndarray,
    *,
    fallback_db: float = DEFAULT_POWER_THRESHOLD_DB,
    min_ranges: int = 200,
    bandwidth_db: float = 0.4,
    min_peak: float = 0.15,
    n_nlos_components: int | None = None,
    min_separation: float = 2.0,
    min_share: float = 0.03,
    iterations: int = 300,
) -> PowerThresholdFit:
    """The site's rx - fp threshold from its own unlabelled gaps (module docstring).

    Parameters
    ----------
    rx_minus_fp_db : array of any shape, dB; NaN (no diagnostics) is ignored.
    fallback_db : the threshold where the fit is refused (the fixed rule's 4 dB).
    min_ranges : fewer finite gaps than this: the fallback.
    bandwidth_db : kernel of the density whose lowest peak is the LOS mode.
    min_peak : a peak counts where its density is at least this share of the highest.
    n_nlos_components : NLOS Gaussians of the mixture (walls of different kinds and counts);
        None: the number in 1..4 with the lowest BIC.
    min_separation, min_share : the bimodality checks (module docstring).

    Returns
    -------
    PowerThresholdFit
    """
    x = np.asarray(rx_minus_fp_db, dtype=float).ravel()
    x = x[np.isfinite(x)]
    fallback = float(fallback_db)
    if not np.isfinite(fallback):
        raise ValueError(f"Expected a finite fallback_db, got {fallback_db}")
    choices = MAX_NLOS_COMPONENTS if n_nlos_components is None else (int(n_nlos_components),)
    if min(choices) < 1 or not (bandwidth_db > 0):
        raise ValueError(f"Expected n_nlos_components >= 1 (or None) and bandwidth_db > 0, got "
                         f"{n_nlos_components}, {bandwidth_db}")
    n = int(x.size)
    if n < max(int(min_ranges), 10):
        return PowerThresholdFit(fallback, False, "too_few", n)
    mode, sigma, share = _los_peak(x, float(bandwidth_db), float(min_peak))
    centres, counts = _binned(x)
    best = None
    for k in choices:
        w_k, means_k, sds_k, loglik = _em(x, centres, counts, mode, sigma, share, k, int(iterations))
        bic = -2.0 * loglik + (3 * (1 + k) - 1) * np.log(n)
        if best is None or bic < best[0]:
            best = (bic, w_k, means_k, sds_k)
    bic_mix, w, means, sds = best
    mu1, s1 = float(x.mean()), max(float(x.std()), 1e-6)
    bic_one = -2.0 * float((counts * np.log(np.maximum(_normal_pdf(centres, mu1, s1), 1e-300))).sum()) + 2 * np.log(n)
    los_w, nlos_w = float(w[0]), float(w[1:].sum())
    nlos_mean = float((w[1:] * means[1:]).sum() / max(nlos_w, 1e-12))
    nlos_var = float((w[1:] * (sds[1:] ** 2 + (means[1:] - nlos_mean) ** 2)).sum() / max(nlos_w, 1e-12))
    separation = float(np.sqrt(2.0) * abs(nlos_mean - means[0]) / np.sqrt(sds[0] ** 2 + nlos_var))
    common = dict(n=n, los_mean_db=float(means[0]), los_sigma_db=float(sds[0]), los_share=los_w,
                  separation=separation)
    if bic_one <= bic_mix:
        return PowerThresholdFit(fallback, False, "unimodal", **common)
    if separation < float(min_separation):
        return PowerThresholdFit(fallback, False, "not_separated", **common)
    if min(los_w, nlos_w) < float(min_share):
        return PowerThresholdFit(fallback, False, "share", **common)
    # The LOS posterior on a fine grid above the LOS mean; its first fall below 1/2.
    grid = np.linspace(means[0], max(float(x.max()), means[0] + 6 * sds[0]), 4000)
    dens = w * _normal_pdf(grid[:, None], means, sds)
    post = dens[:, 0] / np.maximum(dens.sum(axis=1), 1e-300)
    below = np.flatnonzero(post < 0.5)
    if not below.size:
        return PowerThresholdFit(fallback, False, "not_separated", **common)
    return PowerThresholdFit(float(grid[below[0]]), True, "fitted", **common)


class PowerThresholdCalibration:
    """One site's (or floor's) fitted threshold over the latest gaps it has seen.

    ``feed`` takes reports in order and says which threshold judges each: reports are pooled
    in blocks counted in reports (``block_sizes``), a complete block's gaps enter a ring of
    ``capacity`` and the threshold is refitted, so a report is judged with the fit of the
    whole blocks before it and the same reports give the same decisions in any batch size.
    Until a fit is accepted, ``fallback_db`` (the fixed rule).
    """

    def __init__(self, *, fallback_db: float = DEFAULT_POWER_THRESHOLD_DB, capacity: int = 20000,
                 block_sizes=BLOCK_SIZES, **fit_options):
        self.fallback_db = float(fallback_db)
        self.capacity = int(capacity)
        self.block_sizes = tuple(int(b) for b in block_sizes)
        self.fit_options = fit_options
        self._gaps: deque = deque(maxlen=self.capacity)
        self._pending: list[np.ndarray] = []
        self._n_pending = 0
        self._blocks = 0
        self.fit_ = PowerThresholdFit(self.fallback_db, False, "too_few", 0)

    def add(self, rx_minus_fp_db: np.ndarray) -> PowerThresholdFit:
        """Append gaps (NaN ignored) and refit now."""
        g = np.asarray(rx_minus_fp_db, dtype=float).ravel()
        self._gaps.extend(g[np.isfinite(g)].tolist())
        self.fit_ = fit_power_threshold(np.fromiter(self._gaps, dtype=float, count=len(self._gaps)),
                                        fallback_db=self.fallback_db, **self.fit_options)
        return self.fit_

    def feed(self, rx_minus_fp_db: np.ndarray) -> np.ndarray:
        """(n,) threshold (dB) per report of ``rx_minus_fp_db`` (n, m), NaN where not measured."""
        g = np.atleast_2d(np.asarray(rx_minus_fp_db, dtype=float))
        n = g.shape[0]
        out = np.empty(n)
        start = 0
        while start < n:
            size = self.block_sizes[min(self._blocks, len(self.block_sizes) - 1)]
            stop = min(n, start + size - self._n_pending)
            out[start:stop] = self.fit_.threshold_db
            self._pending.append(g[start:stop])
            self._n_pending += stop - start
            if self._n_pending >= size:
                self.add(np.concatenate([p.ravel() for p in self._pending]))
                self._pending, self._n_pending = [], 0
                self._blocks += 1
            start = stop
        return out


# --------------------------------------------------------------------------------------
# Diagnostics on the site's own scale
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SiteNormalisation:
    """A site's diagnostics scale, fitted without labels, so that features mean the same on
    any radio: the gap against the site's own threshold in units of its LOS spread, and the
    total power against what the site's own LOS ranges receive at that distance.

    ``features`` gives, per range, ``(gap - threshold_db) / los_sigma_db`` and
    ``(rx - (rx_at_1m_dbm + rx_slope_db * log10(d))) / rx_sigma_db``: blocking takes power
    from the first path first (the gap) and from the total too (the power deficit), and
    both are read relative to the site, not to the training hardware's absolute dBm.
    """

    threshold: PowerThresholdFit
    los_sigma_db: float
    rx_at_1m_dbm: float
    rx_slope_db: float
    rx_sigma_db: float

    @classmethod
    def fit(cls, rx_power_dbm, fp_power_dbm, distance_m, **fit_options) -> SiteNormalisation:
        """From a site's unlabelled ranges (any shape, NaN ignored)."""
        rx, fp, d = (np.asarray(v, dtype=float).ravel() for v in (rx_power_dbm, fp_power_dbm, distance_m))
        if not (rx.shape == fp.shape == d.shape):
            raise ValueError(f"Expected rx_power_dbm, fp_power_dbm and distance_m of one shape, got "
                             f"{np.shape(rx_power_dbm)}, {np.shape(fp_power_dbm)}, {np.shape(distance_m)}")
        ok = np.isfinite(rx) & np.isfinite(fp) & np.isfinite(d) & (d > 0)
        rx, fp, d = rx[ok], fp[ok], d[ok]
        fit = fit_power_threshold(rx - fp, **fit_options)
        los_sigma = fit.los_sigma_db if np.isfinite(fit.los_sigma_db) else 1.0
        los = (rx - fp) <= fit.threshold_db
        if los.sum() < 20:
            los = np.ones(rx.size, dtype=bool)
        if los.sum() < 3:
            return cls(fit, float(los_sigma), float(np.nanmedian(rx)) if rx.size else -80.0, 0.0, 3.0)
        # Log-distance path loss on the site's LOS ranges (least squares, one trimming pass).
        a = np.column_stack([np.ones(int(los.sum())), np.log10(np.maximum(d[los], 0.3))])
        y = rx[los]
        beta = np.linalg.lstsq(a, y, rcond=None)[0]
        r = y - a @ beta
        keep = np.abs(r - np.median(r)) <= 3.0 * 1.4826 * np.median(np.abs(r - np.median(r))) + 1e-9
        if keep.sum() >= 3:
            beta = np.linalg.lstsq(a[keep], y[keep], rcond=None)[0]
            r = y - a @ beta
        sigma = max(float(1.4826 * np.median(np.abs(r - np.median(r)))), 0.3)
        return cls(fit, float(max(los_sigma, 0.2)), float(beta[0]), float(beta[1]), sigma)

    def features(self, rx_power_dbm, fp_power_dbm, distance_m) -> np.ndarray:
        """(..., 2) float, the inputs' shape plus the two features; NaN where an input is."""
        rx, fp, d = (np.asarray(v, dtype=float) for v in (rx_power_dbm, fp_power_dbm, distance_m))
        gap = (rx - fp - self.threshold.threshold_db) / self.los_sigma_db
        with np.errstate(invalid="ignore", divide="ignore"):
            expected = self.rx_at_1m_dbm + self.rx_slope_db * np.log10(np.maximum(d, 0.3))
        deficit = (rx - expected) / self.rx_sigma_db
        return np.stack([gap, deficit], axis=-1)

    def to_dict(self) -> dict:
        return {"threshold": self.threshold.to_dict(), "los_sigma_db": round(self.los_sigma_db, 3),
                "rx_at_1m_dbm": round(self.rx_at_1m_dbm, 2), "rx_slope_db": round(self.rx_slope_db, 2),
                "rx_sigma_db": round(self.rx_sigma_db, 3)}


SITE_SHIPPED_FILE = "nlos_site_diagnostics.json"
SITE_PARAMETERS_FORMAT = "locus.nlos-site-diagnostics/1"
#: The two features of :meth:`SiteNormalisation.features`, in order.
SITE_FEATURES = ("gap_vs_site_threshold", "rx_vs_site_path_loss")


class SiteDiagnosticsClassifier:
    """P(NLOS) from the diagnostics on the site's own scale (:class:`SiteNormalisation`):
    ``z = b + w . (x - mean) / scale`` over ``SITE_FEATURES``, ``P = 1 / (1 + exp(-z))``,
    a logistic regression (scikit-learn at fit time, numpy at prediction; no pickle).

    Trained on many sites each normalised by its own unlabelled ranges, it judges a new
    site's ranges on that site's scale, so a radio's offset, gain or transmit power does
    not move its decisions the way they move a model on absolute dBm.
    """

    def __init__(self, *, C: float = 1.0, class_weight: str | None = "balanced", threshold: float = 0.5):
        self.C = C
        self.class_weight = class_weight
        self.threshold = threshold
        self.provenance: dict = {}

    def fit(self, features: np.ndarray, labels_nlos: np.ndarray) -> SiteDiagnosticsClassifier:
        """features : (n, 2) from ``SiteNormalisation.features`` (rows with NaN left out);
        labels_nlos : (n,) bool, both classes required."""
        from sklearn.linear_model import LogisticRegression

        x = np.asarray(features, dtype=float).reshape(-1, len(SITE_FEATURES))
        y = np.asarray(labels_nlos, dtype=bool).ravel()
        if y.size != x.shape[0]:
            raise ValueError(f"Expected {x.shape[0]} labels, got {y.size}")
        ok = np.isfinite(x).all(axis=1)
        x, y = x[ok], y[ok]
        if np.unique(y).size != 2:
            raise ValueError(f"Expected LOS and NLOS ranges, got {int(y.sum())} NLOS of {y.size}")
        self.mean_, self.scale_ = x.mean(axis=0), np.where(x.std(axis=0) > 0, x.std(axis=0), 1.0)
        lr = LogisticRegression(C=float(self.C), class_weight=self.class_weight, max_iter=1000)
        lr.fit((x - self.mean_) / self.scale_, y)
        self.coef_, self.intercept_ = lr.coef_[0].astype(float), float(lr.intercept_[0])
        self.n_train_ = int(y.size)
        return self

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        """P(NLOS), the features' shape without its last axis; NaN where a feature is NaN."""
        if not hasattr(self, "coef_"):
            raise ValueError("SiteDiagnosticsClassifier is not fitted; call fit or from_dict")
        x = np.asarray(features, dtype=float)
        if x.shape[-1] != len(SITE_FEATURES):
            raise ValueError(f"Expected features with a last axis of {len(SITE_FEATURES)}, got {x.shape}")
        z = ((x - self.mean_) / self.scale_) @ self.coef_ + self.intercept_
        with np.errstate(over="ignore"):
            return np.where(np.isfinite(z), 1.0 / (1.0 + np.exp(-np.clip(z, -500, 500))), np.nan)

    def to_dict(self) -> dict:
        return {"features": list(SITE_FEATURES), "C": float(self.C), "class_weight": self.class_weight,
                "threshold": float(self.threshold), "standardise_mean": self.mean_.tolist(),
                "standardise_scale": self.scale_.tolist(), "coef": self.coef_.tolist(),
                "intercept": self.intercept_, "n_train": self.n_train_, "provenance": dict(self.provenance)}

    @classmethod
    def from_dict(cls, d) -> SiteDiagnosticsClassifier:
        try:
            if tuple(d["features"]) != SITE_FEATURES:
                raise ValueError(f"Expected features {SITE_FEATURES}, got {tuple(d['features'])}")
            obj = cls(C=d["C"], class_weight=d["class_weight"], threshold=d["threshold"])
            obj.mean_, obj.scale_, obj.coef_ = (np.asarray(d[k], dtype=float) for k in (
                "standardise_mean", "standardise_scale", "coef"))
            obj.intercept_, obj.n_train_ = float(d["intercept"]), int(d.get("n_train", 0))
            obj.provenance = dict(d.get("provenance", {}))
        except KeyError as exc:
            raise ValueError(f"SiteDiagnosticsClassifier parameters lack {exc}") from exc
        k = len(SITE_FEATURES)
        if not (obj.mean_.shape == obj.scale_.shape == obj.coef_.shape == (k,)) or not (obj.scale_ > 0).all():
            raise ValueError(f"Expected {k} means, positive scales and coefficients")
        return obj

    @classmethod
    def default(cls) -> SiteDiagnosticsClassifier:
        """The shipped model (``app/estimation/data/nlos_site_diagnostics.json``)."""
        import json
        from importlib import resources

        doc = json.loads(resources.files("app.estimation").joinpath("data", SITE_SHIPPED_FILE).read_text("utf-8"))
        if doc.get("format") != SITE_PARAMETERS_FORMAT:
            raise ValueError(f"Expected {SITE_SHIPPED_FILE} in format {SITE_PARAMETERS_FORMAT!r}, "
                             f"got {doc.get('format')!r}")
        return cls.from_dict(doc["classifier"])


class SiteScaleCalibration:
    """One site's (or floor's) :class:`SiteNormalisation` over the latest ranges it has seen,
    refitted block by block like :class:`PowerThresholdCalibration` (blocks counted in
    reports, so any batch size gives the same decisions); None until the first block."""

    def __init__(self, *, capacity: int = 20000, block_sizes=BLOCK_SIZES, **fit_options):
        self.capacity = int(capacity)
        self.block_sizes = tuple(int(b) for b in block_sizes)
        self.fit_options = fit_options
        self._ranges: deque = deque(maxlen=self.capacity)
        self._pending: list[np.ndarray] = []
        self._n_pending = 0
        self._blocks = 0
        self.fit_: SiteNormalisation | None = None

    def feed(self, rx_power_dbm: np.ndarray, fp_power_dbm: np.ndarray,
             distance_m: np.ndarray) -> list[tuple[int, int, SiteNormalisation | None]]:
        """Segments ``(start, stop, normalisation)`` covering the (n, m) batch's rows."""
        rows = np.stack([np.atleast_2d(np.asarray(v, dtype=float)) for v in (rx_power_dbm, fp_power_dbm,
                                                                              distance_m)], axis=-1)
        n = rows.shape[0]
        segments, start = [], 0
        while start < n:
            size = self.block_sizes[min(self._blocks, len(self.block_sizes) - 1)]
            stop = min(n, start + size - self._n_pending)
            segments.append((start, stop, self.fit_))
            self._pending.append(rows[start:stop].reshape(-1, 3))
            self._n_pending += stop - start
            if self._n_pending >= size:
                block = np.concatenate(self._pending)
                self._ranges.extend(block[np.isfinite(block).all(axis=1)].tolist())
                seen = np.array(self._ranges, dtype=float).reshape(-1, 3)
                self.fit_ = SiteNormalisation.fit(seen[:, 0], seen[:, 1], seen[:, 2], **self.fit_options)
                self._pending, self._n_pending = [], 0
                self._blocks += 1
            start = stop
        return segments
