"""A site's own rx - fp threshold, fitted without labels from the ranges it has seen.

The power rule ``rx_power_dbm - fp_power_dbm > 4 dB => NLOS`` (``nlos.nlos_from_power``) was
chosen on one radio in one flat. Another chip reports the gap with its own offset and scale,
dense multipath off metal raises and widens the LOS gap, and the rule then calls most LOS
ranges NLOS (a +3 dB offset: 51-83 % right on the simulated sites of
``app.simulation.nlos_sites``, against 93-98 % with the site's own threshold).

What does not move between sites is the shape: blocking only ever takes more from the first
path than from the total, so a site's gaps are a LOS peak with NLOS mass to its right.

1. The LOS peak: the lowest mode of a Gaussian kernel density of the gaps (bandwidth
   ``bandwidth_db``) holding at least ``min_peak`` of the highest density. Its left flank is
   (nearly) LOS only, so its spread is the half-normal MAD of the gaps below the mode
   (``sigma = 1.4826 median(mode - x)``) and its share twice the share below the mode.
2. A mixture refined by EM (Dempster, Laird and Rubin 1977): one LOS Gaussian and
   ``n_nlos_components`` NLOS Gaussians whose means stay at least one LOS sigma above the
   LOS mean (NLOS only adds to the gap).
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

__all__ = ["PowerThresholdCalibration", "PowerThresholdFit", "fit_power_threshold"]

_SQRT_2PI = np.sqrt(2.0 * np.pi)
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


def _em(x: np.ndarray, mode: float, sigma: float, share: float, n_nlos: int, iterations: int):
    """LOS + n_nlos NLOS Gaussians by EM from the peak's start, NLOS means kept >= LOS mean +
    LOS sigma. (Holding the LOS mean and sigma at the left flank's was tried: it fails where a
    noisy first path widens the LOS peak beyond its flank, 0.67 on the noisy factory hall.)"""
    rest = x[x > mode + 2.0 * sigma]
    if rest.size < 2 * n_nlos:
        rest = x[x > mode]
    if rest.size < 2:
        rest = np.array([mode + 2 * sigma, mode + 4 * sigma])
    means = np.r_[mode, np.quantile(rest, np.linspace(0.25, 0.75, n_nlos))]
    sds = np.r_[sigma, np.full(n_nlos, max(float(np.std(rest)), sigma) / n_nlos)]
    w = np.r_[share, np.full(n_nlos, (1.0 - share) / n_nlos)]
    floor = 0.1
    for _ in range(iterations):
        dens = w * _normal_pdf(x[:, None], means, sds)
        total = np.maximum(dens.sum(axis=1, keepdims=True), 1e-300)
        resp = dens / total
        nk = resp.sum(axis=0) + 1e-9
        new_w = nk / x.size
        new_means = (resp * x[:, None]).sum(axis=0) / nk
        new_sds = np.maximum(np.sqrt((resp * (x[:, None] - new_means) ** 2).sum(axis=0) / nk), floor)
        new_means[1:] = np.maximum(new_means[1:], new_means[0] + new_sds[0])
        done = np.max(np.abs(new_means - means)) < 1e-6 and np.max(np.abs(new_w - w)) < 1e-8
        w, means, sds = new_w, new_means, new_sds
        if done:
            break
    loglik = float(np.log(np.maximum((w * _normal_pdf(x[:, None], means, sds)).sum(axis=1), 1e-300)).sum())
    return w, means, sds, loglik


def fit_power_threshold(
    rx_minus_fp_db: np.ndarray,
    *,
    fallback_db: float = DEFAULT_POWER_THRESHOLD_DB,
    min_ranges: int = 200,
    bandwidth_db: float = 0.4,
    min_peak: float = 0.15,
    n_nlos_components: int = 2,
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
    n_nlos_components : NLOS Gaussians of the mixture (walls of different kinds and counts).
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
    if int(n_nlos_components) < 1 or not (bandwidth_db > 0):
        raise ValueError(f"Expected n_nlos_components >= 1 and bandwidth_db > 0, got {n_nlos_components}, "
                         f"{bandwidth_db}")
    n = int(x.size)
    if n < max(int(min_ranges), 10):
        return PowerThresholdFit(fallback, False, "too_few", n)
    mode, sigma, share = _los_peak(x, float(bandwidth_db), float(min_peak))
    w, means, sds, loglik = _em(x, mode, sigma, share, int(n_nlos_components), int(iterations))
    k_params = 3 * (1 + int(n_nlos_components)) - 1
    bic_mix = -2.0 * loglik + k_params * np.log(n)
    mu1, s1 = float(x.mean()), max(float(x.std()), 1e-6)
    bic_one = -2.0 * float(np.log(np.maximum(_normal_pdf(x, mu1, s1), 1e-300)).sum()) + 2 * np.log(n)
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
