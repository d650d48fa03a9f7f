"""The estimation pipeline every report goes through, in the server and in ``locus eval``.

Orchestration only: what a method does is the core's (:mod:`app.estimation.methods`); this
module turns a batch of reports into the core's arrays, runs the method's estimators, keeps
per-tag state and turns the estimates back into fixes. Per batch, as functions over
arrays of the whole batch:

1. ``_ranging``: a site's UWB reports become (n, m) arrays once, split by the floor most
   of each report's anchors are on; each floor is solved by the method's ranging
   estimators in turn (``auto``: FAUL where the floor's survey fitted it, the mitigated
   LOS screen for the rows FAUL cannot fix). Seed 001's window SVMs judge the ranges that
   carry a window (``samples_m``, or the tag's last ranges) when the site uses them.
2. ``_scans``: WiFi scans become one (n, a) matrix per site for the WiFi estimator.
3. ``_pair`` (in report order, per tag): a scan is remembered; it is a fix of its own only
   when the tag has had no UWB fix for ``wifi_fallback_after_s``; a UWB fix is paired with
   the tag's scan of the last ``pair_window_s``; ``_fuse`` / ``_select`` combine the pairs.
4. ``_track`` (``auto``): one time-ordered stream per site mixes the fixes and the ranges of
   reports too short for a fix (range-only EKF) into the tracker, so a batch of 2,048 gives
   the fixes one report at a time would.
5. ``_finish``: zones for the whole batch by point-in-polygon per floor, fixes, zone events.

Per-tag state is evicted once a tag has been silent for ``tag_idle_s`` of report time.
The engine keeps per-tag state, so one engine must see a tag's reports in order; the server
runs one engine per process behind a single consumer.
"""

from __future__ import annotations

import gc
import json
import time
from collections import OrderedDict, deque
from itertools import repeat
from operator import attrgetter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from app.estimation.contract import STATUS, Estimate, RangeBatch, ScanBatch, SolveStatus
from app.estimation.fusion import fuse_positions
from app.estimation.geometry import distance_to_polygon_m
from app.estimation.los_classifiers import DiagnosticsClassifier, NlosBiasModel, WindowStatisticsSvm
from app.estimation.methods import ESTIMATORS, METHODS, NLOS_CLASSIFIERS, build
from app.estimation.nlos import DEFAULT_POWER_THRESHOLD_DB, nlos_from_power
from app.estimation.nlos_calibration import PowerThresholdCalibration, SiteDiagnosticsClassifier, SiteScaleCalibration
from app.estimation.ranging_noise import RangingNoise, fix_residuals
from app.estimation.tracking import HEIGHT_WALK_M2_PER_S, PositionTracker, TrackerSettings, height_step
from app.locating.reports import Fix, Report, UwbReport, WifiScanReport, ZoneEvent
from app.locating.site_model import FloorModel, SiteModel

# Reasons for no fix that are choices, not failures: the method does not use that kind of
# report, or a fresh UWB fix made a WiFi scan redundant. `locus eval` does not score them.
EXCLUDED_UWB = "method_excludes_uwb"
EXCLUDED_WIFI = "method_excludes_wifi"
SUPERSEDED = "uwb_preferred"
NOT_SCORED = frozenset({EXCLUDED_UWB, EXCLUDED_WIFI, SUPERSEDED})
_ANCHOR_ID, _DISTANCE = attrgetter("anchor_id"), attrgetter("distance_m")
_RX, _FP = attrgetter("rx_power_dbm"), attrgetter("fp_power_dbm")
REASONS = {STATUS.NO_SIGNAL: "no_ap_in_common", STATUS.NOT_FITTED: "no_survey_model"}


@dataclass(frozen=True)
class EngineSettings:
    method: str = "auto"
    default_tag_height_m: float = 1.0
    # 1-sigma of the default height (tags that give none) and of a given one (CONTRACT §3's
    # height_m, the deployment's tag height); see ``_heights``.
    default_tag_height_sigma_m: float = 0.3
    tag_height_sigma_m: float = 0.0
    range_sigma_m: float = 0.05
    # Each floor's ranging sigma estimated from its own redundant fixes
    # (:mod:`app.estimation.ranging_noise`), ``range_sigma_m`` only until it is in.
    range_sigma_estimate: bool = True
    nlos_power_threshold_db: float = DEFAULT_POWER_THRESHOLD_DB
    nlos_weight: float = 0.1
    wifi_fallback_after_s: float = 2.0
    pair_window_s: float = 1.0
    # None: chosen per site from its survey (``training.survey_tau``).
    selection_tau: float | None = None
    # How ranges with diagnostics are judged: the rx - fp rule (one threshold for every radio), the
    # logistic model trained on the Kolakowski ranges (better there, tied to that hardware),
    # seed 001's per-anchor SVMs on windows of ``samples_m`` (trained from the site's
    # survey; ranges without a window fall back to the rule), "adaptive": the rule with
    # each floor's own threshold, fitted without labels on the ranges it has seen, or
    # "diagnostics_site": a logistic model on the diagnostics put on the floor's own scale.
    nlos_classifier: str = "rule"
    # Parameters for "diagnostics" (the document `locus model train-nlos --out` writes); None
    # = the shipped model.
    nlos_model: dict | None = None
    # A window assembled from a tag's successive single ranges to one anchor spans at most
    # this long (a tag walking at 1 m/s moves a metre); older ranges are not used.
    window_max_span_s: float = 1.0
    # k of the WiFi kNN; None = chosen by cross-validation on the site's survey.
    wifi_neighbors: int | None = None
    # A tag silent for this long (report time) loses its state: track, zone, WiFi memory.
    tag_idle_s: float = 600.0
    # Zone events: leave a zone only this far past its edge; count a change once it lasted
    # this long (report time). A site's settings may give its own.
    zone_margin_m: float = 0.3
    zone_dwell_s: float = 1.0
    # FAUL online updates (seed 000 §4.3), per site in its settings: off unless asked for.
    faul_online_updates: bool = False
    faul_online_max_per_zone: int = 2000
    tracker: TrackerSettings = field(default_factory=TrackerSettings)

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"Expected method in {sorted(METHODS)}, got {self.method!r}")
        if self.nlos_classifier not in NLOS_CLASSIFIERS:
            raise ValueError(f"Expected nlos_classifier in {NLOS_CLASSIFIERS}, got {self.nlos_classifier!r}")
        if not self.tag_idle_s > 0:
            raise ValueError(f"Expected tag_idle_s > 0, got {self.tag_idle_s}")

    @property
    def tracking(self) -> bool:
        return METHODS[self.method].tracking

    def estimator_settings(self) -> dict:
        """The settings as the mapping :func:`app.estimation.methods.build` reads."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "tracker"}

    @classmethod
    def from_settings(cls, settings, *, method: str | None = None) -> EngineSettings:
        """Every estimation setting of ``settings`` (:class:`app.config.Settings`): the one
        place the server and ``locus eval`` turn LOCUS_* settings into the engine's."""
        return cls(
            method=method or settings.method,
            default_tag_height_m=settings.default_tag_height_m,
            default_tag_height_sigma_m=settings.default_tag_height_sigma_m,
            tag_height_sigma_m=settings.tag_height_sigma_m,
            range_sigma_m=settings.range_sigma_m,
            range_sigma_estimate=settings.range_sigma_estimate,
            nlos_power_threshold_db=settings.nlos_power_threshold_db,
            nlos_weight=settings.nlos_weight,
            wifi_fallback_after_s=settings.wifi_fallback_after_s,
            nlos_classifier=settings.nlos_classifier,
            nlos_model=read_nlos_model(settings.nlos_model_path),
            selection_tau=settings.selection_tau,
            wifi_neighbors=settings.wifi_neighbors,
            tag_idle_s=settings.tag_idle_s,
            zone_margin_m=settings.zone_margin_m,
            zone_dwell_s=settings.zone_dwell_s,
            faul_online_updates=settings.faul_online_updates,
            faul_online_max_per_zone=settings.faul_online_max_per_zone,
        )


def read_nlos_model(path: str | None) -> dict | None:
    """A site's retrained NLOS model (``locus model train-nlos --out PATH``), checked at start."""
    if not path:
        return None
    doc = json.loads(Path(path).read_text())
    missing = {"classifier", "bias_correction"} - set(doc)
    if missing:
        raise ValueError(f"LOCUS_NLOS_MODEL_PATH={path}: expected a train-nlos document, it lacks {sorted(missing)}")
    DiagnosticsClassifier.from_dict(doc["classifier"])  # fails here, not on the first report
    NlosBiasModel.from_dict(doc["bias_correction"])
    return doc


