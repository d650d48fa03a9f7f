"""The estimation pipeline every report goes through, in the server and in ``locus eval``.

Per batch:
1. UWB reports are grouped by floor and solved at once by the core with the site's method
   (``METHODS``). The default ladder (``auto``): LOS-screened trilateration (diagnostics
   classifier where ranges carry powers, the residual test elsewhere) when >= 3 LOS ranges
   remain; FAUL virtual distances (seed 000) when fewer do and the site has a UWB survey;
   otherwise all ranges with NLOS ones bias-corrected and down-weighted.
2. WiFi scans are matched against the survey (weighted kNN) and remembered per tag. A scan
   becomes a fix on its own only when the tag has had no UWB fix for a while; a UWB fix
   that is not LOS-only is fused with the tag's recent scan by covariance (``fused``).
3. In ``auto`` every fix goes through a constant-velocity Kalman filter per tag, and reports
   with too few ranges for a fix update the tag's track range by range (EKF).
4. Per tag, in report order: zone by point-in-polygon on the final position, zone events.

The engine keeps per-tag state, so one engine must see a tag's reports in order; the server
runs one engine per process behind a single consumer.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from app.config import NLOS_CLASSIFIERS
from app.estimation.fusion import fuse_positions, isotropic_covariance
from app.estimation.los_classifiers import DiagnosticsClassifier, NlosBiasModel, nlos_bias_correction
from app.estimation.nlos import DEFAULT_POWER_THRESHOLD_DB, locate_uwb
from app.estimation.tracking import PositionTracker, TrackerSettings
from app.estimation.trilateration import (
    SolveStatus,
    crlb_rmse_2d,
    llse,
    solve_ranges,
    weighted_centroid,
)
from app.estimation.wifi_models import choose_tau
from app.locating.reports import Fix, RangeReading, Report, UwbReport, WifiScanReport, ZoneEvent
from app.locating.site_model import FloorModel, SiteModel

# What ``method`` selects (per server with LOCUS_METHOD, per run with ``locus eval --method``).
METHODS = {
    "auto": "the ladder: LOS UWB, FAUL virtual distances, NLOS-mitigated UWB fused with WiFi, WiFi alone; "
            "through a Kalman tracker (range-only EKF for reports with too few ranges)",
    "fused": "the ladder without the tracker",
    "selection": "seed 001: WiFi when the predicted reference point's accuracy > tau or < 3 LOS ranges, "
                 "else Filtered_LSS",
    "uwb": "LOS-screened UWB only: LOS-only trilateration when >= 3 LOS, else NLOS ranges bias-corrected "
           "and down-weighted",
    "filtered_lss": "seed 001's Filtered_LSS: LOS-only trilateration when >= 3 LOS, else all ranges; LOS by the rx - fp rule, "
                    "or by seed 001's window SVMs with LOCUS_NLOS_CLASSIFIER=window_svm",
    "lss": "plain range least squares on every range, no screen (seed 001's LSS)",
    "llse": "linearised least squares only (seed 003)",
    "wce": "weighted centroid of the anchors, 1/d weights (seed 003, range-free)",
    "faul": "FAUL: zone by 3-NN on coarse positions, virtual distances, weighted LS w_p=3 w_s=1 (seed 000)",
    "knn_distance": "conventional kNN on labelled distance fingerprints, k=3 (seed 000's C-kNN)",
    "fpe": "nearest labelled distance fingerprint (seed 003's FPE)",
    "wifi": "WiFi weighted kNN only (k, metric and RSS representation chosen per site by cross-validation)",
    "wifi_dnn": "WiFi reference-point classification by an MLP 512-256-128-64 (seed 001's DNN)",
    "wifi_rp_knn": "WiFi reference-point classification by a weighted kNN vote",
    "wifi_gauss": "WiFi reference-point classification by per-AP Gaussians, maximum likelihood (seed 002)",
}
RP_METHODS = {"wifi_dnn": "dnn", "wifi_rp_knn": "knn", "wifi_gauss": "gauss"}
WIFI_ONLY = {"wifi", *RP_METHODS}
UWB_ONLY = {"uwb", "filtered_lss", "lss", "llse", "wce", "faul", "knn_distance", "fpe"}
LADDER = {"auto", "fused", "selection"}

# Reasons for no fix that are choices, not failures: the method does not use that kind of
# report, or a fresh UWB fix made a WiFi scan redundant. `locus eval` does not score them.
EXCLUDED_UWB = "method_excludes_uwb"
EXCLUDED_WIFI = "method_excludes_wifi"
SUPERSEDED = "uwb_preferred"
NOT_SCORED = frozenset({EXCLUDED_UWB, EXCLUDED_WIFI, SUPERSEDED})
# Seed 001 leaves tau open; this is the threshold where a site's survey cannot choose one.
DEFAULT_SELECTION_TAU = 0.8
# Fewer paired survey scans than this choose nothing.
MIN_TAU_PAIRS = 10


@dataclass(frozen=True)
class EngineSettings:
    method: str = "auto"
    default_tag_height_m: float = 1.0
    range_sigma_m: float = 0.05
    nlos_power_threshold_db: float = DEFAULT_POWER_THRESHOLD_DB
    nlos_weight: float = 0.1
    wifi_fallback_after_s: float = 2.0
    pair_window_s: float = 1.0
    # None: chosen per site from its survey (``MethodEngine.selection_tau``).
    selection_tau: float | None = None
    # How ranges with diagnostics are judged: the rx - fp rule (hardware-agnostic), the
    # logistic model trained on the Kolakowski ranges (better there, tied to that hardware),
    # or seed 001's per-anchor SVMs on windows of ``samples_m`` (trained from the site's
    # survey; ranges without a window fall back to the rule).
    nlos_classifier: str = "rule"
    # Parameters for "diagnostics" (the document `locus model train-nlos --out` writes); None
    # = the shipped model.
    nlos_model: dict | None = None
    # A window assembled from a tag's successive single ranges to one anchor spans at most
    # this long (a tag walking at 1 m/s moves a metre); older ranges are not used.
    window_max_span_s: float = 1.0
    tracker: TrackerSettings = field(default_factory=TrackerSettings)

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"Expected method in {sorted(METHODS)}, got {self.method!r}")
        if self.nlos_classifier not in NLOS_CLASSIFIERS:
            raise ValueError(f"Expected nlos_classifier in {NLOS_CLASSIFIERS}, got {self.nlos_classifier!r}")

    @property
    def tracking(self) -> bool:
        return self.method == "auto"

    @classmethod
    def from_settings(cls, settings, *, method: str = "auto") -> EngineSettings:
        return cls(
            method=method,
            default_tag_height_m=settings.default_tag_height_m,
            range_sigma_m=settings.range_sigma_m,
            nlos_power_threshold_db=settings.nlos_power_threshold_db,
            nlos_weight=settings.nlos_weight,
            wifi_fallback_after_s=settings.wifi_fallback_after_s,
            nlos_classifier=settings.nlos_classifier,
            nlos_model=_read_nlos_model(settings.nlos_model_path),
            selection_tau=settings.selection_tau,
        )


def _read_nlos_model(path: str | None) -> dict | None:
    """A site's retrained NLOS model (``locus model train-nlos --out PATH``), checked at start."""
    if not path:
        return None
    import json
    from pathlib import Path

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


