"""Position tracking: a constant-velocity Kalman filter per track, batched across tracks.

State ``x = [x, y, vx, vy]`` (m, m/s) in the site's local frame, covariance ``P``. Time is
an argument (``t_s``, seconds on any monotonic scale the caller keeps per site); nothing
here reads a clock. Two measurement models share the same tracks:

- ``PositionTracker.update``: a position fix ``z`` (x, y) with covariance ``R``, linear
  ``H = [I 0]`` (e.g. the output of ``solve_ranges``).
- ``PositionTracker.update_range``: one range to one anchor per input (tags that range the
  anchors in turn, ``datasets/uwb-librsf-indoor``), an extended-Kalman update on the 3D
  distance with the tag height fixed (METHODS.md "Tracking and smoothing").

Range offset: UWB ranges carry a common positive bias (antenna delay, NLOS excess path;
``datasets/uwb-kolakowski-2018``: median +0.22 m LOS, and about +0.12 m on every anchor in
``uwb-librsf-indoor``). Trilateration cannot tell it from geometry; a tracker can, from
ranges to anchors on different sides over time. So each track carries a fifth, hidden
state ``b``, the range offset, ``h(x) = ||p - a|| + b``: a first-order Gauss-Markov process
(mean 0, stationary 1-sigma ``range_bias_sigma_m``, correlation time ``range_bias_time_s``;
``range_bias_sigma_m = 0`` disables it), so it settles on a tag's offset and can still
follow it into another part of a building. Fixes do not observe it. ``state`` returns the
CV part ``[x, y, vx, vy]``; ``range_bias`` the offset.

Motion model: continuous white-noise acceleration (Bar-Shalom, Li & Kirubarajan,
"Estimation with Applications to Tracking and Navigation", 2001, sec. 6.2.2) with power
spectral density ``q = accel_sigma_mps2^2 * 1 s``: over any dt the velocity spreads by
``accel_sigma_mps2 * sqrt(dt / 1 s)``. Unlike the piecewise-constant ("discrete white
noise", filterpy ``Q_discrete_white_noise``) model, ``Q(dt1)`` followed by ``Q(dt2)``
equals ``Q(dt1 + dt2)``, so irregular sampling gives the same filter as regular sampling.

Gating: the squared Mahalanobis distance of the innovation ``d2 = y^T S^-1 y`` against
``chi2.ppf(gate_probability, dof)`` (dof 2 for a fix, 1 for a range). The gate is open
until ``converged_updates`` measurements were accepted; when ``restart_rejections`` of the
last ``restart_window`` updates were rejected the track restarts (from that fix, or from a
new range batch), so a real jump or a wrong initialisation is recovered. A window rather
than a run in a row: a range-only track that is metres off still passes the ranges whose
anchor happens to sit at the right distance, so its rejections alternate with acceptances.

Vectorisation: inputs are sorted by (track, time) and processed in rounds; round k holds
the k-th input of every track in the call, i.e. distinct tracks, and is one batched
predict / update. Calling with a batch equals calling one input at a time in time order.

Out-of-order inputs (``t_s`` older than the track's time) are rejected (``accepted`` False,
``mahalanobis`` NaN) and leave the track unchanged: the filter never rewinds. Their output
row is the track's current estimate (at its own, later, time).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import math

import numpy as np
from scipy.stats import chi2

from app.estimation.contract import STATUS
from app.estimation.trilateration import solve_ranges

__all__ = ["TrackerSettings", "TrackUpdate", "PositionTracker", "HEIGHT_WALK_M2_PER_S", "height_filter",
           "height_step"]

# Slot states.
_FREE, _PENDING, _TRACKING = 0, 1, 2
# Distinct anchors needed before a range-only track is initialised by a batch solve.
_RANGE_INIT_MIN_ANCHORS = 3
# Anchors closer than this are the same anchor when collecting the initial ranges.
_ANCHOR_KEY_DECIMALS = 3
_MIN_RANGE_M = 1e-6


@dataclass(frozen=True)
class TrackerSettings:
    """Filter settings (units in the names).

    accel_sigma_mps2 : white-acceleration process noise of the CV model (see module doc).
    gate_probability : the gate is ``chi2.ppf(gate_probability, dof)`` on ``d2``.
    converged_updates : the gate stays open until this many measurements were accepted.
    max_gap_s : a track older than this restarts from its next measurement.
    initial_speed_sigma_mps : 1-sigma of each velocity component of a new track.
    restart_rejections : this many rejections among the last ``restart_window`` updates
        restart the track (with the default 5 of 10, five outliers in a row do).
    restart_window : updates remembered for that count, ``restart_rejections`` to 62.
    range_bias_sigma_m : prior 1-sigma of the common range offset ``b`` (0: no offset).
    range_bias_time_s : correlation time of ``b``: ``b' = phi b + w``, ``phi = exp(-dt /
        time)``, ``var(w) = sigma^2 (1 - phi^2)``.
    """

    accel_sigma_mps2: float = 1.0
    gate_probability: float = 0.999
    converged_updates: int = 5
    max_gap_s: float = 10.0
    initial_speed_sigma_mps: float = 1.5
    restart_rejections: int = 5
    restart_window: int = 10
    range_bias_sigma_m: float = 0.3
    range_bias_time_s: float = 600.0

    def __post_init__(self):
        checks = {
            "accel_sigma_mps2": self.accel_sigma_mps2 >= 0,
            "gate_probability": 0 < self.gate_probability < 1,
            "converged_updates": self.converged_updates >= 0,
            "max_gap_s": self.max_gap_s > 0,
            "initial_speed_sigma_mps": self.initial_speed_sigma_mps > 0,
            "restart_rejections": self.restart_rejections >= 1,
            "restart_window": self.restart_rejections <= self.restart_window <= 62,
            "range_bias_sigma_m": self.range_bias_sigma_m >= 0,
            "range_bias_time_s": self.range_bias_time_s > 0,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not (ok and np.isfinite(value)):
                raise ValueError(f"Expected a valid {name}, got {value!r}")


@dataclass(frozen=True)
class TrackUpdate:
    """One row per input, in input order.

    position_m : (n, 2) float, the filtered position after the input (the prediction to
        the input's time if it was gated out; the unchanged estimate if out of order; NaN
        while a range-only track is not initialised).
    covariance_m2 : (n, 2, 2) float, its covariance.
    velocity_mps : (n, 2) float.
    accepted : (n,) bool, the measurement was used (False: gated out, out of order, or a
        range collected while the track is not initialised).
    mahalanobis : (n,) float, ``d2 = y^T S^-1 y`` of the innovation; NaN where there was
        none (a track's first measurement, a restart, out of order, not initialised).
    branch : (n,) int8, for a fix given with a mirror branch (``update_mixed``'s
        ``alternative_z_m``): 1 the track chose the fix's own branch, 2 the other, 0 it did
        not choose (no alternative, no running track, or no decisive difference).
    """

    position_m: np.ndarray
    covariance_m2: np.ndarray
    velocity_mps: np.ndarray
    accepted: np.ndarray
    mahalanobis: np.ndarray
    branch: np.ndarray | None = None


# --------------------------------------------------------------------------- model


#: A running track chooses an ambiguous fix's branch when one branch's innovation d2 is
#: below the other's by this much (a likelihood ratio of e^4.5 = 90 to 1).
BRANCH_CHI2 = 9.0

# Internal state [x, y, vx, vy, b]: the CV state and the range offset (module doc).
_N = 5
_B = 4


def _transition(dt: np.ndarray, settings: TrackerSettings) -> tuple[np.ndarray, np.ndarray]:
    """F and Q for each dt, (m, 5, 5) each: CV model on [x, y, vx, vy], Gauss-Markov b."""
    m = dt.shape[0]
    F = np.broadcast_to(np.eye(_N), (m, _N, _N)).copy()
    F[:, 0, 2] = F[:, 1, 3] = dt
    q = settings.accel_sigma_mps2**2  # PSD in m^2/s^3 (sigma^2 per 1 s)
    # Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]] per axis (continuous white noise acceleration)
    Q = np.zeros((m, _N, _N))
    q11, q12, q22 = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
    for i in (0, 1):
        Q[:, i, i] = q11
        Q[:, i, i + 2] = Q[:, i + 2, i] = q12
        Q[:, i + 2, i + 2] = q22
    phi = np.exp(-dt / settings.range_bias_time_s)
    F[:, _B, _B] = phi
    Q[:, _B, _B] = settings.range_bias_sigma_m**2 * (1.0 - phi**2)
    return F, Q


def _predict(x, P, dt, settings: TrackerSettings):
    F, Q = _transition(dt, settings)
    x = np.einsum("mij,mj->mi", F, x)  # x = F x
    P = F @ P @ np.swapaxes(F, 1, 2) + Q  # P = F P F^T + Q
    return x, P


def _kalman_update(x, P, y, H, R):
    """Batched Kalman update. x (m, 5), P (m, 5, 5), y (m, k), H (m, k, 5), R (m, k, k).

    Returns the updated x, P and d2 = y^T S^-1 y (m,).
    """
    Ht = np.swapaxes(H, 1, 2)
    S = H @ P @ Ht + R  # S = H P H^T + R
    S_inv = np.linalg.inv(S)
    d2 = np.einsum("mi,mij,mj->m", y, S_inv, y)
    K = P @ Ht @ S_inv  # K = P H^T S^-1
    x = x + np.einsum("mik,mk->mi", K, y)
    IKH = np.eye(_N) - K @ H
    # P = (I - K H) P (I - K H)^T + K R K^T (Joseph form, stays symmetric positive definite)
    P = IKH @ P @ np.swapaxes(IKH, 1, 2) + K @ R @ np.swapaxes(K, 1, 2)
    P = 0.5 * (P + np.swapaxes(P, 1, 2))
    return x, P, d2


# --------------------------------------------------------------------------- validation


#: Process noise of a tag's height between fixes (m^2/s, a random walk): after 1 s without a
#: 3D fix a known height is worth +-0.22 m, after 5 s +-0.5 m (a drone climbing, a tag lifted
#: from a desk to a shelf).
HEIGHT_WALK_M2_PER_S = 0.05


def height_filter(
    z_m: np.ndarray,
    var_m2: np.ndarray,
    dt_s: np.ndarray,
    z_obs_m: np.ndarray | None = None,
    obs_var_m2: np.ndarray | None = None,
    *,
    q_m2_per_s: float = HEIGHT_WALK_M2_PER_S,
) -> tuple[np.ndarray, np.ndarray]:
    """One step of the scalar random-walk Kalman filter of tag heights, batched.

    Predict ``P = P + q dt``; then, where ``z_obs_m`` is finite (the z of a 3D fix with
    variance ``obs_var_m2``), update ``K = P / (P + R)``, ``z = z + K (z_obs - z)``,
    ``P = (1 - K) P``. A first height (``var_m2`` inf) takes the observation as it is.

    Parameters
    ----------
    z_m, var_m2, dt_s : (n,) float, the heights, their variances and the time since them.
    z_obs_m, obs_var_m2 : (n,) float or None (predict only), NaN where there is no observation.

    Returns
    -------
    (z_m, var_m2) : (n,) float each.
    """
    z = np.asarray(z_m, dtype=float).copy()
    P = np.asarray(var_m2, dtype=float) + float(q_m2_per_s) * np.maximum(np.asarray(dt_s, dtype=float), 0.0)
    if z_obs_m is None:
        return z, P
    zo = np.asarray(z_obs_m, dtype=float)
    R = np.asarray(obs_var_m2, dtype=float)
    seen = np.isfinite(zo) & np.isfinite(R)
    first = seen & ~np.isfinite(P)
    with np.errstate(invalid="ignore", divide="ignore"):
        K = np.where(seen & ~first, P / (P + R), 0.0)
    z = np.where(first, zo, z + K * np.where(seen, zo - z, 0.0))
    P = np.where(first, R, (1.0 - K) * P)
    return z, P


def height_step(z_m: float, var_m2: float, dt_s: float, z_obs_m: float | None = None,
                obs_var_m2: float | None = None, *, q_m2_per_s: float = HEIGHT_WALK_M2_PER_S) -> tuple[float, float]:
    """:func:`height_filter` for one tag in plain floats (the engine's per-report path, where
    a numpy call per report would cost more than the filter)."""
    P = var_m2 + q_m2_per_s * max(dt_s, 0.0)
    if z_obs_m is None or obs_var_m2 is None or not (math.isfinite(z_obs_m) and math.isfinite(obs_var_m2)):
        return z_m, P
    if not math.isfinite(P):
        return z_obs_m, obs_var_m2
    K = P / (P + obs_var_m2)
    return z_m + K * (z_obs_m - z_m), (1.0 - K) * P


def _as_ids(track_ids) -> list[str]:
    if isinstance(track_ids, (str, bytes)):
        raise ValueError("Expected track_ids as a sequence of ids, got a single string")
    return [str(t) for t in track_ids]


def _as_times(t_s, n: int) -> np.ndarray:
    t = np.asarray(t_s, dtype=float).reshape(-1) if np.ndim(t_s) else np.full(n, float(t_s))
    if t.shape != (n,):
        raise ValueError(f"Expected t_s of shape ({n},) matching track_ids, got {t.shape}")
    if not np.isfinite(t).all():
        raise ValueError("Expected finite t_s, got NaN or inf")
    return t


def _as_per_input(value, n: int, name: str, *, positive: bool) -> np.ndarray:
    v = np.asarray(value, dtype=float)
    if v.ndim == 0:
        v = np.full(n, float(v))
    if v.shape != (n,):
        raise ValueError(f"Expected {name} as a float or shape ({n},), got {v.shape}")
    if not np.isfinite(v).all() or (positive and (v <= 0).any()):
        raise ValueError(f"Expected finite{' positive' if positive else ''} {name}, got {v}")
    return v


def _order_rounds(slots: np.ndarray, t: np.ndarray) -> list[np.ndarray]:
    """Input indices per round: round k holds the k-th input (in time) of every track."""
    if slots.size <= 1 or np.unique(slots).size == slots.size:
        return [np.arange(slots.size)] if slots.size else []  # one round, no sorting needed
    order = np.lexsort((t, slots))  # by slot, then time; stable for equal times
    s = slots[order]
    first = np.r_[True, s[1:] != s[:-1]]
    start = np.maximum.accumulate(np.where(first, np.arange(s.size), 0))
    rank = np.arange(s.size) - start
    return [order[rank == k] for k in range(int(rank.max()) + 1)] if s.size else []


# --------------------------------------------------------------------------- tracker


class PositionTracker:
    """Constant-velocity Kalman filter on [x, y, vx, vy] per track, with the real dt.

    Tracks are created by their first measurement and kept in struct-of-arrays storage, so
    one round of distinct tracks is one batched predict / update.

    Parameters
    ----------
    settings : TrackerSettings or None (defaults).
    """

    def __init__(self, settings: TrackerSettings | None = None):
        self.settings = settings if settings is not None else TrackerSettings()
        if not isinstance(self.settings, TrackerSettings):
            raise ValueError(f"Expected TrackerSettings, got {type(self.settings).__name__}")
        self._gate_fix = float(chi2.ppf(self.settings.gate_probability, 2))
        self._gate_range = float(chi2.ppf(self.settings.gate_probability, 1))
        self._slot: dict[str, int] = {}
        self._free: list[int] = []
        self._x = np.zeros((0, _N))
        self._P = np.zeros((0, _N, _N))
        self._t = np.zeros(0)
        self._status = np.zeros(0, dtype=np.int8)
        self._n_accepted = np.zeros(0, dtype=np.int64)
        # Outcomes of the last restart_window updates, bit set = rejected (newest bit 0).
        self._rejections = np.zeros(0, dtype=np.int64)
        # Range-only initialisation: per slot, anchor key -> (t, anchor xyz, range, sigma, h).
        self._pending: dict[int, dict[tuple, tuple]] = {}

    # ---------------------------------------------------------------- public

    def update(
        self,
        track_ids: Sequence[str],
        t_s: np.ndarray,
        z_m: np.ndarray,
        R_m2: np.ndarray,
    ) -> TrackUpdate:
        """Update tracks with position fixes.

        Parameters
        ----------
        track_ids : (n,) str; several inputs may share a track (applied in time order).
        t_s : (n,) float, measurement times in seconds.
        z_m : (n, 2) float, fixed positions x, y.
        R_m2 : (n, 2, 2) float, their covariances (symmetric positive definite).

        Returns
        -------
        TrackUpdate, rows in input order. A track's first fix (or the first after a gap of
        more than ``max_gap_s``, or the fix that makes ``restart_rejections`` rejections
        in the window) starts it at ``z`` with zero velocity.
        """
        ids = _as_ids(track_ids)
        n = len(ids)
        t = _as_times(t_s, n)
        z, R = self._check_fixes(np.asarray(z_m, dtype=float), np.asarray(R_m2, dtype=float), n)
        slots = self._slots_for(ids)
        out = _Output(n)
        for idx in _order_rounds(slots, t):
            self._fix_round(idx, slots[idx], t[idx], z[idx], R[idx], out)
        return out.result()

    @staticmethod
    def _check_fixes(z: np.ndarray, R: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        if z.shape != (n, 2):
            raise ValueError(f"Expected z_m of shape ({n}, 2), got {z.shape}")
        if R.shape != (n, 2, 2):
            raise ValueError(f"Expected R_m2 of shape ({n}, 2, 2), got {R.shape}")
        if not (np.isfinite(z).all() and np.isfinite(R).all()):
            raise ValueError("Expected finite z_m and R_m2, got NaN or inf")
        det = R[:, 0, 0] * R[:, 1, 1] - R[:, 0, 1] * R[:, 1, 0]
        asym = np.abs(R[:, 0, 1] - R[:, 1, 0])
        if not ((R[:, 0, 0] > 0).all() and (det > 0).all()
                and (asym <= 1e-9 * (R[:, 0, 0] + R[:, 1, 1])).all()):
            raise ValueError("Expected symmetric positive definite R_m2")
        return z, R

    def update_range(
        self,
        track_ids: Sequence[str],
        t_s: np.ndarray,
        anchor_positions_m: np.ndarray,
        ranges_m: np.ndarray,
        range_sigma_m: np.ndarray | float,
        *,
        tag_height_m: float | np.ndarray = 1.0,
    ) -> TrackUpdate:
        """Update tracks with one range each (range-only extended Kalman filter).

        ``h(x) = ||(x, y, tag_height) - anchor|| + b``,
        ``H = [(x - ax) / r, (y - ay) / r, 0, 0, 1]`` at the prediction (r the distance,
        b the range offset); the gate is on the 1-dof innovation.

        A track without a state collects ranges until ``_RANGE_INIT_MIN_ANCHORS`` (3)
        distinct anchors were ranged within ``max_gap_s``, then starts from
        ``solve_ranges`` on the latest range to each (2D, the tag height fixed), with the
        fix covariance widened by ``initial_speed_sigma_mps * span`` for the motion during
        the ``span`` seconds the ranges took. Until then its rows are NaN with
        ``accepted`` False; the range that completes the set is reported accepted.

        Parameters
        ----------
        track_ids : (n,) str
        t_s : (n,) float, seconds.
        anchor_positions_m : (n, 3) float, the ranged anchor of each input.
        ranges_m : (n,) float >= 0.
        range_sigma_m : float or (n,) float > 0, 1-sigma of each range.
        tag_height_m : float or (n,) float, z of the tag.
        """
        ids = _as_ids(track_ids)
        n = len(ids)
        t = _as_times(t_s, n)
        a = np.asarray(anchor_positions_m, dtype=float)
        if a.shape != (n, 3) or not np.isfinite(a).all():
            raise ValueError(f"Expected finite anchor_positions_m of shape ({n}, 3), got {a.shape}")
        d = _as_per_input(ranges_m, n, "ranges_m", positive=False)
        if (d < 0).any():
            raise ValueError(f"Expected non-negative ranges_m, got minimum {d.min()}")
        sig = _as_per_input(range_sigma_m, n, "range_sigma_m", positive=True)
        h = _as_per_input(tag_height_m, n, "tag_height_m", positive=False)
        slots = self._slots_for(ids)
        out = _Output(n)
        for idx in _order_rounds(slots, t):
            self._range_round(idx, slots[idx], t, a, d, sig, h, out)
        return out.result()

    def update_mixed(
        self,
        track_ids: Sequence[str],
        t_s: np.ndarray,
        is_range: np.ndarray,
        *,
        z_m: np.ndarray,
        R_m2: np.ndarray,
        anchor_positions_m: np.ndarray,
        ranges_m: np.ndarray,
        range_sigma_m: np.ndarray | float,
        tag_height_m: float | np.ndarray = 1.0,
        alternative_z_m: np.ndarray | None = None,
        branch_R_m2: np.ndarray | None = None,
    ) -> TrackUpdate:
        """One time-ordered stream mixing position fixes and single ranges: each track's
        inputs are applied in time order whatever their kind (inputs of equal time in input
        order), as :meth:`update` and :meth:`update_range` one input at a time would.

        Mirror branches (:mod:`app.estimation.mirror`): ``alternative_z_m`` (n, 2) the other
        branch of an ambiguous fix (NaN rows: none) and ``branch_R_m2`` (n, 2, 2) each
        branch's own covariance (R being the widened one that covers both). A running track
        takes the branch its prediction agrees with, ``d2 = y^T (H P H^T + R_b)^-1 y``
        smaller by ``BRANCH_CHI2``, with the branch's own covariance; otherwise the fix as
        given, with R.

        is_range : (n,) bool, which inputs are ranges. Fix rows of ``z_m`` (n, 2) and
        ``R_m2`` (n, 2, 2) and range rows of ``anchor_positions_m`` (n, 3), ``ranges_m``
        (n,), ``range_sigma_m`` and ``tag_height_m`` are read; the others may hold anything
        finite (zeros; an identity R).
        """
        ids = _as_ids(track_ids)
        n = len(ids)
        t = _as_times(t_s, n)
        kind = np.asarray(is_range, dtype=bool).reshape(-1)
        if kind.shape != (n,):
            raise ValueError(f"Expected is_range of shape ({n},), got {kind.shape}")
        z, R = self._check_fixes(np.asarray(z_m, dtype=float)[~kind], np.asarray(R_m2, dtype=float)[~kind],
                                 int((~kind).sum()))
        zf = np.zeros((n, 2))
        Rf = np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
        zf[~kind], Rf[~kind] = z, R
        a = np.asarray(anchor_positions_m, dtype=float)
        if a.shape != (n, 3) or not np.isfinite(a[kind]).all():
            raise ValueError(f"Expected finite anchor_positions_m of shape ({n}, 3), got {a.shape}")
        d = _as_per_input(np.where(kind, ranges_m, 0.0), n, "ranges_m", positive=False)
        if (d < 0).any():
            raise ValueError(f"Expected non-negative ranges_m, got minimum {d.min()}")
        sig = _as_per_input(np.where(kind, range_sigma_m, 1.0), n, "range_sigma_m", positive=True)
        h = _as_per_input(tag_height_m, n, "tag_height_m", positive=False)
        alt = np.full((n, 2), np.nan) if alternative_z_m is None else np.asarray(alternative_z_m, dtype=float)
        Rb = Rf.copy() if branch_R_m2 is None else np.asarray(branch_R_m2, dtype=float)
        if alt.shape != (n, 2) or Rb.shape != (n, 2, 2):
            raise ValueError(f"Expected alternative_z_m of shape ({n}, 2) and branch_R_m2 of shape ({n}, 2, 2)")
        has_alt = np.isfinite(alt).all(axis=1) & ~kind & np.isfinite(Rb).all(axis=(1, 2))
        slots = self._slots_for(ids)
        out = _Output(n)
        for idx in _order_rounds(slots, t):
            ranged = kind[idx]
            if (~ranged).any():
                fix = idx[~ranged]
                if has_alt[fix].any():
                    self._choose_branch(fix[has_alt[fix]], slots, t, zf, Rf, alt, Rb, out)
                self._fix_round(fix, slots[fix], t[fix], zf[fix], Rf[fix], out)
            if ranged.any():
                rng = idx[ranged]
                self._range_round(rng, slots[rng], t, a, d, sig, h, out)
        return out.result()

    def _choose_branch(self, idx, slots, t, zf, Rf, alt, Rb, out) -> None:
        """Where a running track's prediction decides between an ambiguous fix's branches,
        put the chosen branch and its own covariance in ``zf``, ``Rf`` (in place)."""
        s = slots[idx]
        dt = t[idx] - self._t[s]
        running = (self._status[s] == _TRACKING) & (dt >= 0) & (dt <= self.settings.max_gap_s)
        if not running.any():
            return
        idx, s, dt = idx[running], s[running], dt[running]
        x, P = _predict(self._x[s], self._P[s], dt, self.settings)
        S = P[:, :2, :2] + Rb[idx]
        S_inv = np.linalg.inv(S)

        def d2(z):
            y = z - x[:, :2]
            return np.einsum("mi,mij,mj->m", y, S_inv, y)

        own, other = d2(zf[idx]), d2(alt[idx])
        keep = own + BRANCH_CHI2 < other
        swap = other + BRANCH_CHI2 < own
        zf[idx[swap]] = alt[idx[swap]]
        decided = keep | swap
        Rf[idx[decided]] = Rb[idx[decided]]
        out.branch[idx[keep]] = 1
        out.branch[idx[swap]] = 2

    def _fix_round(self, idx, s, ti, zi, Ri, out) -> None:
        """One round of fixes (distinct tracks)."""
        H = np.zeros((1, 2, _N))
        H[0, 0, 0] = H[0, 1, 1] = 1.0  # H = [I 0]: a fix does not see the range offset
        dt = ti - self._t[s]
        tracking = self._status[s] == _TRACKING
        stale = tracking & (dt < 0)
        start = ~tracking | (dt > self.settings.max_gap_s)
        run = ~stale & ~start
        if run.any():
            r = np.flatnonzero(run)
            sr = s[r]
            x, P = _predict(self._x[sr], self._P[sr], dt[r], self.settings)
            y = zi[r] - x[:, :2]  # y = z - H x
            xu, Pu, d2 = _kalman_update(x, P, y, np.broadcast_to(H, (r.size, 2, _N)), Ri[r])
            accept, restart = self._gate(sr, xu, Pu, x, P, ti[r], d2, self._gate_fix)
            out.mahalanobis[idx[r]] = d2
            out.accepted[idx[r]] = accept
            start[r[restart]] = True  # restarted from this fix below
        if start.any():
            self._start_from_fix(s[start], ti[start], zi[start], Ri[start])
            out.accepted[idx[start]] = True
        out.fill(idx, self._x[s], self._P[s])

    def _range_round(self, idx, s, t, a, d, sig, h, out) -> None:
        """One round of single ranges (distinct tracks); t, a, d, sig, h indexed by input."""
        ti = t[idx]
        dt = ti - self._t[s]
        tracking = self._status[s] == _TRACKING
        stale = tracking & (dt < 0)
        gap = tracking & (dt > self.settings.max_gap_s)
        self._status[s[gap]] = _PENDING
        run = tracking & ~stale & ~gap
        if run.any():
            r = np.flatnonzero(run)
            sr, ir = s[r], idx[r]
            x, P = _predict(self._x[sr], self._P[sr], dt[r], self.settings)
            diff = np.column_stack([x[:, 0] - a[ir, 0], x[:, 1] - a[ir, 1], h[ir] - a[ir, 2]])
            dist = np.maximum(np.linalg.norm(diff, axis=1), _MIN_RANGE_M)
            H = np.zeros((r.size, 1, _N))
            H[:, 0, :2] = diff[:, :2] / dist[:, None]  # H = dh/dx at the prediction
            H[:, 0, _B] = 1.0
            y = (d[ir] - dist - x[:, _B])[:, None]  # y = z - h(x), h = ||p - a|| + b
            xu, Pu, d2 = _kalman_update(x, P, y, H, (sig[ir] ** 2)[:, None, None])
            accept, restart = self._gate(sr, xu, Pu, x, P, ti[r], d2, self._gate_range)
            out.mahalanobis[ir] = d2
            out.accepted[ir] = accept
            self._status[sr[restart]] = _PENDING
            for slot in sr[restart]:
                self._pending[int(slot)] = {}
        # Tracks without a state: collect this range, start when enough anchors.
        for k in np.flatnonzero(self._status[s] == _PENDING):
            i = int(idx[k])
            out.accepted[i] = self._collect_range(int(s[k]), t[i], a[i], d[i], sig[i], h[i])
        ok = self._status[s] == _TRACKING
        out.fill(idx[ok], self._x[s[ok]], self._P[s[ok]])

    def forget(self, track_id) -> None:
        """Drop a track (no error if unknown)."""
        slot = self._slot.pop(str(track_id), None)
        if slot is not None:
            self._status[slot] = _FREE
            self._pending.pop(slot, None)
            self._free.append(slot)

    def state(self, track_id) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(x (4,) [x, y, vx, vy], P (4, 4), t_s) of a track; None if unknown or not
        initialised."""
        slot = self._slot.get(str(track_id))
        if slot is None or self._status[slot] != _TRACKING:
            return None
        return self._x[slot, :4].copy(), self._P[slot, :4, :4].copy(), float(self._t[slot])

    def range_bias(self, track_id) -> tuple[float, float] | None:
        """(b_m, variance_m2) of a track's range offset; None if unknown or not initialised."""
        slot = self._slot.get(str(track_id))
        if slot is None or self._status[slot] != _TRACKING:
            return None
        return float(self._x[slot, _B]), float(self._P[slot, _B, _B])

    @property
    def n_slots(self) -> int:
        """Storage rows held (tracks and free slots): stays flat while forgotten tracks'
        slots are reused."""
        return int(self._t.size)

    @property
    def track_ids(self) -> list[str]:
        """Ids of the tracks held (initialised or collecting ranges)."""
        return list(self._slot)

    # ---------------------------------------------------------------- internals

    def _slots_for(self, ids: list[str]) -> np.ndarray:
        slots = np.empty(len(ids), dtype=np.int64)
        for i, tid in enumerate(ids):
            slot = self._slot.get(tid)
            if slot is None:
                slot = self._new_slot()
                self._slot[tid] = slot
            slots[i] = slot
        return slots

    def _new_slot(self) -> int:
        if self._free:
            slot = self._free.pop()
        else:
            slot = self._t.size
            grow = max(8, slot)  # all slots in use: double the storage
            self._x = np.concatenate([self._x, np.zeros((grow, _N))])
            self._P = np.concatenate([self._P, np.zeros((grow, _N, _N))])
            self._t = np.concatenate([self._t, np.zeros(grow)])
            self._status = np.concatenate([self._status, np.zeros(grow, dtype=np.int8)])
            self._n_accepted = np.concatenate([self._n_accepted, np.zeros(grow, np.int64)])
            self._rejections = np.concatenate([self._rejections, np.zeros(grow, np.int64)])
            self._free.extend(range(slot + grow - 1, slot, -1))
        self._status[slot] = _PENDING
        self._n_accepted[slot] = self._rejections[slot] = 0
        self._pending[slot] = {}
        return slot

    def _gate(self, slots, x_upd, P_upd, x_pred, P_pred, t, d2, threshold):
        """Accept or reject each update and commit the state (a rejected row keeps the
        prediction). Returns (accept, restart) (m,) bool; restart: the rejection run is full.
        """
        cfg = self.settings
        gate_open = self._n_accepted[slots] < cfg.converged_updates
        accept = gate_open | (d2 <= threshold)
        self._x[slots] = np.where(accept[:, None], x_upd, x_pred)
        self._P[slots] = np.where(accept[:, None, None], P_upd, P_pred)
        self._t[slots] = t
        self._n_accepted[slots] += accept
        window = (1 << cfg.restart_window) - 1
        history = ((self._rejections[slots] << 1) | (~accept).astype(np.int64)) & window
        self._rejections[slots] = history
        return accept, np.bitwise_count(history) >= cfg.restart_rejections

    def _initial_P(self, m: int, position_P: np.ndarray) -> np.ndarray:
        """P of a new track (m, 5, 5): the position part given, v and b from the settings."""
        P = np.zeros((m, _N, _N))
        P[:, :2, :2] = position_P
        P[:, 2, 2] = P[:, 3, 3] = self.settings.initial_speed_sigma_mps**2
        P[:, _B, _B] = self.settings.range_bias_sigma_m**2
        return P

    def _start_from_fix(self, slots, t, z, R) -> None:
        self._x[slots] = np.column_stack([z, np.zeros((slots.size, _N - 2))])
        self._P[slots] = self._initial_P(slots.size, R)
        self._t[slots] = t
        self._status[slots] = _TRACKING
        self._n_accepted[slots] = 1
        self._rejections[slots] = 0
        for slot in slots:
            self._pending.pop(int(slot), None)

    def _collect_range(self, slot, t, anchor, dist, sigma, height) -> bool:
        """Add a range to a track without a state; start it when enough anchors. True if so."""
        buf = self._pending.setdefault(slot, {})
        key = tuple(np.round(anchor, _ANCHOR_KEY_DECIMALS))
        old = buf.get(key)
        if old is None or old[0] <= t:
            buf[key] = (t, anchor, dist, sigma, height)
        t_last = max(e[0] for e in buf.values())
        for k in [k for k, e in buf.items() if e[0] < t_last - self.settings.max_gap_s]:
            del buf[k]
        if len(buf) < _RANGE_INIT_MIN_ANCHORS:
            return False
        entries = sorted(buf.values(), key=lambda e: e[0])
        anchors = np.array([e[1] for e in entries])
        ranges = np.array([[e[2] for e in entries]])
        sig = np.array([e[3] for e in entries])
        sigma_ref = float(np.sqrt(np.mean(sig**2)))
        sol = solve_ranges(
            anchors, ranges, weights=(sigma_ref / sig)[None, :] ** 2,
            tag_height_m=entries[-1][4], dimension="2d", range_sigma_m=sigma_ref,
        )
        if sol.status[0] != STATUS.OK:
            return False  # e.g. collinear anchors: wait for more
        span = t_last - entries[0][0]
        # The tag moved while the ranges were taken: widen the fix by speed x span.
        spread_m = self.settings.initial_speed_sigma_mps * span
        P_xy = sol.covariance_m2[0, :2, :2] + spread_m**2 * np.eye(2)
        self._x[slot] = [sol.position_m[0, 0], sol.position_m[0, 1], 0.0, 0.0, 0.0]
        self._P[slot] = self._initial_P(1, P_xy)[0]
        self._t[slot] = t_last
        self._status[slot] = _TRACKING
        self._n_accepted[slot] = 0  # the gate stays open for the first converged_updates
        self._rejections[slot] = 0
        self._pending.pop(slot, None)
        return True


class _Output:
    """Output arrays, NaN until filled."""

    def __init__(self, n: int):
        self.position = np.full((n, 2), np.nan)
        self.covariance = np.full((n, 2, 2), np.nan)
        self.velocity = np.full((n, 2), np.nan)
        self.accepted = np.zeros(n, dtype=bool)
        self.mahalanobis = np.full(n, np.nan)
        self.branch = np.zeros(n, dtype=np.int8)

    def fill(self, idx, x, P) -> None:
        self.position[idx] = x[:, :2]
        self.velocity[idx] = x[:, 2:4]
        self.covariance[idx] = P[:, :2, :2]

    def result(self) -> TrackUpdate:
        return TrackUpdate(self.position, self.covariance, self.velocity, self.accepted,
                           self.mahalanobis, self.branch)