@dataclass
class LocateResult:
    fixes: list[Fix] = field(default_factory=list)
    events: list[ZoneEvent] = field(default_factory=list)
    # Reports that gave no fix, by reason (for logs and `locus eval`).
    unfixed: dict[str, int] = field(default_factory=dict)
    # Index of each fix's report in the batch, parallel to ``fixes``.
    report_indices: list[int] = field(default_factory=list)
    # Per report in the batch: None when it gave a fix, else why not.
    reasons: list[str | None] = field(default_factory=list)
    # FAUL online updates (seed 000 §4.3) of sites that have them on: one per report whose
    # distance vector holds all three LOS-set distances of the zone FAUL identified.
    online_fingerprints: list[OnlineFingerprint] = field(default_factory=list)


@dataclass(frozen=True)
class OnlineFingerprint:
    """A located report's distance vector for its zone's distance database (seed 000 §4.3)."""

    report_index: int  # in the batch
    site_id: str
    zone_id: str
    distances_m: list[float]  # element i = the anchor with index i, 0 = not measured (CONTRACT §5)
    x_m: float  # where the report was located
    y_m: float
    max_per_zone: int


def window_screen(svm: WindowStatisticsSvm, floor: FloorModel, ranges_m: np.ndarray, cells, windows):
    """Seed 001's screen on the ranges that carry a window: (n, m) P(NLOS) in {0, 1} where
    a window was judged (NaN elsewhere), and the ranges with each judged window's mean in
    place of its distance ("a LOS window contributes its mean range"). ``cells``: (row,
    column) of each window."""
    p_nlos = np.full(ranges_m.shape, np.nan)
    if not windows:
        return p_nlos, ranges_m
    rows, cols = (np.array(v, dtype=int) for v in zip(*cells))
    windows_m = np.array(windows, dtype=float)
    anchor_ids = np.array(floor.anchor_ids, dtype=str)[cols]
    p_nlos[rows, cols] = svm.predict(windows_m, anchor_ids).astype(float)
    ranges_m = ranges_m.copy()
    ranges_m[rows, cols] = svm.window_range_m(windows_m)
    return p_nlos, ranges_m


class _Rows:
    """The batch's estimates, one row per report (the arrays every ladder step works on)."""

    def __init__(self, n: int):
        self.ok = np.zeros(n, dtype=bool)
        self.reason = np.full(n, "unlocated", dtype=object)
        self.xy = np.full((n, 2), np.nan)
        self.z = np.full(n, np.nan)
        self.P = np.full((n, 2, 2), np.nan)
        self.method = np.full(n, None, dtype=object)
        self.floor = np.full(n, None, dtype=object)
        self.used = np.full(n, None, dtype=object)  # tuples of anchor ids; None = none
        self.nlos = np.full(n, None, dtype=object)
        self.selected = np.zeros(n, dtype=bool)  # went through seed 001's selection
        self.los_only = np.zeros(n, dtype=bool)
        self.los_count = np.zeros(n, dtype=np.int64)
        # The ranging sigma each UWB report was located with (NaN: the setting's).
        self.range_sigma_m = np.full(n, np.nan)
        # The tag height each UWB report was located with (its round's, see _ranging).
        self.prior_z_m = np.full(n, np.nan)
        self.quality: dict[str, np.ndarray] = {}
        self.online: list[OnlineFingerprint] = []

    def fail(self, rows, reason: str) -> None:
        self.ok[rows] = False
        self.reason[rows] = reason

    def column(self, key: str, dtype=float) -> np.ndarray:
        if key not in self.quality:
            n = self.ok.size
            self.quality[key] = np.full(n, np.nan) if dtype is float else np.full(n, None, dtype=object)
        return self.quality[key]

    def put(self, rows: np.ndarray, est: Estimate, *, floor: str | None, column_ids: tuple, heights: np.ndarray):
        """Write ``est`` (its rows = ``rows``) with ``floor`` (None: the estimate's own)."""
        ok = est.ok
        good, bad = rows[ok], rows[~ok]
        status = est.status[~ok].tolist()
        self.fail(bad, np.array([REASONS.get(s) or SolveStatus(s).name.lower() for s in status], dtype=object)
                  if status else [])
        if not good.size:
            return
        self.ok[good] = True
        self.reason[good] = None
        self.xy[good] = est.position_m[ok, :2]
        z = est.position_m[ok, 2]
        self.z[good] = np.where(np.isfinite(z), z, heights[ok])
        self.P[good] = est.covariance_m2[ok]
        self.method[good] = est.method[ok]
        self.floor[good] = floor if floor is not None else est.floor[ok]
        self.used[good] = _ids_of(est.used_mask[ok], column_ids)
        self.nlos[good] = _ids_of(est.nlos_mask[ok], column_ids)
        self.los_only[good] = est.los_only[ok]
        self.los_count[good] = est.los_count[ok]
        for key, values in est.quality.items():
            self.column(key, object if values.dtype == object else float)[good] = values[ok]


def _height_rounds(batch: list, given: np.ndarray, default_var_m2: float) -> np.ndarray:
    """(n,) int: the round each report is located in (``MethodEngine._rounds``).

    A report that gives no height takes its tag's tracked height as the prior while that is
    surer than the default (variance below ``default_var_m2``); the tracked variance grows by
    ``HEIGHT_WALK_M2_PER_S`` a second, so once that growth since the tag's previous report
    alone reaches the default's, no fix of that report can make the prior: the report needs
    no new round. Otherwise it waits for the round after its tag's previous report. Reports
    that give a height, and a tag's first report, are in round 0. A tag's rounds never
    decrease along its reports, so its fixes feed its height in report order."""
    if default_var_m2 <= 0.0:
        return np.zeros(len(batch), dtype=np.int64)
    rounds = [0] * len(batch)
    q = HEIGHT_WALK_M2_PER_S
    last: dict[str, tuple[float, int]] = {}
    get = last.get
    for k in np.flatnonzero(~given).tolist():
        report = batch[k]
        tag_id, t_s = report.tag_id, report.timestamp_s
        previous = get(tag_id)
        r = 0
        if previous is not None:
            t_prev, r = previous
            # height_step's growth since the previous report, a lower bound of the prior's variance
            if not (t_s >= t_prev and q * (t_s - t_prev) >= default_var_m2):
                r += 1
            rounds[k] = r
        last[tag_id] = (t_s, r)
    return np.array(rounds, dtype=np.int64)


_ID_TUPLES: dict[tuple, dict[int, tuple]] = {}


def _ids_of(mask: np.ndarray, ids: tuple) -> np.ndarray:
    """(n,) object: each row's column ids as a tuple (rows sharing a mask share the tuple,
    remembered per anchor set across batches)."""
    out = np.full(mask.shape[0], None, dtype=object)
    if not ids or not mask.size:
        return out
    if mask.shape[1] > 62:
        for i, row in enumerate(mask):
            out[i] = tuple(ids[j] for j in np.flatnonzero(row).tolist())
        return out
    cache = _ID_TUPLES.get(ids)
    if cache is None:
        if len(_ID_TUPLES) > 1024:
            _ID_TUPLES.clear()
        cache = _ID_TUPLES[ids] = {}
    codes = mask.astype(np.int64) @ (np.int64(1) << np.arange(mask.shape[1], dtype=np.int64))
    unique, inverse = np.unique(codes, return_inverse=True)
    found = []
    for code in unique.tolist():
        names = cache.get(code)
        if names is None:
            names = cache[code] = tuple(ids[j] for j in range(len(ids)) if code >> j & 1)
        found.append(names)
    table = np.empty(len(found), dtype=object)
    for k, names in enumerate(found):
        table[k] = names
    return table[inverse.reshape(-1)]


@dataclass
class _TagState:
    last_s: float = -np.inf
    # The zone the tag is in as its events tell it, and a change not yet long enough to count.
    zone_id: str | None = None
    floor: str | None = None
    pending_zone: tuple[str | None, str | None] | None = None  # (zone, floor) seen since pending_since_s
    pending_since_s: float = 0.0
    last_uwb_fix_s: float = -np.inf
    wifi_s: float = -np.inf
    wifi: tuple | None = None  # (xy, P, floor, z, quality dict) of the tag's last scan fix
    # The tag's latest ranges per anchor, (timestamp_s, distance_m), newest last: the window
    # seed 001's SVM classifies when a report does not carry its own ``samples_m``.
    ranges: dict[str, deque] = field(default_factory=dict)
    tracks: set = field(default_factory=set)