@dataclass
class _Estimate:
    """A position before per-tag logic: what the core said about one report."""

    floor: str
    xy: np.ndarray  # (2,)
    z_m: float
    P: np.ndarray | None  # (2, 2) or None where the method gives no covariance
    method: str
    anchors_used: list[str]
    nlos_anchors: list[str]
    los_count: int = 0
    los_only: bool = False
    quality: dict = field(default_factory=dict)

    @property
    def accuracy_m(self) -> float | None:
        return None if self.P is None else float(np.sqrt(max(np.trace(self.P), 0.0)))


class _Emitter:
    """Collects one floor batch's estimates (or reasons) by row."""

    def __init__(self, floor: FloorModel, heights_m: np.ndarray, n: int):
        self.floor = floor
        self.heights_m = heights_m
        self.ids = np.array(floor.anchor_ids, dtype=object)
        self.items: list[_Estimate | str] = ["unlocated"] * n

    def emit(self, rows, position, covariance, labels, used, nlos, *, status=None, los_count=None, los_only=None,
             quality=None) -> None:
        for k, row in enumerate(rows):
            if status is not None and int(status[k]) != SolveStatus.OK:
                self.items[row] = SolveStatus(int(status[k])).name.lower()
                continue
            if not np.isfinite(position[k, :2]).all():
                self.items[row] = "no_solution"
                continue
            z = position[k, 2] if position.shape[1] > 2 else np.nan
            self.items[row] = _Estimate(
                floor=self.floor.id, xy=np.array(position[k, :2], dtype=float),
                z_m=float(z) if np.isfinite(z) else float(self.heights_m[row]),
                P=None if covariance is None else np.asarray(covariance[k][:2, :2], dtype=float),
                method=labels[k], anchors_used=list(self.ids[used[k]]), nlos_anchors=list(self.ids[nlos[k]]),
                los_count=0 if los_count is None else int(los_count[k]),
                los_only=False if los_only is None else bool(los_only[k]),
                quality={} if quality is None else {key: _finite(v[k]) for key, v in quality.items()},
            )


@dataclass
class _TagState:
    zone_id: str | None = None
    floor: str | None = None
    last_uwb_fix_s: float = -np.inf
    wifi_s: float = -np.inf
    wifi: _Estimate | None = None
    # The tag's latest ranges per anchor, (timestamp_s, distance_m), newest last: the window
    # seed 001's SVM classifies when a report does not carry its own ``samples_m``.
    ranges: dict[str, deque] = field(default_factory=dict)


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
        by_method: dict[tuple[str, str], list[int]] = {}
        keys: dict[str, tuple[str, str]] = {}
        for i, report in enumerate(reports):
            if report.site_id not in keys:
                keys[report.site_id] = self._site_key(report.site_id)
            by_method.setdefault(keys[report.site_id], []).append(i)
        if len(by_method) == 1:
            return self._engine(*next(iter(by_method))).locate(reports)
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
        placed.sort(key=lambda item: item[0])
        merged.report_indices = [i for i, _ in placed]
        merged.fixes = [fix for _, fix in placed]
        merged.events.sort(key=lambda event: event.timestamp)
        return merged

    def forget_tag(self, tag_id: str) -> None:
        for engine in self._engines.values():
            engine.forget_tag(tag_id)


