"""Radio channel models for simulated UWB ranging and WiFi RSS scans.

Pure numpy. Coordinates are a site's local frame in metres; walls are segments
``(w, 2, 2)`` as ``[[x_from, y_from], [x_to, y_to]]``. Every draw comes from the
``numpy.random.Generator`` passed in, so a seed fixes the output.

UWB (DW1000-like, seed 000 §4): LOS ranging noise sigma 3.5 cm (seed 000 Table 1:
LOS ranging MDE 2.80 cm / RMSE 3.49 cm); each wall crossed adds a positive excess of
about 15 cm ("propagation through a typical 15 cm wall increases the measured distance
for about 15 cm", seed 000 §4.1, after Dardari et al.) plus an exponential multipath tail,
and attenuates the first path more than the total power, so ``rx - fp`` grows from
~2 dB (LOS) to 6-15 dB (NLOS), the diagnostic used in METHODS.md (``rx - fp > 4 dB``).

WiFi: log-distance path loss with per-wall attenuation, log-normal shadowing made of a
static, spatially correlated part (the same at the same place in every call, so a survey
and a later test see the same radio map) and a per-scan part, a per-device offset and a
detection floor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scipy.special import log_ndtr

from app.estimation.geometry import count_wall_crossings

__all__ = ["UwbChannel", "UwbObservation", "WifiChannel", "walls_array"]


def walls_array(walls: list[dict] | np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Deployment walls (CONTRACT §2 ``floors[].walls``) as ``(w, 2, 2)`` segments and
    ``(w,)`` attenuations in dB (5 dB where a wall does not say)."""
    if walls is None or len(walls) == 0:
        return np.zeros((0, 2, 2)), np.zeros(0)
    if isinstance(walls, np.ndarray):
        return walls.reshape(-1, 2, 2).astype(float), np.full(walls.reshape(-1, 2, 2).shape[0], 5.0)
    segs = np.array([[w["from"], w["to"]] for w in walls], dtype=float)
    att = np.array([float(w.get("attenuation_db", 5.0)) for w in walls])
    return segs, att


def _as_points(a: np.ndarray, name: str, *, z_default: float) -> np.ndarray:
    a = np.atleast_2d(np.asarray(a, dtype=float))
    if a.ndim != 2 or a.shape[1] not in (2, 3):
        raise ValueError(f"Expected {name} of shape (n, 2) or (n, 3), got {a.shape}")
    if a.shape[1] == 2:
        a = np.column_stack([a, np.full(a.shape[0], z_default)])
    return a