class Engine:
    """The pipeline for every site; a site whose settings name a method or NLOS classifier of
    its own (``PUT /api/v1/sites/{id}/settings``) is located by an engine with those."""

    def __init__(self, site_models: Callable[[str], SiteModel | None], settings: EngineSettings | None = None):
        self._site_models = site_models
        self.settings = settings or EngineSettings()
        self._engines: dict[tuple[str, str], MethodEngine] = {}

    def _engine(self, method: str, nlos_classifier: str | None = None) -> MethodEngine:
        key = (method, nlos_classifier or self.settings.nlos_classifier)
        if key not in self._engines:
            self._engines[key] = MethodEngine(self._site_models,
                                              replace(self.settings, method=key[0], nlos_classifier=key[1]))
        return self._engines[key]

    def _site_key(self, site_id: str) -> tuple[str, str]:
        model = self._site_models(site_id)
        own_method = model.method if model is not None else None
        own_classifier = model.nlos_classifier if model is not None else None
        return own_method or self.settings.method, own_classifier or self.settings.nlos_classifier

    def locate(self, reports: Sequence[Report]) -> LocateResult:
        """Fixes for ``reports`` (in time order), with zone events."""
        # A batch allocates a handful of container objects per report (a fix, its lists and
        # quality dict), none of them cyclic. Left on, the cyclic collector would run dozens of
        # times per batch of 2,048 and traverse every live object each time (4 us of the ~6
        # per fix); paused, it runs once when the batch is done.
        paused = gc.isenabled()
        gc.disable()
        try:
            return self._locate(reports)
        finally:
            if paused:
                gc.enable()

    def _locate(self, reports: Sequence[Report]) -> LocateResult:
        by_method: dict[tuple[str, str], list[int]] = {}
        keys: dict[str, tuple[str, str]] = {}
        for i, report in enumerate(reports):
            key = keys.get(report.site_id)
            if key is None:
                key = keys[report.site_id] = self._site_key(report.site_id)
            by_method.setdefault(key, []).append(i)
        if len(by_method) <= 1:
            key = next(iter(by_method), (self.settings.method, self.settings.nlos_classifier))
            return self._engine(*key).locate(reports)
        merged = LocateResult(reasons=[None] * len(reports))
        placed: list[tuple[int, Fix]] = []
        for key, indices in by_method.items():
            part = self._engine(*key).locate([reports[i] for i in indices])
            placed += [(indices[k], fix) for k, fix in zip(part.report_indices, part.fixes)]
            merged.events += part.events
            for reason, count in part.unfixed.items():
                merged.unfixed[reason] = merged.unfixed.get(reason, 0) + count
            for k, reason in enumerate(part.reasons):
                merged.reasons[indices[k]] = reason
            merged.online_fingerprints += [replace(f, report_index=indices[f.report_index])
                                           for f in part.online_fingerprints]
        placed.sort(key=lambda item: item[0])
        merged.report_indices = [i for i, _ in placed]
        merged.fixes = [fix for _, fix in placed]
        merged.events.sort(key=lambda event: event.timestamp)
        return merged

    def forget_tag(self, tag_id: str) -> None:
        for engine in self._engines.values():
            engine.forget_tag(tag_id)

    def knows(self, tag_id: str) -> bool:
        """Whether the engine holds state for the tag (a tag it has not seen, or evicted, or
        one whose partition it only just took over, starts from :meth:`seed_zones`)."""
        return any(tag_id in engine._tags for engine in self._engines.values())

    def seed_zones(self, zones: dict[str, tuple[str, str | None, str | None]]) -> None:
        """Start tags the engine does not know in the zone they were last in
        (``{tag_id: (site_id, zone_id, floor)}``, as stored): after a restart, or a partition
        moving to this process, a tag already in a zone makes no second "enter"."""
        for tag_id, (site_id, zone_id, floor) in zones.items():
            self._engine(*self._site_key(site_id)).seed_zone(tag_id, zone_id, floor)

    def state_counts(self) -> dict[str, int]:
        """How many per-tag entries the engine holds (tag states, tracks, tracker slots)."""
        counts = {"tags": 0, "tracks": 0, "tracker_slots": 0}
        for engine in self._engines.values():
            for key, value in engine.state_counts().items():
                counts[key] += value
        return counts