class MethodEngine:
    """The pipeline of one method, with its per-tag state."""

    def __init__(self, site_models: Callable[[str], SiteModel | None], settings: EngineSettings | None = None):
        self._site_models = site_models
        self.settings = settings or EngineSettings()
        self._tags: dict[str, _TagState] = {}
        self._trackers: dict[str, PositionTracker] = {}
        model = self.settings.nlos_model
        self._classifier = DiagnosticsClassifier.from_dict(model["classifier"]) if model else DiagnosticsClassifier.default()
        self._bias_model = NlosBiasModel.from_dict(model["bias_correction"]) if model else NlosBiasModel.default()

    def locate(self, reports: Sequence[Report]) -> LocateResult:
        """Fixes for ``reports`` (in time order), with zone events."""
        estimates: list[_Estimate | str | None] = [None] * len(reports)
        by_site: dict[str, list[int]] = {}
        for i, report in enumerate(reports):
            by_site.setdefault(report.site_id, []).append(i)
        models: dict[str, SiteModel] = {}
        for site_id, indices in by_site.items():
            model = self._site_models(site_id)
            if model is None:
                for i in indices:
                    estimates[i] = "unknown_site"
                continue
            model.fit_surveys()
            models[site_id] = model
            uwb = [i for i in indices if isinstance(reports[i], UwbReport)]
            wifi = [i for i in indices if isinstance(reports[i], WifiScanReport)]
            for i, estimate in zip(uwb, self._uwb_estimates(model, [reports[i] for i in uwb])):
                estimates[i] = estimate
            for i, estimate in zip(wifi, self._wifi_estimates(model, [reports[i] for i in wifi])):
                estimates[i] = estimate
        taus = {site_id: self.selection_tau(model)["tau"] for site_id, model in models.items()
                if self.settings.method == "selection"}
        chosen = self._choose(reports, estimates, taus)
        if self.settings.tracking:
            chosen = self._track(reports, chosen, models)
        return self._finish(reports, chosen, models)

    # UWB --------------------------------------------------------------------------------

    def _uwb_estimates(self, model: SiteModel, reports: list[UwbReport]) -> list[_Estimate | str]:
        if not reports:
            return []
        if self.settings.method in WIFI_ONLY:
            return [EXCLUDED_UWB] * len(reports)
        out: list[_Estimate | str] = ["no_anchor_on_floor"] * len(reports)
        for floor_id, indices in self._by_floor(model, reports).items():
            floor = model.floors[floor_id]
            batch = [reports[i] for i in indices]
            for i, estimate in zip(indices, self._solve_floor(model, floor, batch)):
                out[i] = estimate
        return out

    @staticmethod
    def _by_floor(model: SiteModel, reports: list[UwbReport]) -> dict[str, list[int]]:
        """Report indices by the floor most of each report's answering anchors are on."""
        by_floor: dict[str, list[int]] = {}
        for i, report in enumerate(reports):
            floors = [model.anchor_floor[r.anchor_id][0] for r in report.ranges if r.anchor_id in model.anchor_floor]
            if floors:
                values, counts = np.unique(floors, return_counts=True)
                by_floor.setdefault(str(values[np.argmax(counts)]), []).append(i)
        return by_floor

    def _window_nlos(self, model: SiteModel, floor: FloorModel, reports: list[UwbReport], ranges_m: np.ndarray,
                     *, history: bool = True):
        """Seed 001's screen where it applies: (n, m) P(NLOS) in {0, 1} from the anchor's SVM
        for every range with a window (NaN elsewhere), and the ranges with each classified
        window's mean in place of its distance (seed 001: "a LOS window contributes its mean
        range"). A range's window is its ``samples_m`` when it carries k of them; otherwise,
        with ``history``, the tag's last k ranges to that anchor (this one included) when
        they span at most ``window_max_span_s``: a gateway that reports one range per round
        still gets seed 001's classification once the tag has ranged k times."""
        n, m = ranges_m.shape
        p_nlos = np.full((n, m), np.nan)
        svm = model.window_svm
        if self.settings.nlos_classifier != "window_svm" or svm is None:
            return p_nlos, ranges_m
        k = svm.window
        rows, cols, windows = [], [], []
        for row, report in enumerate(reports):
            state = self._tags.setdefault(report.tag_id, _TagState()) if history else None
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
                if window is None:
                    continue
                rows.append(row)
                cols.append(where[1])
                windows.append(window)
        if not windows:
            return p_nlos, ranges_m
        windows_m = np.array(windows, dtype=float)
        anchor_ids = np.array([floor.anchor_ids[c] for c in cols], dtype=str)
        p_nlos[rows, cols] = svm.predict(windows_m, anchor_ids).astype(float)
        ranges_m = ranges_m.copy()
        ranges_m[rows, cols] = svm.window_range_m(windows_m)
        return p_nlos, ranges_m

    def _arrays(self, model: SiteModel, floor: FloorModel, reports: list[UwbReport]):
        n, m = len(reports), len(floor.anchor_ids)
        ranges_m = np.full((n, m), np.nan)
        rx_dbm = np.full((n, m), np.nan)
        fp_dbm = np.full((n, m), np.nan)
        heights_m = np.empty(n)
        for row, report in enumerate(reports):
            heights_m[row] = model.tag_heights_m.get(report.tag_id, self.settings.default_tag_height_m)
            for reading in report.ranges:
                where = model.anchor_floor.get(reading.anchor_id)
                if where is None or where[0] != floor.id:
                    continue
                col = where[1]
                ranges_m[row, col] = reading.distance_m
                if reading.rx_power_dbm is not None:
                    rx_dbm[row, col] = reading.rx_power_dbm
                if reading.fp_power_dbm is not None:
                    fp_dbm[row, col] = reading.fp_power_dbm
        return ranges_m, rx_dbm, fp_dbm, heights_m

    def _solve_floor(self, model: SiteModel, floor: FloorModel, reports: list[UwbReport]) -> list[_Estimate | str]:
        s = self.settings
        method = s.method
        ranges, rx, fp, heights = self._arrays(model, floor, reports)
        p_window, window_ranges = self._window_nlos(model, floor, reports, ranges)
        n = len(reports)
        valid = np.isfinite(ranges)
        out = _Emitter(floor, heights, n)
        everything = np.arange(n)
        no_nlos = np.zeros_like(valid)
        if method == "lss":
            sol = solve_ranges(floor.anchor_positions_m, ranges, tag_height_m=heights, range_sigma_m=s.range_sigma_m)
            out.emit(everything, sol.position_m, sol.covariance_m2, ["lss"] * n, valid, no_nlos, status=sol.status,
                     quality={"gdop": sol.gdop, "residual_rms_m": sol.residual_rms_m})
        elif method == "llse":
            position, status = llse(floor.anchor_positions_m, ranges, tag_height_m=heights)
            sigma = crlb_rmse_2d(floor.anchor_positions_m, position, range_sigma_m=s.range_sigma_m, mask=valid)
            out.emit(everything, position, isotropic_covariance(sigma), ["llse"] * n, valid, no_nlos, status=status)
        elif method == "wce":
            position = weighted_centroid(floor.anchor_positions_m, ranges)
            status = np.where(valid.sum(axis=1) >= 1, SolveStatus.OK, SolveStatus.TOO_FEW_RANGES)
            out.emit(everything, position, None, ["wce"] * n, valid, no_nlos, status=status)
        elif method in ("knn_distance", "fpe"):
            knn = (model.distance_knn if method == "knn_distance" else model.distance_fpe).get(floor.id)
            if knn is None:
                return ["no_labelled_uwb_survey"] * n
            xy, status = knn.predict(np.nan_to_num(ranges, nan=0.0))
            out.emit(everything, np.column_stack([xy, heights]), None, ["uwb_fp"] * n, valid, no_nlos, status=status)
        elif method == "faul":
            if floor.id not in model.faul:
                return ["no_uwb_survey"] * n
            self._faul(model, floor, everything, ranges, heights, out)
        elif method in ("auto", "fused") and floor.id in model.faul:
            # A surveyed FAUL site knows each zone's LOS-set: trilateration on it, measured where
            # the anchors answered, virtual distances where not (seed 000), beats screening every
            # range (measured: see README); where FAUL cannot fix, the screen takes over.
            self._faul(model, floor, everything, ranges, heights, out)
            rest = np.array([i for i in range(n) if not isinstance(out.items[i], _Estimate)], dtype=int)
            if rest.size:
                self._screened(floor, window_ranges[rest], rx[rest], fp[rest], heights[rest], out, rest,
                               p_window=p_window[rest])
        else:
            self._screened(floor, window_ranges, rx, fp, heights, out, everything, p_window=p_window)
        return out.items

    def _screened(self, floor: FloorModel, ranges, rx, fp, heights, out: _Emitter, rows: np.ndarray, *,
                  p_window: np.ndarray) -> None:
        """LOS-screened trilateration of ``rows`` (Filtered_LSS with the rule or seed 001's
        window SVMs, or the ladder's mitigated screen)."""
        rule_only = self.settings.method in ("filtered_lss", "selection")
        screened = self._screen(floor, ranges, rx, fp, heights, rule_only=rule_only, p_window=p_window)
        sol = screened.solution
        los_count = (screened.used_mask & ~screened.nlos_mask).sum(axis=1)
        weak = "lss" if rule_only else "uwb_nlos"
        labels = ["uwb" if lo else weak for lo in screened.los_only]
        out.emit(rows, sol.position_m, sol.covariance_m2, labels, screened.used_mask, screened.nlos_mask,
                 status=sol.status, los_count=los_count, los_only=screened.los_only,
                 quality={"gdop": sol.gdop, "residual_rms_m": sol.residual_rms_m})

    def _screen(self, floor: FloorModel, ranges, rx, fp, heights, *, rule_only: bool, p_window: np.ndarray):
        s = self.settings
        # Seed 001's SVM decides the ranges that carry a window; the rule the others.
        window = p_window if np.isfinite(p_window).any() else None
        if rule_only:
            return locate_uwb(floor.anchor_positions_m, ranges, rx_power_dbm=rx, fp_power_dbm=fp,
                              tag_height_m=heights, range_sigma_m=s.range_sigma_m,
                              power_threshold_db=s.nlos_power_threshold_db, nlos_weight=1.0,
                              nlos_probability=window)
        if s.nlos_classifier != "diagnostics":
            # The rule, then NLOS ranges down-weighted: no assumption about this hardware's excess.
            return locate_uwb(floor.anchor_positions_m, ranges, rx_power_dbm=rx, fp_power_dbm=fp,
                              tag_height_m=heights, range_sigma_m=s.range_sigma_m,
                              power_threshold_db=s.nlos_power_threshold_db, nlos_weight=s.nlos_weight,
                              nlos_probability=window)
        # The model trained on real labelled ranges, and its learned NLOS excess subtracted
        # (both from the Kolakowski hardware: choose this where the anchors are alike).
        p_nlos = self._classifier.predict_proba(rx, fp, ranges)
        corrected, weights = nlos_bias_correction(ranges, p_nlos, rx_power_dbm=rx, fp_power_dbm=fp,
                                                  model=self._bias_model)
        return locate_uwb(floor.anchor_positions_m, ranges, rx_power_dbm=rx, fp_power_dbm=fp,
                          tag_height_m=heights, range_sigma_m=s.range_sigma_m,
                          power_threshold_db=s.nlos_power_threshold_db, nlos_weight=s.nlos_weight,
                          nlos_probability=p_nlos, fallback_ranges_m=corrected,
                          fallback_weights=np.where(np.isfinite(p_nlos), weights, 1.0))

    def _faul(self, model: SiteModel, floor: FloorModel, rows: np.ndarray, ranges, heights, out: _Emitter) -> None:
        faul, _zones = model.faul[floor.id]
        estimate = faul.predict(ranges, tag_height_m=heights)
        labels = ["uwb_vdm" if v.any() else "uwb" for v in estimate.virtual_mask]
        measured = estimate.used_mask & ~estimate.virtual_mask
        # Measured ranges outside the zone's LOS-set are NLOS by the survey's design.
        outside = np.isfinite(ranges) & ~estimate.used_mask
        # FAUL's weights are relative (w_p = 3 for a measured range): scale so that a measured
        # range counts with the ranging sigma and a virtual one with sqrt(w_p / w_s) times it.
        covariance = estimate.solution.covariance_m2 * faul.w_primary
        out.emit(rows, estimate.position_m, covariance, labels, measured, outside,
                 status=estimate.status, los_count=measured.sum(axis=1), los_only=~estimate.virtual_mask.any(axis=1),
                 quality={"gdop": estimate.solution.gdop, "virtual_distances": estimate.virtual_mask.sum(axis=1)})

    # WiFi -------------------------------------------------------------------------------

    def _wifi_estimates(self, model: SiteModel, reports: list[WifiScanReport]) -> list[_Estimate | str]:
        if not reports:
            return []
        if self.settings.method in UWB_ONLY:
            return [EXCLUDED_WIFI] * len(reports)
        if model.wifi is None:
            return ["no_wifi_survey"] * len(reports)
        rss = model.rss_matrix([r.rss_dbm for r in reports])
        kind = RP_METHODS.get(self.settings.method) or ("dnn" if self.settings.method == "selection" else None)
        if kind is not None:
            return self._rp_estimates(model, reports, rss, kind)
        estimate = model.wifi.predict(rss)
        out: list[_Estimate | str] = []
        covariance = isotropic_covariance(estimate.accuracy_m)
        for row, report in enumerate(reports):
            if estimate.status[row] != 0:
                out.append("no_ap_in_common")
                continue
            out.append(_Estimate(
                floor=str(estimate.floor[row]), xy=np.array(estimate.position_m[row], dtype=float),
                z_m=model.tag_heights_m.get(report.tag_id, self.settings.default_tag_height_m),
                P=covariance[row], method="wifi", anchors_used=[], nlos_anchors=[],
                quality={"aps_heard": len(report.rss_dbm)},
            ))
        return out

    def _rp_estimates(self, model: SiteModel, reports: list[WifiScanReport], rss: np.ndarray, kind: str) -> list:
        """Scans classified to a reference point (seed 001), with the out-of-fold accuracy of
        the predicted point that the selection rule compares with tau."""
        fitted = model.rp_model(kind)
        if fitted is None:
            return ["no_reference_points"] * len(reports)
        classifier, accuracy = fitted
        heard = np.isfinite(rss).any(axis=1)
        prediction = classifier.predict_rp(np.where(heard[:, None], rss, np.nan))
        spread = model.wifi.min_accuracy_m if hasattr(model.wifi, "min_accuracy_m") else 1.0
        out: list = []
        for row, report in enumerate(reports):
            if not heard[row]:
                out.append("no_ap_in_common")
                continue
            rp = classifier.rp_ids_[prediction.rp_index[row]]
            rp_accuracy = accuracy.get(rp, float("nan"))
            # A point classifier states no spread; take the RP's own CV accuracy into it:
            # a point right 90% of the time is believed within about a grid step.
            sigma = spread / max(rp_accuracy, 0.1) if np.isfinite(rp_accuracy) else 3.0 * spread
            out.append(_Estimate(
                floor=str(prediction.floor[row]), xy=np.array(prediction.position_m[row], dtype=float),
                z_m=model.tag_heights_m.get(report.tag_id, self.settings.default_tag_height_m),
                P=isotropic_covariance([sigma])[0], method="wifi", anchors_used=[], nlos_anchors=[],
                quality={"rp_id": str(rp), "rp_accuracy": _finite(rp_accuracy),
                         "confidence": _finite(prediction.confidence[row])},
            ))
        return out

    # The ladder: which estimate stands for each report ---------------------------------

    def _choose(self, reports: Sequence[Report], estimates: list[_Estimate | str | None],
                taus: dict[str, float]) -> list[_Estimate | str]:
        s = self.settings
        chosen: list[_Estimate | str] = []
        for report, estimate in zip(reports, estimates):
            state = self._tags.setdefault(report.tag_id, _TagState())
            if isinstance(report, WifiScanReport):
                if isinstance(estimate, _Estimate):
                    state.wifi, state.wifi_s = estimate, report.timestamp_s
                    if s.method in LADDER and report.timestamp_s - state.last_uwb_fix_s < s.wifi_fallback_after_s:
                        # UWB is fixing this tag; the scan waits to be paired with its next report.
                        estimate = SUPERSEDED
                chosen.append(estimate or "unlocated")
                continue
            if not isinstance(estimate, _Estimate):
                chosen.append(estimate or "unlocated")
                continue
            state.last_uwb_fix_s = report.timestamp_s
            paired = state.wifi if report.timestamp_s - state.wifi_s <= s.pair_window_s else None
            if paired is not None and paired.floor == estimate.floor:
                if s.method == "selection":
                    estimate = self._select(estimate, paired, taus[report.site_id])
                elif s.method in ("auto", "fused") and not estimate.los_only and estimate.P is not None:
                    estimate = self._fuse(estimate, paired)
            chosen.append(estimate)
        return chosen

    def _fuse(self, uwb: _Estimate, wifi: _Estimate) -> _Estimate:
        fused = fuse_positions(uwb.xy[None], uwb.P[None], wifi.xy[None], wifi.P[None])
        if not fused.fused[0]:
            return replace(uwb, quality={**uwb.quality, "wifi_inconsistent": True})
        return replace(uwb, xy=fused.position_m[0], P=fused.covariance_m2[0], method="fused",
                       quality={**uwb.quality, "fusion_mahalanobis": float(fused.mahalanobis[0])})

    def _select(self, uwb: _Estimate, wifi: _Estimate, tau: float) -> _Estimate:
        accuracy = wifi.quality.get("rp_accuracy")
        use_wifi = uwb.los_count < 3 or (accuracy is not None and accuracy > tau)
        chosen = wifi if use_wifi else uwb
        # -inf ("always WiFi") is not JSON: null.
        return replace(chosen, quality={**chosen.quality, "selection_tau": _finite(tau)})

    def selection_tau(self, model: SiteModel) -> dict:
        """Seed 001's threshold for ``model``'s site: LOCUS_SELECTION_TAU when set, else the
        tau :func:`~app.estimation.wifi_models.choose_tau` picks on the survey (once per
        site model): every WiFi survey scan's out-of-fold DNN fix, paired with the
        Filtered_LSS fixes of the located UWB survey reports at the same reference point.
        The UWB side is in-sample for the window SVM (it trained on those windows), which
        flatters UWB and so errs towards trusting WiFi less. Returns ``{"tau", "source",
        ...}``."""
        if self.settings.selection_tau is not None:
            return {"tau": float(self.settings.selection_tau), "source": "setting"}
        cached = model.extras.get("selection_tau")
        if cached is None:
            cached = model.extras["selection_tau"] = self._survey_tau(model)
        return cached

    def _survey_tau(self, model: SiteModel) -> dict:
        default = {"tau": DEFAULT_SELECTION_TAU, "source": "default"}
        # (rp_model also holds the accuracy map the online rule uses; tau is chosen without it)
        if model.rp_model("dnn") is None or not model.located_uwb_survey or model.wifi_fingerprints is None:
            return default
        wifi = model.wifi_fingerprints
        out_of_fold = model.extras["rp_dnn_out_of_fold"]
        uwb_at = self._survey_uwb_by_point(model)
        predicted = np.asarray(out_of_fold["predicted"], dtype=object)
        accuracy = _leave_one_out_accuracy(predicted, predicted == model._rp_labels(wifi))
        rows, los, e_uwb = [], [], []
        for i, (x, y) in enumerate(wifi.positions_m):
            paired = uwb_at.get((round(float(x), 2), round(float(y), 2)))
            if paired is None or (paired[1] >= 3 and not np.isfinite(paired[0])):
                continue
            rows.append(i)
            e_uwb.append(paired[0])
            los.append(paired[1])
        if len(rows) < MIN_TAU_PAIRS:
            return default
        rows = np.asarray(rows)
        e_wifi = np.linalg.norm(out_of_fold["position_m"][rows] - wifi.positions_m[rows], axis=1)
        tau, report = choose_tau(accuracy[rows], np.array(los), e_wifi, np.array(e_uwb))
        return {"tau": tau, "source": "survey", "pairs": int(rows.size), "mean_error_m": report["mean_error_m"],
                "wifi_fraction": report["wifi_fraction"], "curve": report["curve"]}

    def _survey_uwb_by_point(self, model: SiteModel) -> dict[tuple[float, float], tuple[float, int]]:
        """Filtered_LSS on the located UWB survey reports: per surveyed point (x, y to the
        centimetre) the mean horizontal error and the median LOS count."""
        prints = model.located_uwb_survey
        reports = [UwbReport(model.site_id, "survey", 0.0, tuple(
            RangeReading(r["anchor_id"], r["distance_m"], r.get("rx_power_dbm"), r.get("fp_power_dbm"),
                         tuple(r["samples_m"]) if r.get("samples_m") else None) for r in p["ranges"]))
            for p in prints]
        truth = np.array([[p["x_m"], p["y_m"]] for p in prints], dtype=float)
        error_m = np.full(len(reports), np.nan)
        los_count = np.zeros(len(reports), dtype=int)
        for floor_id, rows in self._by_floor(model, reports).items():
            floor = model.floors[floor_id]
            batch = [reports[i] for i in rows]
            ranges, rx, fp, heights = self._arrays(model, floor, batch)
            p_window, window_ranges = self._window_nlos(model, floor, batch, ranges, history=False)
            screened = self._screen(floor, window_ranges, rx, fp, heights, rule_only=True, p_window=p_window)
            rows = np.asarray(rows)
            error_m[rows] = np.linalg.norm(screened.solution.position_m[:, :2] - truth[rows], axis=1)
            los_count[rows] = (screened.used_mask & ~screened.nlos_mask).sum(axis=1)
        keys = [(round(float(x), 2), round(float(y), 2)) for x, y in truth]
        out: dict[tuple[float, float], tuple[float, int]] = {}
        for key in dict.fromkeys(keys):
            at = np.array([k == key for k in keys])
            finite = np.isfinite(error_m[at])
            out[key] = (float(error_m[at][finite].mean()) if finite.any() else np.nan, int(np.median(los_count[at])))
        return out

    # Tracking ---------------------------------------------------------------------------

    def _track(self, reports: Sequence[Report], chosen: list[_Estimate | str], models: dict) -> list[_Estimate | str]:
        out = self._track_ranges(reports, list(chosen), models)
        rows = [i for i, c in enumerate(chosen) if isinstance(c, _Estimate) and c.P is not None]
        by_site: dict[str, list[int]] = {}
        for i in rows:
            by_site.setdefault(reports[i].site_id, []).append(i)
        for site_id, indices in by_site.items():
            tracker = self._trackers.setdefault(site_id, PositionTracker(self.settings.tracker))
            update = tracker.update(
                [f"{reports[i].tag_id}@{chosen[i].floor}" for i in indices],
                np.array([reports[i].timestamp_s for i in indices]),
                np.stack([chosen[i].xy for i in indices]),
                np.stack([chosen[i].P + 1e-6 * np.eye(2) for i in indices]),
            )
            for k, i in enumerate(indices):
                if not np.isfinite(update.position_m[k]).all():
                    continue
                estimate = chosen[i]
                # The filter treats fix errors as white, but multipath and NLOS biases repeat
                # while a tag stands still or walks slowly, and averaging does not remove them:
                # the stated covariance is the filter's or the fix's, whichever is larger (on
                # the Kolakowski epochs the filter's alone covered 1% of the errors).
                P = update.covariance_m2[k]
                if np.trace(estimate.P) > np.trace(P):
                    P = estimate.P
                out[i] = replace(estimate, xy=update.position_m[k], P=P, quality={
                    **estimate.quality, "tracked": True, "gated": not bool(update.accepted[k]),
                    "speed_mps": float(np.hypot(*update.velocity_mps[k])),
                })
        return out

    def _track_ranges(self, reports: Sequence[Report], chosen: list[_Estimate | str], models: dict) -> list:
        """Reports with too few ranges for a fix update the tag's track range by range
        (range-only EKF), as tags that range one anchor at a time need."""
        rows: list[tuple[int, str, int, float, float]] = []  # (report, floor, column, range, height)
        for i, (report, estimate) in enumerate(zip(reports, chosen)):
            if estimate != SolveStatus.TOO_FEW_RANGES.name.lower() or not isinstance(report, UwbReport):
                continue
            model = models[report.site_id]
            height = model.tag_heights_m.get(report.tag_id, self.settings.default_tag_height_m)
            for reading in report.ranges:
                where = model.anchor_floor.get(reading.anchor_id)
                if where is not None:
                    rows.append((i, where[0], where[1], reading.distance_m, height))
        if not rows:
            return chosen
        for site_id in {reports[r[0]].site_id for r in rows}:
            mine = [r for r in rows if reports[r[0]].site_id == site_id]
            model = models[site_id]
            tracker = self._trackers.setdefault(site_id, PositionTracker(self.settings.tracker))
            anchors = np.stack([model.floors[floor].anchor_positions_m[col] for _, floor, col, _, _ in mine])
            update = tracker.update_range(
                [f"{reports[i].tag_id}@{floor}" for i, floor, _, _, _ in mine],
                np.array([reports[i].timestamp_s for i, *_ in mine]), anchors,
                np.array([r[3] for r in mine]), self.settings.range_sigma_m,
                tag_height_m=np.array([r[4] for r in mine]),
            )
            for k, (i, floor, col, _, height) in enumerate(mine):
                if not np.isfinite(update.position_m[k]).all():
                    continue
                chosen[i] = _Estimate(
                    floor=floor, xy=update.position_m[k], z_m=height, P=update.covariance_m2[k],
                    method="uwb_ekf", anchors_used=[model.floors[floor].anchor_ids[col]], nlos_anchors=[],
                    quality={"tracked": True, "gated": not bool(update.accepted[k])},
                )
        return chosen

    # Per-tag state and output -----------------------------------------------------------

    def _finish(self, reports: Sequence[Report], chosen: list[_Estimate | str], models: dict) -> LocateResult:
        result = LocateResult()
        computed_at = time.time()
        for i, (report, estimate) in enumerate(zip(reports, chosen)):
            if not isinstance(estimate, _Estimate):
                reason = estimate or "unlocated"
                result.unfixed[reason] = result.unfixed.get(reason, 0) + 1
                result.reasons.append(reason)
                continue
            model = models[report.site_id]
            floor = model.floors.get(estimate.floor)
            zone = floor.zones_of(estimate.xy[None])[0] if floor else None
            accuracy = estimate.accuracy_m
            fix = Fix(
                tag_id=report.tag_id, site_id=report.site_id, floor=estimate.floor,
                x_m=float(estimate.xy[0]), y_m=float(estimate.xy[1]), z_m=float(estimate.z_m),
                accuracy_m=accuracy if accuracy is None or np.isfinite(accuracy) else None,
                method=estimate.method, anchors_used=estimate.anchors_used, nlos_anchors=estimate.nlos_anchors,
                zone_id=zone, timestamp=report.timestamp_s, computed_at=computed_at,
                quality=_quality(estimate),
            )
            self._zone_events(self._tags.setdefault(report.tag_id, _TagState()), fix, model, result.events)
            result.fixes.append(fix)
            result.report_indices.append(i)
            result.reasons.append(None)
        return result

    def _zone_events(self, state: _TagState, fix: Fix, model: SiteModel, events: list[ZoneEvent]) -> None:
        if fix.zone_id == state.zone_id:
            return
        names = model.zone_names
        if state.zone_id is not None:
            events.append(ZoneEvent(fix.tag_id, fix.site_id, state.zone_id, names.get(state.zone_id),
                                    state.floor, "exit", fix.timestamp))
        if fix.zone_id is not None:
            events.append(ZoneEvent(fix.tag_id, fix.site_id, fix.zone_id, names.get(fix.zone_id),
                                    fix.floor, "enter", fix.timestamp))
        state.zone_id, state.floor = fix.zone_id, fix.floor

    def forget_tag(self, tag_id: str) -> None:
        self._tags.pop(tag_id, None)
        for tracker in self._trackers.values():
            for track_id in [t for t in tracker.track_ids if t.startswith(f"{tag_id}@")]:
                tracker.forget(track_id)


