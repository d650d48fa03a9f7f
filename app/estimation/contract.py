"""The one contract every locating method of the core follows (Stone Soup's one interface
over every implementation; scikit-learn's fit/predict and ``get_params``).

- A method is an estimator class: ``__init__`` stores keyword-only settings (``get_params``
  returns them), ``fit(survey: Survey) -> self`` learns what it needs from the one survey
  shape (learned state ends in ``_``; a method that needs no survey only keeps the anchors),
  and ``predict(batch) -> Estimate`` locates a batch: a :class:`RangeBatch` for ranging
  methods (``kind = "uwb"``), a :class:`ScanBatch` for WiFi methods (``kind = "wifi"``).
- Every ``predict`` returns an :class:`Estimate`: positions, horizontal covariances, one
  :class:`SolveStatus` per row, per-column used and NLOS masks, a method label per row and
  quality figures. "No solution" is a status, never an exception; bad input raises.
- :mod:`app.estimation.methods` registers the methods by name; the engine, the settings, the
  site settings API and ``locus eval`` all read that registry.

Shapes: n reports (rows), m anchors (UWB columns, one floor) or a access points (WiFi
columns); metres, dBm, seconds.
"""

from __future__ import annotations

import enum
from types import SimpleNamespace
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Estimate", "RangeBatch", "ScanBatch", "SolveStatus", "Survey", "get_params"]


class SolveStatus(enum.IntEnum):
    """Outcome of one row (a status on the result, never an exception)."""

    OK = 0
    TOO_FEW_RANGES = 1
    DEGENERATE_GEOMETRY = 2
    NOT_CONVERGED = 3
    # WiFi: nothing heard, or no AP heard in common with the survey.
    NO_SIGNAL = 4
    # The method learns from a survey and the site's survey gave it nothing to learn.
    NOT_FITTED = 5
    # Ranging: no subset of >= 3 of the report's ranges agrees on one position
    # (:mod:`app.estimation.consensus`): wild ranges, no fix from them.
    INCONSISTENT_RANGES = 6


#: The statuses as plain ints, for array code: an array compared with an IntEnum member makes
#: numpy look the member's array protocol up through Enum's ``__getattr__`` (5x an int's cost,
#: dozens of times per solve).
STATUS = SimpleNamespace(**{status.name: int(status) for status in SolveStatus})


def get_params(estimator) -> dict:
    """The keyword settings an estimator was built with (scikit-learn's ``get_params``)."""
    import inspect

    names = [p.name for p in inspect.signature(type(estimator).__init__).parameters.values()
             if p.kind == p.KEYWORD_ONLY]
    return {name: getattr(estimator, name) for name in names}