class MethodEngine:
    """The pipeline of one method, with its per-tag state."""

    def __init__(self, site_models: Callable[[str], SiteModel | None], settings: EngineSettings | None = None):
        self._site_models = site_models
        self.settings = settings or EngineSettings()
        self.spec = METHODS[self.settings.method]
        self._params = self.settings.estimator_settings()
        self._tags: OrderedDict[str, _TagState] = OrderedDict()
        # Each tag's height as its 3D fixes tell it (tags that give none): (z_m, var_m2, t_s),
        # dropped with the tag's state.
        self._tag_heights: dict[str, tuple[float, float, float]] = {}
        self._trackers: dict[str, PositionTracker] = {}
        # Survey-free estimators per (site, version, floor, name): cheap, built on first use.
        self._plain: dict[tuple, object] = {}
        self._newest_s = -np.inf
        self._trained: dict[str, object] = {}  # the batch's snapshot of each site's models
        # Per (site, geometry, floor): the ranging sigma estimated from the fixes' residuals.
        self._noise: dict[tuple, RangingNoise] = {}
        # Per (site, geometry, floor), for nlos_classifier "adaptive": the rx - fp threshold
        # fitted on the floor's own unlabelled ranges (app.estimation.nlos_calibration).
        self._thresholds: dict[tuple, PowerThresholdCalibration] = {}
        # Per (site, geometry, floor), for "diagnostics_site": the floor's diagnostics scale.
        self._scales: dict[tuple, SiteScaleCalibration] = {}
        self._site_classifier: SiteDiagnosticsClassifier | None = None

    def state_counts(self) -> dict[str, int]:
        return {"tags": len(self._tags),
                "tracks": sum(len(t.track_ids) for t in self._trackers.values()),
                "tracker_slots": sum(t.n_slots for t in self._trackers.values())}

    # ---------------------------------------------------------------------------------

    def locate(self, reports: Sequence[Report]) -> LocateResult:
        """Fixes for ``reports`` (in time order), with zone events."""
        n = len(reports)
        rows = _Rows(n)
        if not n:
            return LocateResult()
        times = np.fromiter((r.timestamp_s for r in reports), dtype=float, count=n)
        by_site: dict[str, list[int]] = {}
        for i, report in enumerate(reports):
            by_site.setdefault(report.site_id, []).append(i)
        models: dict[str, SiteModel] = {}
        uwb_rows: dict[str, np.ndarray] = {}
        for site_id, indices in by_site.items():
            model = self._site_models(site_id)
            index = np.asarray(indices)
            if model is None:
                rows.fail(index, "unknown_site")
                continue
            models[site_id] = model
            # One read per batch: training swaps a site's models in whole, never mid-batch.
            self._trained[site_id] = model.trained
            is_uwb = np.fromiter((type(reports[i]) is UwbReport for i in indices), dtype=bool, count=len(indices))
            uwb_rows[site_id] = index[is_uwb]
            self._ranging(model, reports, index[is_uwb], rows)
            self._scans(model, reports, index[~is_uwb], rows)
        states: list[_TagState] = []
        paired = self._pair(reports, times, rows, states)
        if self.spec.combine == "fuse":
            self._fuse(paired, rows)
        elif self.spec.combine == "select":
            self._select(paired, rows, models, reports)
        if self.spec.tracking:
            for site_id, model in models.items():
                self._track(model, reports, times, np.asarray(by_site[site_id]), uwb_rows[site_id], rows, states)
        result = self._finish(reports, states, rows, models)
        self._newest_s = max(self._newest_s, float(times.max()))
        self._evict()
        return result

    # UWB --------------------------------------------------------------------------------

    def _estimator(self, model: SiteModel, name: str, floor_id: str | None):
        if ESTIMATORS[name].requires_survey:
            trained = self._trained[model.site_id]
            return None if trained is None else trained.estimators.get((name, floor_id))
        key = (model.site_id, model.version, floor_id, name)
        estimator = self._plain.get(key)
        if estimator is None:
            if len(self._plain) > 256:  # old site versions
                self._plain.clear()
            floor = model.floors[floor_id]
            estimator = self._plain[key] = build(name, self._params).fit(model.floor_survey(
                floor, [], tag_height_m=self.settings.default_tag_height_m))
        return estimator

    def _ranging(self, model: SiteModel, reports: Sequence[Report], index: np.ndarray, rows: _Rows) -> None:
        if not index.size:
            return
        if not self.spec.uwb:
            rows.fail(index, EXCLUDED_UWB)
            return
        layout = _layout(model)
        batch = [reports[i] for i in index.tolist()]
        nb = len(batch)
        # Attribute by attribute over the readings (no tuple per reading: fewer allocations).
        readings = [r for report in batch for r in report.ranges]
        if not readings:
            rows.fail(index, "no_anchor_on_floor")
            return
        count = len(readings)
        column = np.fromiter(map(layout.column.get, map(_ANCHOR_ID, readings), repeat(-1)), dtype=np.int64,
                             count=count)
        known = column >= 0
        k = np.repeat(np.arange(nb), [len(report.ranges) for report in batch])[known]
        c = column[known]
        width = layout.n_columns
        ranges = np.full((nb, width), np.nan)
        rx_dbm = np.full((nb, width), np.nan)
        fp_dbm = np.full((nb, width), np.nan)
        ranges[k, c] = np.fromiter(map(_DISTANCE, readings), dtype=float, count=count)[known]
        rx_dbm[k, c] = np.array(list(map(_RX, readings)), dtype=float)[known]  # None -> NaN
        fp_dbm[k, c] = np.array(list(map(_FP, readings)), dtype=float)[known]
        # The floor most of a report's answering anchors are on (ties: the first floor id).
        n_floors = len(layout.floor_ids)
        if n_floors == 1:
            floor_of = np.where(np.bincount(k, minlength=nb) > 0, 0, -1)
        else:
            votes = np.bincount(k * n_floors + layout.floor_of_column[c], minlength=nb * n_floors).reshape(nb, n_floors)
            floor_of = np.where(votes.max(axis=1) > 0, np.argmax(votes[:, layout.vote_order], axis=1), -1)
            floor_of = np.where(floor_of >= 0, layout.vote_order[np.maximum(floor_of, 0)], -1)
        rows.fail(index[floor_of < 0], "no_anchor_on_floor")
        heights, given = self._given_heights(model, batch)
        occurrence = _height_rounds(batch, given, self.settings.default_tag_height_sigma_m ** 2)
        height_sigmas = self._height_sigmas(given)
        # A tag's later reports in the batch read its tracked height in their round (_rounds).
        self._reread_heights(batch, np.flatnonzero(~given & (occurrence == 0)), heights, height_sigmas)
        trained = self._trained[model.site_id]
        svm = trained.window_svm if trained is not None else None
        use_windows = self.settings.nlos_classifier == "window_svm" and svm is not None
        for f, floor_id in enumerate(layout.floor_ids):
            local = np.flatnonzero(floor_of == f)
            if not local.size:
                continue
            floor = model.floors[floor_id]
            cols = layout.columns_of_floor[f]
            r_f = ranges[local][:, cols]
            p_window = np.full(r_f.shape, np.nan)
            if use_windows:
                p_window, r_f = self._windows(svm, model, floor, [batch[j] for j in local.tolist()], r_f)
            rx_f, fp_f, raw_f = rx_dbm[local][:, cols], fp_dbm[local][:, cols], ranges[local][:, cols]
            power_nlos = None
            if self.settings.nlos_classifier == "adaptive":
                power_nlos, p_window = self._adaptive_screen(model, floor, rx_f, fp_f)
            elif self.settings.nlos_classifier == "diagnostics_site":
                power_nlos, p_window = self._site_screen(model, floor, rx_f, fp_f, raw_f)
            noise = self._floor_noise(model, floor)
            if noise is not None and power_nlos is None:
                power_nlos, _ = nlos_from_power(rx_f, fp_f, threshold_db=self.settings.nlos_power_threshold_db)
            start = 0
            while start < local.size:
                # Segments end where the floor's ranging-noise blocks do (RangingNoise).
                count, sigma = (local.size, None) if noise is None else noise.segment(local.size - start)
                if noise is not None and sigma is None:
                    # No estimate yet (a floor's first reports): the configured
                    # LOCUS_RANGE_SIGMA_M. The noisiest common hardware's sigma (UNKNOWN_SIGMA_M)
                    # would claim honest accuracies for those few reports, but the tracker,
                    # tuned with the configured sigma, then lags a walking tag and gates its
                    # exact fixes.
                    sigma = self.settings.range_sigma_m
                seg = slice(start, start + count)
                inputs = RangeBatch(r_f[seg], rx_f[seg], fp_f[seg], heights[local[seg]], p_window[seg], sigma,
                                    height_sigmas[local[seg]])
                est, screened = self._rounds(model, floor, batch, local[seg], index[local[seg]], inputs,
                                             raw_f[seg], heights, height_sigmas, given, occurrence, rows)
                rows.range_sigma_m[index[local][seg]] = np.nan if sigma is None else sigma
                if noise is not None:
                    inputs = replace(inputs, tag_height_m=heights[local[seg]],
                                     tag_height_sigma_m=height_sigmas[local[seg]])
                    self._feed_noise(noise, floor, inputs, est, screened, power_nlos[seg])
                start += count
            if self._online_updates(model):
                self._online(model, floor, index[local], raw_f, heights[local], rows)

    def _rounds(self, model: SiteModel, floor: FloorModel, batch: list, members: np.ndarray, rows_of: np.ndarray,
                inputs: RangeBatch, raw_ranges: np.ndarray, heights: np.ndarray, height_sigmas: np.ndarray,
                given: np.ndarray, occurrence: np.ndarray, rows: _Rows) -> tuple[Estimate, np.ndarray]:
        """One noise segment located in rounds by tag occurrence, so that a tag's report sees
        the height its earlier reports' 3D fixes gave (as it would, located one per call).

        ``members``: the segment's positions in ``batch`` (report order), ``rows_of`` their
        rows; ``inputs`` the segment's arrays. ``occurrence`` gives each report's round
        (:func:`_height_rounds`): a report whose prior its tag's earlier reports in the batch
        may change waits for the round after theirs; before round r > 0, its reports'
        tracked heights are read again. Each round's fixes feed the tags' heights
        (:meth:`_feed_heights`). ``heights`` and
        ``height_sigmas`` (of the whole batch) are updated in place to what each report was
        located with. A batch where every tag appears once is one round."""
        occ = occurrence[members]
        est = screened = None
        for r in range(int(occ.max()) + 1 if occ.size else 0):
            pick = np.flatnonzero(occ == r)
            if not pick.size:
                continue
            if r:
                self._reread_heights(batch, members[pick], heights, height_sigmas)
            h, hs = heights[members[pick]], height_sigmas[members[pick]]
            whole = pick.size == members.size
            part_inputs = replace(inputs if whole else inputs.take(pick), tag_height_m=h, tag_height_sigma_m=hs)
            part, part_screened = self._chain(model, floor.id, part_inputs,
                                              raw_ranges=raw_ranges if whole else raw_ranges[pick])
            rows.put(rows_of[pick], part, floor=floor.id, column_ids=floor.anchor_ids, heights=h)
            rows.prior_z_m[rows_of[pick]] = h
            self._feed_heights(batch, members[pick], rows_of[pick], hs, given, rows)
            if whole:
                return part, part_screened
            if est is None:
                est = Estimate.failed(members.size, inputs.ranges_m.shape[1], STATUS.TOO_FEW_RANGES)
                screened = np.zeros(members.size, dtype=bool)
            est = est.where(pick, part)
            screened[pick] = part_screened
        return est, screened

    def _adaptive_screen(self, model: SiteModel, floor: FloorModel, rx_dbm, fp_dbm):
        """``(is_nlos, p_nlos)`` of one floor batch by the floor's own rx - fp threshold,
        fitted on the gaps of its earlier reports in blocks counted in reports
        (:meth:`~app.estimation.nlos_calibration.PowerThresholdCalibration.feed`; the fixed
        rule until a fit is accepted). ``p_nlos`` is 0/1, NaN without diagnostics."""
        key = (model.site_id, model.geometry_key(), floor.id)
        calibration = self._thresholds.get(key)
        if calibration is None:
            if len(self._thresholds) > 1024:  # old geometries
                self._thresholds.clear()
            calibration = self._thresholds[key] = PowerThresholdCalibration(
                fallback_db=self.settings.nlos_power_threshold_db)
        model.nlos_thresholds[floor.id] = calibration  # what GET .../models shows
        gap = rx_dbm - fp_dbm
        threshold = calibration.feed(gap)
        has = np.isfinite(gap)
        with np.errstate(invalid="ignore"):
            is_nlos = has & (gap > threshold[:, None])
        return is_nlos, np.where(has, is_nlos.astype(float), np.nan)

    def _site_screen(self, model: SiteModel, floor: FloorModel, rx_dbm, fp_dbm, ranges_m):
        """``(is_nlos, p_nlos)`` of one floor batch by the shipped site-normalised model on
        the floor's own diagnostics scale, fitted on its earlier reports in blocks counted in
        reports (:class:`~app.estimation.nlos_calibration.SiteScaleCalibration`); the fixed
        rule (as 0/1) until the first block is in. NaN without diagnostics."""
        key = (model.site_id, model.geometry_key(), floor.id)
        scale = self._scales.get(key)
        if scale is None:
            if len(self._scales) > 1024:  # old geometries
                self._scales.clear()
            scale = self._scales[key] = SiteScaleCalibration(fallback_db=self.settings.nlos_power_threshold_db)
        if self._site_classifier is None:
            self._site_classifier = SiteDiagnosticsClassifier.default()
        gap = rx_dbm - fp_dbm
        has = np.isfinite(gap) & np.isfinite(ranges_m)
        p = np.full(gap.shape, np.nan)
        for start, stop, norm in scale.feed(rx_dbm, fp_dbm, ranges_m):
            seg = slice(start, stop)
            if norm is None:
                with np.errstate(invalid="ignore"):
                    p[seg] = (gap[seg] > self.settings.nlos_power_threshold_db).astype(float)
            else:
                p[seg] = self._site_classifier.predict_proba(norm.features(rx_dbm[seg], fp_dbm[seg], ranges_m[seg]))
        p = np.where(has, p, np.nan)
        with np.errstate(invalid="ignore"):
            return has & (p >= self._site_classifier.threshold), p

    def _floor_noise(self, model: SiteModel, floor: FloorModel) -> RangingNoise | None:
        """The floor's ranging-noise estimate (:class:`~app.estimation.ranging_noise.RangingNoise`:
        the sigma from the residuals of its earlier redundant fixes, in blocks counted in
        reports), with the survey's residuals as its prior; None with
        LOCUS_RANGE_SIGMA_ESTIMATE off (the setting locates)."""
        if not self.settings.range_sigma_estimate:
            return None
        key = (model.site_id, model.geometry_key(), floor.id)
        noise = self._noise.get(key)
        if noise is None:
            if len(self._noise) > 1024:  # old geometries
                self._noise.clear()
            noise = self._noise[key] = RangingNoise()
        trained = self._trained.get(model.site_id)
        survey = None if trained is None else trained.info.get("range_residuals", {}).get(floor.id)
        if survey is not None and noise.prior_of is not trained:
            noise.prior(survey)
            noise.prior_of = trained
        model.ranging_noise[floor.id] = noise  # what GET .../models shows
        return noise

    def _feed_noise(self, noise: RangingNoise, floor: FloorModel, inputs: RangeBatch, est: Estimate,
                    screened: np.ndarray, power_nlos: np.ndarray) -> None:
        """One located segment into the floor's noise estimate. The rows an estimator with
        LOS-screened least-squares fixes (``uwb``, ``filtered_lss``) fixed LOS-only give
        their fixes' residuals (no second solve); the others (other methods' fixes, FAUL's,
        failed rows) give their reports, which the estimate fits when their block is complete."""
        anchors = floor.anchor_positions_m
        rows = screened & est.los_only
        fitted = est.used_mask & ~est.nlos_mask & rows[:, None]
        candidates = np.isfinite(inputs.ranges_m) & ~power_nlos & rows[:, None]
        z = est.position_m[:, 2]
        # A 3D fix moved z off the height it was given; a 2D one kept it.
        three_d = np.isfinite(z) & (np.abs(z - inputs.tag_height_m) > 1e-6)
        residuals = fix_residuals(anchors, inputs.ranges_m, est.position_m, fitted, candidates, three_d)
        rest = np.flatnonzero(~rows)
        spread = inputs.tag_height_sigma_m
        noise.take(inputs.n, residuals=residuals, anchor_positions_m=anchors, ranges_m=inputs.ranges_m[rest],
                   tag_height_m=inputs.tag_height_m[rest], exclude=power_nlos[rest],
                   tag_height_sigma_m=None if spread is None else spread[rest])

    def _online_updates(self, model: SiteModel) -> bool:
        on = model.faul_online_updates
        return (self.settings.faul_online_updates if on is None else on) and "faul" in self.spec.uwb

    def _online(self, model: SiteModel, floor: FloorModel, index: np.ndarray, ranges_m: np.ndarray,
                heights: np.ndarray, rows: _Rows) -> None:
        """Seed 000 §4.3: the vectors of this floor's reports that hold all three LOS-set
        distances of the zone FAUL's vote (eq. 3) puts them in, for the distance database."""
        locator = self._estimator(model, "faul", floor.id)
        faul = getattr(locator, "faul_", None)
        if faul is None:
            return
        measured = np.nan_to_num(ranges_m, nan=0.0)
        zones = faul.identify_zones(measured, tag_height_m=heights)
        keep = np.flatnonzero(faul.holds_los_set(measured, zones) & rows.ok[index])
        if not keep.size:
            return
        # The zone of each LOS-set row, as the survey arrays number them (SiteModel.floor_survey).
        with_set = [z for z in floor.zone_ids if len(model.los_sets.get(z, ())) == 3
                    and all(a in floor.anchor_ids for a in model.los_sets[z])]
        width = int(floor.anchor_indexes.max()) + 1 if floor.anchor_indexes.size else 0
        limit = model.faul_online_max_per_zone or self.settings.faul_online_max_per_zone
        for j in keep.tolist():
            vector = np.zeros(width)
            vector[floor.anchor_indexes] = measured[j]
            i = int(index[j])
            rows.online.append(OnlineFingerprint(
                report_index=i, site_id=model.site_id, zone_id=with_set[int(zones[j])],
                distances_m=[round(float(v), 4) for v in vector], x_m=float(rows.xy[i, 0]), y_m=float(rows.xy[i, 1]),
                max_per_zone=int(limit)))

    def _heights(self, model: SiteModel, batch: list, *, sigmas: bool = False):
        """(n,) each report's tag height: the report's own (CONTRACT §3: an altimeter's), else
        the deployment's for the tag, else the tag's tracked height (its recent 3D fixes,
        :meth:`_feed_heights`) while that is surer than the default, else
        LOCUS_DEFAULT_TAG_HEIGHT_M. With ``sigmas``: (heights, their 1-sigmas, given), the
        sigma LOCUS_TAG_HEIGHT_SIGMA_M for a given height, the tracked one's own, or
        LOCUS_DEFAULT_TAG_HEIGHT_SIGMA_M; ``given`` (n,) bool marks the given heights."""
        heights, given = self._given_heights(model, batch)
        if not sigmas:
            return heights
        spread = self._height_sigmas(given)
        self._reread_heights(batch, np.flatnonzero(~given), heights, spread)
        return heights, spread, given

    def _given_heights(self, model: SiteModel, batch: list) -> tuple[np.ndarray, np.ndarray]:
        """(heights, given): each report's own height, else the deployment's for its tag,
        else LOCUS_DEFAULT_TAG_HEIGHT_M (``given`` False)."""
        heights = np.full(len(batch), self.settings.default_tag_height_m)
        given = np.zeros(len(batch), dtype=bool)
        declared = model.tag_heights_m
        for k, report in enumerate(batch):
            own = getattr(report, "height_m", None)  # WiFi scans carry none
            if own is None:
                own = declared.get(report.tag_id) if declared else None
            if own is not None:
                heights[k], given[k] = own, True
        return heights, given

    def _height_sigmas(self, given: np.ndarray) -> np.ndarray:
        return np.where(given, self.settings.tag_height_sigma_m, self.settings.default_tag_height_sigma_m)

    def _reread_heights(self, batch: list, which: np.ndarray, heights: np.ndarray, spread: np.ndarray) -> None:
        """The tracked heights of the reports ``which`` (positions in ``batch``, none of them
        giving a height) written into ``heights`` / ``spread``: the tag's tracked height
        carried to the report's time, while it is surer than the default."""
        tracked = self._tag_heights
        if not tracked or not which.size:
            return
        default_var = self.settings.default_tag_height_sigma_m ** 2
        get = tracked.get
        rows, zs, sigmas = [], [], []
        for k in which.tolist():
            report = batch[k]
            height = get(report.tag_id)
            if height is None:
                continue
            z, var, t = height
            z, var = height_step(z, var, report.timestamp_s - t)
            if var < default_var:
                rows.append(k)
                zs.append(z)
                sigmas.append(var**0.5)
        if rows:
            heights[rows] = zs
            spread[rows] = sigmas

    def _feed_heights(self, batch: list, members: np.ndarray, index: np.ndarray, height_sigmas: np.ndarray,
                      given: np.ndarray, rows: _Rows) -> None:
        """The heights of tags that give none, from the 3D fixes of one round (those whose z
        sigma beats the prior's): one scalar Kalman step per fix (``tracking.height_step``), in
        report order. ``members``: the round's positions in ``batch`` (ascending); ``index``
        their rows."""
        z_sigma = rows.quality.get("z_sigma_m")
        if z_sigma is None:
            return
        zs = z_sigma[index].astype(float)
        with np.errstate(invalid="ignore"):
            seen = np.flatnonzero(~given[members] & rows.ok[index] & np.isfinite(zs) & (zs < height_sigmas))
        tracked = self._tag_heights
        get = tracked.get
        for k, z_obs, s in zip(members[seen].tolist(), rows.z[index[seen]].tolist(), zs[seen].tolist()):
            report = batch[k]
            tag_id, t_s = report.tag_id, report.timestamp_s
            height = get(tag_id)
            if height is None:
                tracked[tag_id] = (z_obs, s * s, t_s)
                continue
            z, var, t = height
            if t_s >= t:
                tracked[tag_id] = (*height_step(z, var, t_s - t, z_obs, s * s), t_s)

    def _chain(self, model: SiteModel, floor_id: str, inputs: RangeBatch, *,
               raw_ranges: np.ndarray) -> tuple[Estimate, np.ndarray]:
        """The method's ranging estimators in turn, each on the rows the previous could not fix,
        and (n,) bool: the rows an estimator with LOS-screened least-squares fixes
        (``screens_los``) fixed. Survey methods (FAUL) see the measured ranges; the screens
        see the window means."""
        est = None
        screened = np.zeros(inputs.n, dtype=bool)
        for name in self.spec.uwb:
            estimator = self._estimator(model, name, floor_id)
            if estimator is None:  # a survey method the site's survey has not fitted (yet)
                continue
            todo = np.arange(inputs.n) if est is None else np.flatnonzero(~est.ok)
            if not todo.size:
                break
            given = inputs if not ESTIMATORS[name].requires_survey else replace(inputs, ranges_m=raw_ranges)
            sub = estimator.predict(given.take(todo) if est is not None else given)
            est = sub if est is None else est.where(todo, sub)
            if ESTIMATORS[name].cls.screens_los:
                screened[todo] = sub.ok
        if est is None:
            est = Estimate.failed(inputs.n, inputs.ranges_m.shape[1], STATUS.NOT_FITTED, label=self.spec.uwb[-1])
        return est, screened

    def _windows(self, svm, model: SiteModel, floor: FloorModel, reports: list[UwbReport], ranges_m: np.ndarray,
                 *, history: bool = True):
        """Seed 001's windows of one floor batch: a range's window is its ``samples_m`` when it
        carries k of them; otherwise, with ``history``, the tag's last k ranges to that anchor
        (this one included) when they span at most ``window_max_span_s``: a gateway that
        reports one range per round still gets seed 001's classification once the tag has
        ranged k times."""
        k = svm.window
        cells, windows = [], []
        for row, report in enumerate(reports):
            state = self._state(report.tag_id, report.timestamp_s) if history else None
            for reading in report.ranges:
                where = model.anchor_floor.get(reading.anchor_id)
                if where is None or where[0] != floor.id:
                    continue
                window = None
                if reading.samples_m is not None and len(reading.samples_m) >= k:
                    window = reading.samples_m[-k:]
                elif state is not None:
                    past = state.ranges.setdefault(reading.anchor_id, deque(maxlen=k))
                    past.append((report.timestamp_s, reading.distance_m))
                    if len(past) == k and report.timestamp_s - past[0][0] <= self.settings.window_max_span_s:
                        window = [d for _, d in past]
                if window is not None:
                    cells.append((row, where[1]))
                    windows.append(window)
        return window_screen(svm, floor, ranges_m, cells, windows)

    # WiFi -------------------------------------------------------------------------------

    def _scans(self, model: SiteModel, reports: Sequence[Report], index: np.ndarray, rows: _Rows) -> None:
        if not index.size:
            return
        name = self.spec.wifi
        if name is None:
            rows.fail(index, EXCLUDED_WIFI)
            return
        estimator = self._estimator(model, name, None)
        if estimator is None:
            rows.fail(index, REASONS[STATUS.NOT_FITTED])
            return
        batch = [reports[i] for i in index.tolist()]
        flat = [(k, bssid, v) for k, report in enumerate(batch) for bssid, v in report.rss_dbm.items()]
        rss = np.full((len(batch), len(model.ap_columns)), np.nan)
        if flat:
            ks, bssids, values = zip(*flat)
            column = np.fromiter((model.ap_columns.get(b, -1) for b in bssids), dtype=np.int64, count=len(flat))
            known = column >= 0
            rss[np.asarray(ks)[known], column[known]] = np.asarray(values, dtype=float)[known]
        heights = self._heights(model, batch)
        rows.put(index, estimator.predict(ScanBatch(rss)), floor=None, column_ids=(), heights=heights)

    # The ladder: which estimate stands for each report ---------------------------------

    def _state(self, tag_id: str, t_s: float) -> _TagState:
        state = self._tags.get(tag_id)
        if state is None:
            state = self._tags[tag_id] = _TagState()
        elif state.last_s < t_s:
            self._tags.move_to_end(tag_id)
        state.last_s = max(state.last_s, t_s)
        return state

    def _pair(self, reports: Sequence[Report], times: np.ndarray, rows: _Rows, states: list) -> list:
        """Per tag, in report order: remember scans, supersede scans while UWB fixes, and pair
        each UWB fix with the tag's scan of the last ``pair_window_s`` on its floor. Fills
        ``states`` with each report's tag state."""
        s = self.settings
        combine = self.spec.combine is not None
        paired: list[tuple[int, tuple]] = []
        ok = rows.ok.tolist()
        state_of = self._state
        for i, (report, t) in enumerate(zip(reports, times.tolist())):
            state = state_of(report.tag_id, t)
            states.append(state)
            if type(report) is WifiScanReport:
                if ok[i] and combine:
                    state.wifi = (rows.xy[i].copy(), rows.P[i].copy(), rows.floor[i], rows.z[i],
                                  {k: v[i] for k, v in rows.quality.items()})
                    state.wifi_s = t
                    if t - state.last_uwb_fix_s < s.wifi_fallback_after_s:
                        # UWB is fixing this tag; the scan waits to be paired with its next report.
                        rows.fail(i, SUPERSEDED)
                continue
            if not ok[i]:
                continue
            state.last_uwb_fix_s = t
            if combine and state.wifi is not None and t - state.wifi_s <= s.pair_window_s \
                    and state.wifi[2] == rows.floor[i]:
                paired.append((i, state.wifi))
        return paired

    def _fuse(self, paired: list[tuple[int, tuple]], rows: _Rows) -> None:
        """Covariance-weighted fusion of the UWB fixes that are not LOS-only with their scans."""
        take = [(i, w) for i, w in paired if not rows.los_only[i] and np.isfinite(rows.P[i]).all()]
        if not take:
            return
        idx = np.array([i for i, _ in take])
        fused = fuse_positions(rows.xy[idx], rows.P[idx], np.stack([w[0] for _, w in take]),
                               np.stack([w[1] for _, w in take]))
        did = fused.fused
        rows.column("wifi_inconsistent", object)[idx[~did]] = True
        done = idx[did]
        rows.xy[done] = fused.position_m[did]
        rows.P[done] = fused.covariance_m2[did]
        rows.method[done] = "fused"
        rows.column("fusion_mahalanobis")[done] = fused.mahalanobis[did]

    def _select(self, paired, rows: _Rows, models: dict, reports: Sequence[Report]) -> None:
        """Seed 001's selection: the scan's fix where its predicted RP's accuracy exceeds tau or
        fewer than 3 ranges are LOS, else Filtered_LSS."""
        for i, wifi in paired:
            model = models[reports[i].site_id]
            tau = self._tau(model)
            accuracy = wifi[4].get("rp_accuracy")
            accuracy = np.nan if accuracy is None else float(accuracy)
            if rows.los_count[i] < 3 or (np.isfinite(accuracy) and accuracy > tau):
                rows.xy[i], rows.P[i], rows.floor[i], rows.z[i] = wifi[0], wifi[1], wifi[2], wifi[3]
                rows.method[i], rows.used[i], rows.nlos[i] = "wifi", (), ()
                for key in list(rows.quality):
                    rows.quality[key][i] = None if rows.quality[key].dtype == object else np.nan
                for key, value in wifi[4].items():
                    rows.column(key, object if isinstance(value, str) else float)[i] = value
            # -inf ("always WiFi") is not JSON: null.
            rows.column("selection_tau", object)[i] = float(tau) if np.isfinite(tau) else None
            rows.selected[i] = True

    def _tau(self, model: SiteModel) -> float:
        if self.settings.selection_tau is not None:
            return float(self.settings.selection_tau)
        trained = self._trained.get(model.site_id)
        chosen = None if trained is None else trained.selection_tau
        from app.locating.training import DEFAULT_SELECTION_TAU

        return DEFAULT_SELECTION_TAU if chosen is None else float(chosen["tau"])

    # Tracking ---------------------------------------------------------------------------

    def _track(self, model: SiteModel, reports, times: np.ndarray, index: np.ndarray, uwb: np.ndarray,
               rows: _Rows, states: list) -> None:
        """One time-ordered stream per site: every fix with a covariance, and every range of a
        UWB report too short for a fix (range-only EKF), in report order."""
        fixes = index[rows.ok[index] & np.isfinite(rows.P[index]).all(axis=(1, 2))]
        short = uwb[rows.reason[uwb] == "too_few_ranges"]
        ranges = [(i, r, model.anchor_floor[r.anchor_id]) for i in short.tolist() for r in reports[i].ranges
                  if r.anchor_id in model.anchor_floor]
        if not fixes.size and not ranges:
            return
        n_fix, n_range = fixes.size, len(ranges)
        if n_range:
            row = np.concatenate([fixes, np.array([i for i, _, _ in ranges], dtype=np.int64)])
            order = np.lexsort((np.arange(row.size), row))  # report order (= time order)
            row = row[order]
            is_range = (np.arange(n_fix + n_range) >= n_fix)[order]
            floors = rows.floor[fixes].tolist() + [where[0] for _, _, where in ranges]
            floors = [floors[j] for j in order.tolist()]
        else:  # fixes only: already in report order
            order, row, is_range = np.arange(n_fix), fixes, np.zeros(n_fix, dtype=bool)
            floors = rows.floor[fixes].tolist()
        track_ids = [f"{reports[i].tag_id}@{floor}" for i, floor in zip(row.tolist(), floors)]
        z = np.zeros((row.size, 2))
        R = np.broadcast_to(np.eye(2), (row.size, 2, 2)).copy()
        z[~is_range] = rows.xy[row[~is_range]]
        R[~is_range] = rows.P[row[~is_range]] + 1e-6 * np.eye(2)
        anchors = np.zeros((row.size, 3))
        distances = np.zeros(row.size)
        heights = np.full(row.size, self.settings.default_tag_height_m)
        range_items = [ranges[j - n_fix] for j in order.tolist() if j >= n_fix] if n_range else []
        # Range-only updates with the sigma their report was located with (the floor's estimate).
        sigmas = np.where(np.isfinite(rows.range_sigma_m[row]), rows.range_sigma_m[row], self.settings.range_sigma_m)
        if range_items:
            anchors[is_range] = [model.floors[w[0]].anchor_positions_m[w[1]] for _, _, w in range_items]
            distances[is_range] = [r.distance_m for _, r, _ in range_items]
            # The height the report was located with: its own, the tag's, the tag's tracked 3D
            # height at that report (its round, _rounds) or the default.
            heights[is_range] = rows.prior_z_m[[i for i, _, _ in range_items]]
        tracker = self._trackers.get(model.site_id)
        if tracker is None:
            tracker = self._trackers[model.site_id] = PositionTracker(self.settings.tracker)
        # Ambiguous fixes (anchors nearly on a line, app.estimation.mirror): both branches,
        # for the track to take the one it agrees with.
        alternative = np.full((row.size, 2), np.nan)
        branch_R = R.copy()
        if "mirror_x_m" in rows.quality and "branch_accuracy_m" in rows.quality:
            other = np.column_stack([rows.quality["mirror_x_m"][row], rows.quality["mirror_y_m"][row]])
            own = rows.quality["branch_accuracy_m"][row].astype(float)
            has = ~is_range & np.isfinite(other).all(axis=1) & np.isfinite(own)
            alternative[has] = other[has]
            branch_R[has] = (0.5 * own[has] ** 2 + 1e-6)[:, None, None] * np.eye(2)
        update = tracker.update_mixed(track_ids, times[row], is_range, z_m=z, R_m2=R, anchor_positions_m=anchors,
                                      ranges_m=distances, range_sigma_m=sigmas,
                                      tag_height_m=heights, alternative_z_m=alternative, branch_R_m2=branch_R)
        for tag_track, i in zip(track_ids, row.tolist()):
            tracks = states[i].tracks
            if tag_track not in tracks:
                tracks.add(tag_track)
        finite = np.isfinite(update.position_m).all(axis=1)
        tracked, gated, speed = rows.column("tracked", object), rows.column("gated", object), rows.column("speed_mps")
        # Fixes: the filter treats fix errors as white, but multipath and NLOS biases repeat
        # while a tag stands still or walks slowly, and averaging does not remove them: the
        # stated covariance is the filter's or the fix's, whichever is larger (on the
        # Kolakowski epochs the filter's alone covered 1% of the errors).
        f = np.flatnonzero(~is_range & finite)
        i = row[f]
        # A branch the track chose claims that branch's own covariance, not the widened one.
        chosen = update.branch[f] > 0
        if chosen.any():
            rows.P[i[chosen]] = branch_R[f[chosen]]
            resolved = rows.column("mirror_branch", object)
            resolved[i[chosen]] = np.where(update.branch[f[chosen]] == 1, "own", "other")
        P_filter = update.covariance_m2[f]
        keep_fix = np.trace(rows.P[i], axis1=1, axis2=2) > np.trace(P_filter, axis1=1, axis2=2)
        rows.xy[i] = update.position_m[f]
        rows.P[i] = np.where(keep_fix[:, None, None], rows.P[i], P_filter)
        tracked[i] = True
        gated[i] = [not a for a in update.accepted[f].tolist()]
        speed[i] = np.hypot(*update.velocity_mps[f].T)
        # Ranges: a report's fix is its last range's update (the track after all its ranges).
        range_pos = np.cumsum(is_range) - 1
        for j in np.flatnonzero(is_range & finite).tolist():
            i = int(row[j])
            _, reading, where = range_items[int(range_pos[j])]
            rows.ok[i], rows.reason[i] = True, None
            rows.xy[i], rows.P[i], rows.z[i] = update.position_m[j], update.covariance_m2[j], heights[j]
            rows.method[i], rows.floor[i], rows.used[i], rows.nlos[i] = "uwb_ekf", where[0], (reading.anchor_id,), ()
            for key in list(rows.quality):
                rows.quality[key][i] = None if rows.quality[key].dtype == object else np.nan
            tracked[i], gated[i] = True, not bool(update.accepted[j])

    # Per-tag state and output -----------------------------------------------------------

    def _finish(self, reports: Sequence[Report], states: list, rows: _Rows, models: dict) -> LocateResult:
        result = LocateResult()
        computed_at = time.time()
        ok = np.flatnonzero(rows.ok)
        zone_of = np.full(len(reports), None, dtype=object)
        picked = ok.tolist()
        fixed = [reports[i] for i in picked]
        site_ids = [r.site_id for r in fixed]
        # Zones of the whole batch, one polygon test per zone and (site, floor).
        floor_ok = rows.floor[ok]
        site_ok = np.array(site_ids, dtype=object)
        for site_id in set(site_ids):
            for floor_id in set(floor_ok[site_ok == site_id].tolist()):
                floor = models[site_id].floors.get(floor_id)
                if floor is not None and floor.zone_ids:
                    members = ok[(site_ok == site_id) & (floor_ok == floor_id)]
                    zone_of[members] = floor.zones_of(rows.xy[members])
        trace = rows.P[:, 0, 0] + rows.P[:, 1, 1]
        accuracy = np.where(np.isfinite(trace), np.sqrt(np.maximum(trace, 0.0)), np.nan)
        qualities = _qualities(rows, ok)
        reasons = rows.reason.tolist()
        result.reasons = reasons
        unfixed = result.unfixed
        for reason in reasons:
            if reason is not None:
                unfixed[reason] = unfixed.get(reason, 0) + 1
        acc = [None if a != a else a for a in accuracy[ok].tolist()]
        used = [list(u) if u else [] for u in rows.used[ok].tolist()]
        nlos = [list(u) if u else [] for u in rows.nlos[ok].tolist()]
        zones = zone_of[ok].tolist()
        # One C-level pass builds the fixes (a Python loop over 2,048 keyword calls costs more).
        fixes = list(map(Fix, [r.tag_id for r in fixed], site_ids, floor_ok.tolist(),
                         rows.xy[ok, 0].tolist(), rows.xy[ok, 1].tolist(), rows.z[ok].tolist(), acc,
                         rows.method[ok].tolist(), used, nlos, zones, [r.timestamp_s for r in fixed],
                         repeat(computed_at), [qualities[i] for i in picked]))
        result.fixes, result.report_indices = fixes, picked
        result.online_fingerprints = rows.online
        events = result.events
        outside = self._outside_zone_m(picked, fixes, states, models)
        for k, (i, fix, zone) in enumerate(zip(picked, fixes, zones)):
            state = states[i]
            if zone != state.zone_id or state.pending_zone is not None:
                self._zone_events(state, fix, models[fix.site_id], events, outside.get(k))
            fix.occupied_zone_id = state.zone_id
        return result

    @staticmethod
    def _outside_zone_m(picked: list, fixes: list, states: list, models: dict) -> dict:
        """``{k: (zone_id, metres)}``: how far fix k lies outside the zone its tag held when
        the batch began, for the fixes that left it on the same floor (what the hysteresis
        asks), one polygon distance per zone for the batch."""
        wanted: dict[tuple, list[int]] = {}
        for k, (i, fix) in enumerate(zip(picked, fixes)):
            state = states[i]
            if state.zone_id is not None and fix.zone_id != state.zone_id and fix.floor == state.floor:
                wanted.setdefault((fix.site_id, state.floor, state.zone_id), []).append(k)
        out = {}
        for (site_id, floor_id, zone_id), ks in wanted.items():
            floor = models[site_id].floors.get(floor_id)
            polygon = floor.zone_polygon(zone_id) if floor is not None else None
            if polygon is None:
                continue
            points = np.array([[fixes[k].x_m, fixes[k].y_m] for k in ks])
            for k, d in zip(ks, distance_to_polygon_m(points, polygon).tolist()):
                out[k] = (zone_id, d)
        return out

    def _zone_events(self, state: _TagState, fix: Fix, model: SiteModel, events: list[ZoneEvent],
                     outside: tuple | None = None) -> None:
        """Enter and exit events with hysteresis and a minimum dwell.

        The tag stays in its zone while its fix lies within ``zone_margin_m`` of the zone
        (inside, or just outside); a different zone (or none) must then hold for
        ``zone_dwell_s`` of report time before the change counts, and its events carry the time
        the change began. A tag walking through a doorway makes one exit and one enter; one
        standing in it, or a fix flicking across the line, makes none. ``outside``: ``(zone_id,
        metres)``, how far the fix lies outside that zone, where the batch knows it
        (``_outside_zone_m``)."""
        margin_m = self.settings.zone_margin_m if model.zone_margin_m is None else model.zone_margin_m
        dwell_s = self.settings.zone_dwell_s if model.zone_dwell_s is None else model.zone_dwell_s
        seen = (fix.zone_id, fix.floor)
        if state.zone_id is not None and fix.zone_id != state.zone_id and fix.floor == state.floor:
            if outside is not None and outside[0] == state.zone_id:
                distance_m = outside[1]
            else:  # the tag changed zone earlier in this batch
                floor = model.floors.get(state.floor)
                polygon = floor.zone_polygon(state.zone_id) if floor is not None else None
                distance_m = (np.inf if polygon is None
                              else float(distance_to_polygon_m(np.array([[fix.x_m, fix.y_m]]), polygon)[0]))
            if distance_m <= margin_m:
                seen = (state.zone_id, state.floor)  # still within the zone's margin
        if seen[0] == state.zone_id:
            state.pending_zone = None
            return
        if state.pending_zone != seen:
            state.pending_zone, state.pending_since_s = seen, fix.timestamp
        if fix.timestamp - state.pending_since_s < dwell_s:
            return
        names = model.zone_names
        since = state.pending_since_s
        if state.zone_id is not None:
            events.append(ZoneEvent(fix.tag_id, fix.site_id, state.zone_id, names.get(state.zone_id),
                                    state.floor, "exit", since))
        if seen[0] is not None:
            events.append(ZoneEvent(fix.tag_id, fix.site_id, seen[0], names.get(seen[0]), seen[1], "enter", since))
        state.zone_id, state.floor = seen
        state.pending_zone = None

    def _evict(self) -> None:
        """Drop the state of tags silent for ``tag_idle_s`` of report time (the newest report
        seen is the clock, so a replay and the live server evict alike)."""
        horizon = self._newest_s - self.settings.tag_idle_s
        while self._tags:
            tag_id, state = next(iter(self._tags.items()))
            if state.last_s >= horizon:
                break
            self._drop(tag_id)

    def _drop(self, tag_id: str) -> None:
        self._tag_heights.pop(tag_id, None)
        state = self._tags.pop(tag_id, None)
        if state is None:
            return
        for tracker in self._trackers.values():
            for track_id in state.tracks:
                tracker.forget(track_id)

    def forget_tag(self, tag_id: str) -> None:
        self._drop(tag_id)

    def seed_zone(self, tag_id: str, zone_id: str | None, floor: str | None) -> None:
        if tag_id not in self._tags:
            self._tags[tag_id] = _TagState(zone_id=zone_id, floor=floor)