def _quality(estimate: _Estimate) -> dict:
    """What the estimator knows about a fix beyond CONTRACT §4's fields: its 2x2 horizontal
    covariance (m2), and where the method gives them GDOP, residual RMS, tracking flags."""
    quality = dict(estimate.quality)
    if estimate.P is not None and np.isfinite(estimate.P).all():
        quality["covariance_m2"] = [[round(float(v), 8) for v in row] for row in estimate.P]
    return quality


def _leave_one_out_accuracy(predicted: np.ndarray, correct: np.ndarray) -> np.ndarray:
    """Each scan's predicted-RP accuracy (seed 001 eq. 1 "by predicted") counted without the
    scan itself, NaN where no other scan was predicted as that RP: with a few scans per RP the
    accuracy counted with the scan rewards exactly the scans it was right on, and a tau chosen
    on it would trust WiFi too much."""
    totals: dict = {}
    for rp, ok in zip(predicted.tolist(), correct.tolist()):
        n, right = totals.get(rp, (0, 0))
        totals[rp] = (n + 1, right + int(ok))
    out = np.full(predicted.size, np.nan)
    for i, (rp, ok) in enumerate(zip(predicted.tolist(), correct.tolist())):
        n, right = totals[rp]
        if n > 1:
            out[i] = (right - int(ok)) / (n - 1)
    return out


def _finite(value) -> float | None:
    value = float(value)
    return value if np.isfinite(value) else None