@dataclass(frozen=True)
class Estimate:
    """A batch of fixes from any method.

    Attributes
    ----------
    position_m : (n, 3) float
        x, y, z; NaN rows where the status is not OK; z NaN where the method does not
        estimate it (the tag height is then the caller's).
    covariance_m2 : (n, 2, 2) float
        Horizontal covariance, symmetric positive semi-definite; NaN where the status is not
        OK or the method states none (a centroid, a fingerprint vote).
    status : (n,) int8, :class:`SolveStatus` values.
    method : (n,) object, the label each fix is reported under (``"uwb"``, ``"uwb_nlos"``, ...).
    used_mask : (n, m) bool, the columns (anchors or APs) that entered each fix.
    nlos_mask : (n, m) bool, the columns judged NLOS (always False for WiFi).
    los_only : (n,) bool, the fix used LOS measurements only.
    floor : (n,) object or None, the floor a WiFi method chose; None for ranging methods
        (the engine knows the floor of the anchors).
    quality : mapping name -> (n,) array, per-row figures (GDOP, residual RMS, ...); NaN
        (or None in object arrays) where a row has none.
    """

    position_m: np.ndarray
    covariance_m2: np.ndarray
    status: np.ndarray
    method: np.ndarray
    used_mask: np.ndarray
    nlos_mask: np.ndarray
    los_only: np.ndarray
    floor: np.ndarray | None = None
    quality: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        n = self.status.shape[0]
        shapes = {"position_m": (n, 3), "covariance_m2": (n, 2, 2), "method": (n,), "los_only": (n,)}
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"Expected {name} of shape {shape}, got {getattr(self, name).shape}")
        if self.used_mask.shape[0] != n or self.nlos_mask.shape != self.used_mask.shape:
            raise ValueError(f"Expected used_mask and nlos_mask of shape ({n}, m), got "
                             f"{self.used_mask.shape} and {self.nlos_mask.shape}")

    @property
    def n(self) -> int:
        return int(self.status.shape[0])

    @property
    def ok(self) -> np.ndarray:
        """(n,) bool, status == OK."""
        return self.status == SolveStatus.OK

    @property
    def los_count(self) -> np.ndarray:
        """(n,) int, LOS columns used."""
        return (self.used_mask & ~self.nlos_mask).sum(axis=1)

    @property
    def accuracy_m(self) -> np.ndarray:
        """(n,) 1-sigma horizontal radius (DRMS) ``sqrt(tr P)``; NaN without a covariance."""
        trace = self.covariance_m2[:, 0, 0] + self.covariance_m2[:, 1, 1]
        return np.sqrt(np.maximum(trace, 0.0))

    @classmethod
    def failed(cls, n: int, m: int, status: int, *, label: str = "") -> Estimate:
        """n rows that all failed with ``status``."""
        return cls(
            position_m=np.full((n, 3), np.nan), covariance_m2=np.full((n, 2, 2), np.nan),
            status=np.full(n, int(status), dtype=np.int8), method=np.full(n, label, dtype=object),
            used_mask=np.zeros((n, m), dtype=bool), nlos_mask=np.zeros((n, m), dtype=bool),
            los_only=np.zeros(n, dtype=bool),
        )

    def take(self, rows) -> Estimate:
        """The rows ``rows`` (indices or a boolean mask)."""
        return Estimate(
            position_m=self.position_m[rows], covariance_m2=self.covariance_m2[rows], status=self.status[rows],
            method=self.method[rows], used_mask=self.used_mask[rows], nlos_mask=self.nlos_mask[rows],
            los_only=self.los_only[rows], floor=None if self.floor is None else self.floor[rows],
            quality={k: v[rows] for k, v in self.quality.items()},
        )

    def where(self, rows, other: Estimate) -> Estimate:
        """This estimate with ``rows`` (indices or mask) replaced by ``other``'s rows (``other``
        has exactly those rows); quality keys of either side, missing values NaN/None."""
        def put(mine, theirs):
            out = mine.copy()
            out[rows] = theirs
            return out

        quality = {}
        for key in dict.fromkeys([*self.quality, *other.quality]):
            mine = self.quality.get(key)
            theirs = other.quality.get(key)
            kind = (mine if mine is not None else theirs).dtype
            if mine is None:
                mine = np.full(self.n, None if kind == object else np.nan, dtype=kind if kind == object else float)
            if theirs is None:
                theirs = np.full(other.n, None if kind == object else np.nan, dtype=mine.dtype)
            if mine.dtype != object and theirs.dtype != object:
                mine = mine.astype(float)
            quality[key] = put(mine, theirs)
        floor = None
        if self.floor is not None or other.floor is not None:
            floor = put(self.floor if self.floor is not None else np.full(self.n, None, dtype=object),
                        other.floor if other.floor is not None else np.full(other.n, None, dtype=object))
        return Estimate(
            position_m=put(self.position_m, other.position_m),
            covariance_m2=put(self.covariance_m2, other.covariance_m2),
            status=put(self.status, other.status), method=put(self.method, other.method),
            used_mask=put(self.used_mask, other.used_mask), nlos_mask=put(self.nlos_mask, other.nlos_mask),
            los_only=put(self.los_only, other.los_only), floor=floor, quality=quality,
        )