def _qualities(rows: _Rows, ok: np.ndarray) -> list[dict | None]:
    """Each fixed row's quality figures (CONTRACT §4's fields aside): its 2x2 horizontal
    covariance (m2) and, where the method gives them, GDOP, residual RMS, tracking flags.
    A figure a row lacks (NaN, None) is absent from its dict; figures every row has go in
    with one ``dict(zip(...))`` per row, the others row by row."""
    out: list[dict | None] = [None] * rows.ok.size
    dense_keys, dense, sparse = [], [], []
    for key, values in rows.quality.items():
        if values.dtype == object:
            column = values[ok].tolist()
            if key == "selection_tau":  # None (-inf: "always WiFi") where chosen, absent elsewhere
                present = rows.selected[ok]
            else:
                present = np.array([v is not None for v in column], dtype=bool)
        else:
            picked = values[ok]
            present = np.isfinite(picked)
            column = picked.tolist()
        if present.all():
            dense_keys.append(key)
            dense.append(column)
        elif present.any():
            sparse.append((key, column, present.tolist()))
    P = rows.P[ok]
    finite = np.isfinite(P).all(axis=(1, 2))
    cov = np.round(P, 8).tolist()
    if finite.all():
        dense_keys.append("covariance_m2")
        dense.append(cov)
    elif finite.any():
        sparse.append(("covariance_m2", cov, finite.tolist()))
    picked = ok.tolist()
    dicts = [dict(zip(dense_keys, values)) for values in zip(*dense)] if dense else [{} for _ in picked]
    for key, column, present in sparse:
        for d, v, has in zip(dicts, column, present):
            if has:
                d[key] = v
    for i, d in zip(picked, dicts):
        out[i] = d
    return out