def _fourier_field(points: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unit-variance stationary Gaussian field with a Gaussian covariance, by random Fourier
    features (Rahimi and Recht 2007): ``sqrt(2 / K) * sum_k cos(w_k . x + b_k)``.

    ``points`` (..., d), ``w`` (K, d) frequencies (already divided by the correlation
    lengths), ``b`` (K,) phases; returns (...,).
    """
    K = b.shape[0]
    return np.sqrt(2.0 / K) * np.cos(points @ w.T + b).sum(axis=-1)


def _crossings(xy_a: np.ndarray, xy_b: np.ndarray, walls_m: np.ndarray) -> np.ndarray:
    """(n, m, w) bool wall-crossing table (w may be 0)."""
    if walls_m.shape[0] == 0:
        return np.zeros((xy_a.shape[0], xy_b.shape[0], 0), dtype=bool)
    return count_wall_crossings(xy_a, xy_b, walls_m)


@dataclass(frozen=True)
class UwbObservation:
    """One batch of simulated two-way ranges, tags x anchors.

    All arrays are ``(n_tags, n_anchors)``; ``ranges_m`` and the powers are NaN where the
    range dropped out (out of range, behind more than ``max_walls`` walls, or random loss).
    """

    ranges_m: np.ndarray
    rx_power_dbm: np.ndarray
    fp_power_dbm: np.ndarray
    is_nlos: np.ndarray
    walls_crossed: np.ndarray
    true_ranges_m: np.ndarray


@dataclass(frozen=True)
class UwbChannel:
    """DW1000-like UWB two-way ranging channel.

    Measured range = true 3D range + ``k * wall_bias_m`` + Gamma(k, ``nlos_tail_m``)
    (the sum of one exponential multipath excess per wall) + Gaussian noise with sigma
    ``los_sigma_m`` (LOS) or ``hypot(los_sigma_m, nlos_sigma_m)`` (NLOS), k = walls crossed
    by the straight tag-anchor path in the floor plane.

    Static multipath (off by default): real ranging errors at a standing tag are mostly a
    bias that depends on where the tag and the anchor are, not noise that averages out over
    a window (Dardari et al. 2009, "Ranging with ultrawide bandwidth signals in multipath
    environments", Proc. IEEE 97(2)). ``static_bias_sigma_m`` adds a zero-mean bias field
    of that sigma to every link, and ``nlos_static_excess_m`` an exponentially distributed
    excess of that mean per wall crossed to NLOS links; both are Gaussian fields over (tag
    position, anchor position) with correlation length ``static_corr_m`` in the tag's
    position (anchors a few tens of cm apart are independent), fixed by
    ``environment_seed``, so a survey and a later test at one place see the same bias.

    People (off by default): each range is blocked by a passing body with probability
    ``body_block_prob``, which adds an exponential excess of mean ``body_excess_m`` and
    takes ``body_fp_loss_db`` more from the first path than from the total power. A blocked
    LOS link stays labelled LOS in ``is_nlos`` (the floor plan's view).

    Powers: ``rx = rx_power_1m_dbm - 10 * path_loss_exponent * log10(d) - k * rx_wall_loss_db``
    and ``fp = rx - los_fp_gap_db - k * (fp_wall_loss_db - rx_wall_loss_db)``, with
    ``power_sigma_db`` noise on rx and ``los_gap_sigma_db`` / ``nlos_gap_sigma_db`` on the
    gap (1-3 dB under LOS, 6-15 dB behind 1-3 walls; the ``rx - fp > 4 dB`` rule is then
    right ~90% of the time, more than on real data, where METHODS.md reports 83%).

    Radio (identity by default): what another chip or firmware reports for the same channel.
    The reported gap is ``diag_gap_gain * gap + diag_gap_offset_db`` (first-path and total
    power are estimated by different formulas, so their difference carries a chip's own
    offset and scale), ``fp_noise_db`` adds Gaussian noise to the first-path power only
    (a noisier first-path estimator), and ``power_offset_db`` shifts both powers (another
    transmit power, antenna gain or absolute calibration).
    """

    los_sigma_m: float = 0.035
    wall_bias_m: float = 0.15
    nlos_tail_m: float = 0.10
    nlos_sigma_m: float = 0.08
    max_range_m: float = 30.0
    max_walls: int = 3
    dropout_prob: float = 0.02
    rx_power_1m_dbm: float = -78.0
    path_loss_exponent: float = 1.7
    rx_wall_loss_db: float = 1.5
    fp_wall_loss_db: float = 5.5
    los_fp_gap_db: float = 2.0
    power_sigma_db: float = 0.7
    los_gap_sigma_db: float = 0.8
    nlos_gap_sigma_db: float = 2.0
    min_range_m: float = 0.01
    static_bias_sigma_m: float = 0.0
    nlos_static_excess_m: float = 0.0
    static_corr_m: float = 1.0
    environment_seed: int = 0
    n_fourier: int = 64
    body_block_prob: float = 0.0
    body_excess_m: float = 0.3
    body_fp_loss_db: float = 6.0
    diag_gap_gain: float = 1.0
    diag_gap_offset_db: float = 0.0
    fp_noise_db: float = 0.0
    power_offset_db: float = 0.0

    def static_fields(self, tags_xy_m: np.ndarray, anchors_xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, m) static range bias (m, zero-mean, sigma ``static_bias_sigma_m``) and (n, m)
        static NLOS excess per wall (m, exponential with mean ``nlos_static_excess_m``),
        functions of the tag and anchor positions and ``environment_seed`` only."""
        n, m = tags_xy_m.shape[0], anchors_xy_m.shape[0]
        if self.static_bias_sigma_m == 0.0 and self.nlos_static_excess_m == 0.0:
            return np.zeros((n, m)), np.zeros((n, m))
        env = np.random.default_rng([self.environment_seed, 0xB1A5])
        K = self.n_fourier
        scale = np.array([self.static_corr_m, self.static_corr_m, 0.25, 0.25])
        fields = []
        for _ in range(2):
            w = env.standard_normal((K, 4)) / scale
            b = env.uniform(0.0, 2.0 * np.pi, K)
            pairs = np.concatenate([np.broadcast_to(tags_xy_m[:, None, :], (n, m, 2)),
                                    np.broadcast_to(anchors_xy_m[None, :, :], (n, m, 2))], axis=2)
            fields.append(_fourier_field(pairs, w, b))
        bias = self.static_bias_sigma_m * fields[0]
        # Exponential with the given mean from a standard normal u: -mean * log(1 - Phi(u)).
        excess = -self.nlos_static_excess_m * log_ndtr(-fields[1])
        return bias, excess

    def simulate(
        self,
        tag_positions_m: np.ndarray,
        anchor_positions_m: np.ndarray,
        walls_m: np.ndarray | list | None = None,
        *,
        rng: np.random.Generator,
    ) -> UwbObservation:
        """Simulate one ranging round from every tag to every anchor.

        Parameters
        ----------
        tag_positions_m : (n, 3) float (or (n, 2): z = 1.0 m)
        anchor_positions_m : (m, 3) float (or (m, 2): z = 2.0 m)
        walls_m : (w, 2, 2) float wall segments, a deployment's wall list, or None
        rng : numpy Generator (all randomness comes from it)
        """
        tags = _as_points(tag_positions_m, "tag_positions_m", z_default=1.0)
        anchors = _as_points(anchor_positions_m, "anchor_positions_m", z_default=2.0)
        if isinstance(walls_m, list):
            walls_m, _ = walls_array(walls_m)
        walls_m = np.zeros((0, 2, 2)) if walls_m is None else np.asarray(walls_m, float).reshape(-1, 2, 2)
        n, m = tags.shape[0], anchors.shape[0]

        true_r = np.linalg.norm(tags[:, None, :] - anchors[None, :, :], axis=2)
        k = _crossings(tags[:, :2], anchors[:, :2], walls_m).sum(axis=2).astype(int)
        nlos = k > 0

        # Draw every random array in full, in a fixed order, so results do not depend on
        # which links happen to be NLOS.
        noise = rng.standard_normal((n, m))
        tail = rng.gamma(np.maximum(k, 1), self.nlos_tail_m) * nlos
        sigma = np.where(nlos, np.hypot(self.los_sigma_m, self.nlos_sigma_m), self.los_sigma_m)
        bias, excess = self.static_fields(tags[:, :2], anchors[:, :2])
        ranges = true_r + k * (self.wall_bias_m + excess) + tail + bias + sigma * noise
        ranges = np.maximum(ranges, self.min_range_m)

        d_eff = np.maximum(true_r, 0.3)
        rx = (
            self.rx_power_1m_dbm
            - 10.0 * self.path_loss_exponent * np.log10(d_eff)
            - k * self.rx_wall_loss_db
            + self.power_sigma_db * rng.standard_normal((n, m))
        )
        gap = (
            self.los_fp_gap_db
            + k * (self.fp_wall_loss_db - self.rx_wall_loss_db)
            + rng.standard_normal((n, m)) * np.where(nlos, self.nlos_gap_sigma_db, self.los_gap_sigma_db)
        )
        fp = rx - np.maximum(gap, 0.3)

        lost = (true_r > self.max_range_m) | (k > self.max_walls)
        lost |= rng.random((n, m)) < self.dropout_prob
        if self.body_block_prob > 0.0:
            # Drawn last and only when on, so channels without people keep their draws.
            blocked = rng.random((n, m)) < self.body_block_prob
            ranges = ranges + blocked * rng.exponential(self.body_excess_m, (n, m))
            fp = fp - blocked * self.body_fp_loss_db
        if (self.diag_gap_gain, self.diag_gap_offset_db, self.fp_noise_db, self.power_offset_db) != (1.0, 0.0, 0.0, 0.0):
            # The radio's reporting; drawn after everything else, so identity radios keep their draws.
            reported_gap = self.diag_gap_gain * (rx - fp) + self.diag_gap_offset_db
            fp = rx - reported_gap
            if self.fp_noise_db > 0.0:
                fp = fp + self.fp_noise_db * rng.standard_normal((n, m))
            rx, fp = rx + self.power_offset_db, fp + self.power_offset_db
        ranges = np.where(lost, np.nan, ranges)
        rx = np.where(lost, np.nan, rx)
        fp = np.where(lost, np.nan, fp)
        return UwbObservation(
            ranges_m=ranges,
            rx_power_dbm=rx,
            fp_power_dbm=fp,
            is_nlos=nlos,
            walls_crossed=k,
            true_ranges_m=true_r,
        )


@dataclass(frozen=True)
class WifiChannel:
    """Log-distance WiFi RSS model.

    ``rss = p0_dbm - 10 * path_loss_exponent * log10(d) - sum(attenuation of walls crossed)
    + static shadowing (spatially correlated, sigma shadowing_sigma_db, correlation length
    shadowing_corr_m, fixed by environment_seed) + per-scan noise (scan_sigma_db)
    + device offset``; clipped to [-120, 0]; NaN (not heard) below ``detection_floor_dbm``.
    """

    p0_dbm: float = -40.0
    path_loss_exponent: float = 2.5
    wall_attenuation_db: float = 5.0
    shadowing_sigma_db: float = 4.0
    shadowing_corr_m: float = 3.0
    scan_sigma_db: float = 2.0
    device_offset_sigma_db: float = 3.0
    detection_floor_dbm: float = -100.0
    environment_seed: int = 0
    n_fourier: int = 48

    def draw_device_offset(self, rng: np.random.Generator) -> float:
        """A device's constant RSS offset in dB (drawn once per tag)."""
        return float(self.device_offset_sigma_db * rng.standard_normal())

    def static_shadowing_db(self, positions_m: np.ndarray, n_aps: int) -> np.ndarray:
        """(n, n_aps) static shadowing field: a random Fourier-feature Gaussian field per
        AP with a Gaussian covariance of length ``shadowing_corr_m``; it depends only on
        the position, the AP's index and ``environment_seed`` (not on the call's rng)."""
        xy = np.atleast_2d(np.asarray(positions_m, float))[:, :2]
        env = np.random.default_rng([self.environment_seed, 0x5EED])
        K = self.n_fourier
        w = env.standard_normal((n_aps, K, 2)) / self.shadowing_corr_m
        b = env.uniform(0.0, 2.0 * np.pi, (n_aps, K))
        return self.shadowing_sigma_db * np.stack([_fourier_field(xy, w[a], b[a]) for a in range(n_aps)], axis=1)

    def simulate(
        self,
        positions_m: np.ndarray,
        ap_positions_m: np.ndarray,
        walls: list[dict] | np.ndarray | None = None,
        *,
        rng: np.random.Generator,
        device_offset_db: float = 0.0,
        wall_attenuation_db: np.ndarray | None = None,
    ) -> np.ndarray:
        """RSS of every AP at every position.

        Parameters
        ----------
        positions_m : (n, 2) or (n, 3) float, the receiver (z defaults to 1.0 m)
        ap_positions_m : (a, 3) float (or (a, 2): z = 2.5 m)
        walls : deployment wall dicts (with ``attenuation_db``) or (w, 2, 2) segments
        wall_attenuation_db : (w,) float, overrides the per-wall attenuation
        device_offset_db : constant added to every reading of this device

        Returns
        -------
        rss_dbm : (n, a) float, NaN where the AP is not heard
        """
        pos = _as_points(positions_m, "positions_m", z_default=1.0)
        aps = _as_points(ap_positions_m, "ap_positions_m", z_default=2.5)
        segs, att = walls_array(walls)
        if isinstance(walls, np.ndarray):
            att = np.full(segs.shape[0], self.wall_attenuation_db)
        if wall_attenuation_db is not None:
            att = np.asarray(wall_attenuation_db, float)
        n, a = pos.shape[0], aps.shape[0]
        d = np.maximum(np.linalg.norm(pos[:, None, :] - aps[None, :, :], axis=2), 0.5)
        crossed = _crossings(pos[:, :2], aps[:, :2], segs)
        wall_loss = (crossed * att[None, None, :]).sum(axis=2) if segs.shape[0] else 0.0
        rss = (
            self.p0_dbm
            - 10.0 * self.path_loss_exponent * np.log10(d)
            - wall_loss
            + self.static_shadowing_db(pos, a)
            + self.scan_sigma_db * rng.standard_normal((n, a))
            + device_offset_db
        )
        rss = np.clip(rss, -120.0, 0.0)
        return np.where(rss < self.detection_floor_dbm, np.nan, rss)