@dataclass(frozen=True)
class RangeBatch:
    """What a ranging method is given: n reports over one floor's m anchors.

    ranges_m : (n, m) float >= 0, NaN where not measured.
    rx_power_dbm, fp_power_dbm : (n, m) float, NaN where a range has no diagnostics.
    tag_height_m : (n,) float, each tag's height (2D solves fix z to it).
    nlos_probability : (n, m) float, P(NLOS) from a window classifier where one judged the
        range (seed 001's SVMs), NaN elsewhere.
    range_sigma_m : float or None, the site's LOS ranging sigma as estimated from its own
        residuals (:mod:`app.estimation.ranging_noise`); None: each method's own
        ``range_sigma_m`` (the setting).
    tag_height_sigma_m : (n,) float >= 0 or None, the 1-sigma of each ``tag_height_m`` (0:
        known, such as a declared height); where given, the screened UWB methods solve in 3D
        where the ranges observe z better than that, and a 2D fix's covariance carries the
        height's error (``trilateration.solve_ranges``). None: every height is known.
    """

    ranges_m: np.ndarray
    rx_power_dbm: np.ndarray
    fp_power_dbm: np.ndarray
    tag_height_m: np.ndarray
    nlos_probability: np.ndarray
    range_sigma_m: float | None = None
    tag_height_sigma_m: np.ndarray | None = None

    @classmethod
    def of(cls, ranges_m, *, rx_power_dbm=None, fp_power_dbm=None, tag_height_m=1.0,
           nlos_probability=None) -> RangeBatch:
        """Checked arrays; omitted diagnostics and probabilities are NaN."""
        from app.estimation.checks import as_per_report

        d = np.asarray(ranges_m, dtype=float)
        if d.ndim == 1:
            d = d[None, :]
        if d.ndim != 2:
            raise ValueError(f"Expected ranges_m of shape (n, m), got {d.shape}")
        if np.isinf(d).any() or (d < 0).any():
            raise ValueError("Expected non-negative finite ranges_m (NaN = not measured)")
        n, m = d.shape

        def per_range(value, name):
            if value is None:
                return np.full((n, m), np.nan)
            v = np.asarray(value, dtype=float).reshape(-1, m) if np.ndim(value) else None
            if v is None or v.shape != (n, m):
                raise ValueError(f"Expected {name} of shape ({n}, {m}), got {np.shape(value)}")
            return v

        return cls(d, per_range(rx_power_dbm, "rx_power_dbm"), per_range(fp_power_dbm, "fp_power_dbm"),
                   as_per_report(tag_height_m, n, "tag_height_m"),
                   per_range(nlos_probability, "nlos_probability"))

    @property
    def n(self) -> int:
        return int(self.ranges_m.shape[0])

    def take(self, rows) -> RangeBatch:
        return RangeBatch(self.ranges_m[rows], self.rx_power_dbm[rows], self.fp_power_dbm[rows],
                          self.tag_height_m[rows], self.nlos_probability[rows], self.range_sigma_m,
                          None if self.tag_height_sigma_m is None else self.tag_height_sigma_m[rows])

    def sigma_or(self, default_m: float) -> float:
        """The batch's estimated ranging sigma where it has one, else ``default_m``."""
        return float(default_m) if self.range_sigma_m is None else float(self.range_sigma_m)


@dataclass(frozen=True)
class ScanBatch:
    """What a WiFi method is given: rss_dbm (q, a) dBm over the site's APs, NaN = not heard."""

    rss_dbm: np.ndarray

    @property
    def n(self) -> int:
        return int(self.rss_dbm.shape[0])

    def take(self, rows) -> ScanBatch:
        return ScanBatch(self.rss_dbm[rows])


@dataclass(frozen=True)
class Survey:
    """The one survey shape every method fits from: a site's survey as arrays.

    Ranging part (one floor; what UWB methods learn from):
    anchor_positions_m : (m, 3); anchor_is_primary : (m,) bool (FAUL's permanent anchors);
    los_sets : (z, 3) int, the anchor columns of each zone with a complete LOS-set;
    ranges_m : (s, m) float, surveyed range vectors, NaN = not measured;
    positions_m : (s, 2) float, where each was taken, NaN where not labelled;
    zones : (s,) int, row of ``los_sets`` of each vector's zone, -1 where none.

    WiFi part (the whole site):
    rss_dbm : (f, a) dBm, NaN = not heard; scan_positions_m : (f, 2); scan_floors : (f,)
    object; scan_rp_ids : (f,) object, the reference point of each scan (its floor and
    position where the survey named none). floor_buildings : mapping floor label -> building
    of the floors that name one (a multi-building site votes the building, then the floor).

    tag_height_m : float, the surveying tag's height.
    """

    anchor_positions_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    anchor_is_primary: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    los_sets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))
    ranges_m: np.ndarray | None = None
    positions_m: np.ndarray | None = None
    zones: np.ndarray | None = None
    rss_dbm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    scan_positions_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    scan_floors: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    scan_rp_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    tag_height_m: float = 1.0
    floor_buildings: Mapping | None = None

    def __post_init__(self):
        m = self.anchor_positions_m.shape[0]
        if self.ranges_m is None:
            object.__setattr__(self, "ranges_m", np.zeros((0, m)))
        s = self.ranges_m.shape[0]
        if self.positions_m is None:
            object.__setattr__(self, "positions_m", np.full((s, 2), np.nan))
        if self.zones is None:
            object.__setattr__(self, "zones", np.full(s, -1, dtype=np.int64))
        if self.ranges_m.shape != (s, m) or self.positions_m.shape != (s, 2) or self.zones.shape != (s,):
            raise ValueError(f"Expected ranges_m (s, {m}), positions_m (s, 2), zones (s,), got "
                             f"{self.ranges_m.shape}, {self.positions_m.shape}, {self.zones.shape}")
        f = self.rss_dbm.shape[0]
        if (self.scan_positions_m.shape != (f, 2) or self.scan_floors.shape != (f,)
                or self.scan_rp_ids.shape != (f,)):
            raise ValueError(f"Expected scan_positions_m ({f}, 2), scan_floors and scan_rp_ids ({f},)")

    @property
    def n_ranging(self) -> int:
        return int(self.ranges_m.shape[0])

    @property
    def n_scans(self) -> int:
        return int(self.rss_dbm.shape[0])