@dataclass(frozen=True)
class _Layout:
    """A site's anchors as columns of one batch matrix, floor by floor."""

    floor_ids: tuple[str, ...]
    column: dict[str, int]
    n_columns: int
    floor_of_column: np.ndarray
    columns_of_floor: tuple[np.ndarray, ...]
    vote_order: np.ndarray  # floor indices in id order: the tie-break of the floor vote


_LAYOUTS: dict[int, tuple[SiteModel, _Layout]] = {}


def _layout(model: SiteModel) -> _Layout:
    cached = _LAYOUTS.get(id(model))
    if cached is not None and cached[0] is model:
        return cached[1]
    floor_ids = tuple(model.floors)
    column, floor_of, per_floor, start = {}, [], [], 0
    for f, floor_id in enumerate(floor_ids):
        ids = model.floors[floor_id].anchor_ids
        for j, anchor_id in enumerate(ids):
            column[anchor_id] = start + j
        floor_of += [f] * len(ids)
        per_floor.append(np.arange(start, start + len(ids)))
        start += len(ids)
    layout = _Layout(floor_ids, column, start, np.array(floor_of, dtype=np.int64), tuple(per_floor),
                     np.array(sorted(range(len(floor_ids)), key=lambda f: floor_ids[f]), dtype=np.int64))
    if len(_LAYOUTS) > 256:
        _LAYOUTS.clear()
    _LAYOUTS[id(model)] = (model, layout)
    return layout
