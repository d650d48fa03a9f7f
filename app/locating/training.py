"""Fitting a site's survey models beside locating, and swapping them in whole.

``train_site`` fits, from a site's survey rows (plain dicts), every survey-dependent
estimator the given methods name (:mod:`app.estimation.methods`), seed 001's window SVMs
and, for ``selection``, the threshold tau, into one immutable :class:`TrainedModels`.
:class:`Trainer` runs it on a background thread: the engine keeps locating with the site's
previous models (``SiteModel.trained``) until the new ones are assigned in one step; a fit
that raises leaves the previous models serving and its reason in the status.
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from app.estimation.contract import RangeBatch
from app.estimation.los_classifiers import MIN_SVM_WINDOWS, SVM_WINDOW, WindowStatisticsSvm, survey_windows
from app.estimation.methods import ESTIMATORS, METHODS, build
from app.estimation.wifi_models import choose_tau, leave_one_out_rp_accuracy
from app.locating.site_model import SiteModel

# Seed 001 leaves tau open; this is the threshold where a site's survey cannot choose one.
DEFAULT_SELECTION_TAU = 0.8
# Fewer paired survey scans than this choose nothing.
MIN_TAU_PAIRS = 10


@dataclass(frozen=True)
class TrainedModels:
    """Everything fitted from one site version's survey (replaced whole, never edited).

    estimators : {(estimator name, floor id or None for WiFi): fitted estimator}
    window_svm : seed 001's per-anchor SVMs, or None (no surveyed windows)
    selection_tau : {"tau", "source", ...} for ``selection`` (None when not asked for)
    """

    site_version: int
    geometry_key: tuple
    estimators: Mapping[tuple[str, str | None], object]
    window_svm: WindowStatisticsSvm | None
    selection_tau: dict | None
    survey_lines: Mapping[str, int]
    methods: frozenset[str]
    fitted_at: float
    info: Mapping = field(default_factory=dict)
    number: int | None = None  # its model version once recorded (issue 12), else None


def geometry_digest(geometry_key: tuple) -> str:
    """A short stable digest of :meth:`SiteModel.geometry_key`: stored with each model version,
    so that a version is only ever restored onto the anchor layout it was fitted for."""
    return hashlib.sha256(repr(geometry_key).encode()).hexdigest()[:40]


def _plain(value, *, max_items: int = 64):
    """``value`` as JSON (floats rounded to 4 decimals; arrays longer than ``max_items`` left out)."""
    if isinstance(value, np.ndarray):
        return None if value.size > max_items else _plain(value.tolist())
    if isinstance(value, Mapping):
        out = {str(k): _plain(v) for k, v in value.items()}
        return {k: v for k, v in out.items() if v is not None}
    if isinstance(value, (list, tuple)):
        return None if len(value) > max_items else [_plain(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return round(float(value), 4) if np.isfinite(value) else None
    return value if isinstance(value, str) or value is None else str(value)


def fit_figures(trained: TrainedModels) -> dict:
    """The cross-validated figures of one fit, per estimator (as JSON): the WiFi kNN's grouped
    cross-validation choice and error, the RP classifiers' out-of-fold RP accuracy (seed 001
    eq. 1) and position error, FAUL's chosen VDM neighbours with their cross-validated mean
    distance error and its database sizes, the window SVMs and seed 001's tau."""
    figures: dict = {}
    for (name, floor_id), estimator in sorted(trained.estimators.items(), key=lambda kv: (kv[0][0], kv[0][1] or "")):
        entry: dict = {}
        selection = getattr(estimator, "selection_", None)
        if isinstance(selection, Mapping):
            entry["selection"] = _plain({k: v for k, v in selection.items() if k != "candidates"})
        out_of_fold = getattr(estimator, "out_of_fold_", None)
        if isinstance(out_of_fold, Mapping) and "predicted" in out_of_fold:
            predicted = np.asarray(out_of_fold["predicted"], dtype=object)
            truth = np.asarray(estimator.scan_rp_ids_, dtype=object)
            entry["rp_accuracy_out_of_fold"] = _plain(float(np.mean(predicted == truth)))
            if "position_m" in out_of_fold:
                error_m = np.linalg.norm(np.asarray(out_of_fold["position_m"])[:, :2]
                                         - np.asarray(estimator.scan_positions_m_)[:, :2], axis=1)
                entry["mean_error_m_out_of_fold"] = _plain(float(np.nanmean(error_m)))
            entry["scans"] = int(truth.size)
        for inner in (estimator, getattr(estimator, "faul_", None)):
            if inner is not None and getattr(inner, "vdm_neighbors_", None) is not None:
                cv = np.asarray(getattr(inner, "vdm_cv_mde_m_", []), dtype=float)
                entry["vdm_neighbors"] = int(inner.vdm_neighbors_)
                if np.isfinite(cv).any():
                    entry["vdm_cv_mean_distance_error_m"] = _plain(float(np.nanmin(cv)))
                entry["distance_fingerprints"] = int(inner.distance_db_m_.shape[0])
                entry["zone_fingerprints"] = int(inner.zone_db_zones_.size)
        figures[name if floor_id is None else f"{name}@{floor_id}"] = entry
    if trained.info.get("window_svm"):
        figures["window_svm"] = _plain(trained.info["window_svm"])
    if trained.selection_tau:
        figures["selection_tau"] = _plain({k: v for k, v in trained.selection_tau.items() if k != "curve"})
    for key, value in trained.info.items():
        if key not in ("window_svm", "wifi_selection"):
            figures[key] = _plain(value)
    return figures


def survey_estimators(methods: Iterable[str]) -> list[str]:
    """The estimators of ``methods`` that learn from a survey, in registry order."""
    wanted = {name for method in methods for name in METHODS[method].estimators}
    return [name for name, spec in ESTIMATORS.items() if name in wanted and spec.requires_survey]


def located_ranges(rows: list[dict]) -> list[dict]:
    """Survey rows in the ranges form at a known position (seed 001's UWB offline phase)."""
    return [r for r in rows if r.get("ranges") and r.get("x_m") is not None and r.get("y_m") is not None]


def train_site(site: SiteModel, wifi_rows: list[dict], uwb_rows: list[dict], *, settings,
               methods: Iterable[str]) -> TrainedModels:
    """Fit ``site``'s survey models for ``methods`` (``settings``: the engine's
    :class:`~app.locating.engine.EngineSettings`; its fields reach every estimator that takes
    an argument of that name, and its ``default_tag_height_m`` is the surveying tag's height)."""
    methods = frozenset(methods)
    params = settings.estimator_settings()
    height = settings.default_tag_height_m
    estimators: dict[tuple[str, str | None], object] = {}
    info: dict = {}
    wifi_survey = site.wifi_survey(wifi_rows, tag_height_m=height)
    floor_surveys = {floor_id: site.floor_survey(floor, uwb_rows, tag_height_m=height)
                     for floor_id, floor in site.floors.items()}
    for name in survey_estimators(methods):
        if ESTIMATORS[name].kind == "wifi":
            estimators[(name, None)] = build(name, params).fit(wifi_survey)
            selection = getattr(estimators[(name, None)], "selection_", None)
            if selection is not None:
                info["wifi_selection"] = selection
            continue
        for floor_id, survey in floor_surveys.items():
            if survey.anchor_positions_m.shape[0]:
                estimators[(name, floor_id)] = build(name, params).fit(survey)
    located = located_ranges(uwb_rows)
    residuals = survey_range_residuals(site, located, tag_height_m=height,
                                       threshold_db=getattr(settings, "nlos_power_threshold_db", 4.0))
    if residuals:
        info["range_residuals"] = residuals
    svm = fit_window_svm(site, located, tag_height_m=height, info=info)
    trained = TrainedModels(
        site_version=site.version, geometry_key=site.geometry_key(), estimators=estimators, window_svm=svm,
        selection_tau=None, survey_lines={"wifi": len(wifi_rows), "uwb": len(uwb_rows),
                                          "uwb_online": sum(1 for r in uwb_rows if r.get("source") == "online")},
        methods=methods,
        fitted_at=time.time(), info=info,
    )
    if "selection" in methods:
        tau = ({"tau": float(settings.selection_tau), "source": "setting"} if settings.selection_tau is not None
               else survey_tau(site, trained, located, settings))
        trained = TrainedModels(**{**trained.__dict__, "selection_tau": tau})
    return trained


def survey_range_residuals(site: SiteModel, located: list[dict], *, tag_height_m: float,
                           threshold_db: float) -> dict:
    """Per floor, the located survey's range errors against the true distances, ranges the
    power rule calls NLOS left out (:func:`app.estimation.ranging_noise.survey_residuals`):
    the prior of the floor's ranging sigma."""
    from app.estimation.nlos import nlos_from_power
    from app.estimation.ranging_noise import survey_residuals

    out = {}
    for floor_id, floor in site.floors.items():
        rows = [r for r in located if any(site.anchor_floor.get(x["anchor_id"], ("",))[0] == floor_id
                                          for x in r["ranges"])]
        if not rows:
            continue
        # One row per ranging round: a range's samples_m where it has them (its distance_m
        # is then their mean, whose noise is the samples' over sqrt(k)), else its distance.
        m = len(floor.anchor_ids)
        ranges_l, rx_l, fp_l, pos_l = [], [], [], []
        for row in rows:
            cells = []
            for r in row["ranges"]:
                where = site.anchor_floor.get(r["anchor_id"])
                if where is None or where[0] != floor_id:
                    continue
                values = list(r.get("samples_m") or ()) or [r["distance_m"]]
                cells.append((where[1], values, r.get("rx_power_dbm"), r.get("fp_power_dbm")))
            for k in range(max((len(c[1]) for c in cells), default=0)):
                d, a, b = np.full(m, np.nan), np.full(m, np.nan), np.full(m, np.nan)
                for j, values, rx_dbm, fp_dbm in cells:
                    if k < len(values):
                        d[j] = values[k]
                        a[j] = np.nan if rx_dbm is None else rx_dbm
                        b[j] = np.nan if fp_dbm is None else fp_dbm
                ranges_l.append(d), rx_l.append(a), fp_l.append(b)
                pos_l.append([row["x_m"], row["y_m"], row.get("z_m") or tag_height_m])
        if not ranges_l:
            continue
        ranges, rx, fp = np.array(ranges_l), np.array(rx_l), np.array(fp_l)
        positions = np.array(pos_l, dtype=float)
        nlos, _ = nlos_from_power(rx, fp, threshold_db=threshold_db)
        e = survey_residuals(floor.anchor_positions_m, ranges, positions, exclude=nlos)
        if e.size:
            out[floor_id] = e
    return out


def fit_window_svm(site: SiteModel, located: list[dict], *, tag_height_m: float, info: dict):
    """Seed 001's offline phase: one SVM per anchor on the survey's labelled windows."""
    samples, true_m, anchors = [], [], []
    for row in located:
        tag = np.array([row["x_m"], row["y_m"], tag_height_m])
        for r in row["ranges"]:
            where = site.anchor_floor.get(r["anchor_id"])
            if where is None or len(r.get("samples_m") or ()) < SVM_WINDOW:
                continue
            anchor = site.floors[where[0]].anchor_positions_m[where[1]]
            samples.append(np.asarray(r["samples_m"], dtype=float))
            true_m.append(float(np.linalg.norm(anchor - tag)))
            anchors.append(r["anchor_id"])
    windows, labels, links = survey_windows(samples, np.array(true_m))
    if len(windows) < MIN_SVM_WINDOWS:
        return None
    anchor_ids = np.array(anchors, dtype=str)[links]
    svm = WindowStatisticsSvm(window=SVM_WINDOW).fit(windows, labels, anchor_ids)
    info["window_svm"] = {"windows": int(len(windows)), "nlos_share": round(float(labels.mean()), 3),
                          "anchors_with_own_svm": len(svm.models_)}
    return svm


def survey_tau(site: SiteModel, trained: TrainedModels, located: list[dict], settings) -> dict:
    """Seed 001's threshold chosen on the survey (:func:`~app.estimation.wifi_models.choose_tau`):
    every WiFi survey scan's out-of-fold DNN fix, paired with the Filtered_LSS fixes of the
    located UWB survey reports at the same reference point. The UWB side is in-sample for the
    window SVM (it trained on those windows), which flatters UWB and so errs towards trusting
    WiFi less."""
    default = {"tau": DEFAULT_SELECTION_TAU, "source": "default"}
    rp = trained.estimators.get(("wifi_dnn", None))
    if rp is None or rp.classifier_ is None or not located:
        return default
    uwb_at = _survey_uwb_by_point(site, trained, located, settings)
    predicted = np.asarray(rp.out_of_fold_["predicted"], dtype=object)
    accuracy = leave_one_out_rp_accuracy(predicted, predicted == rp.scan_rp_ids_)
    positions = np.asarray(rp.out_of_fold_["position_m"])
    truth = rp.scan_positions_m_
    rows, los, e_uwb = [], [], []
    for i, (x, y) in enumerate(truth.tolist()):
        paired = uwb_at.get((round(x, 2), round(y, 2)))
        if paired is None or (paired[1] >= 3 and not np.isfinite(paired[0])):
            continue
        rows.append(i)
        e_uwb.append(paired[0])
        los.append(paired[1])
    if len(rows) < MIN_TAU_PAIRS:
        return default
    rows = np.asarray(rows)
    e_wifi = np.linalg.norm(positions[rows] - truth[rows], axis=1)
    tau, report = choose_tau(accuracy[rows], np.array(los), e_wifi, np.array(e_uwb))
    return {"tau": tau, "source": "survey", "pairs": int(rows.size), "mean_error_m": report["mean_error_m"],
            "wifi_fraction": report["wifi_fraction"], "curve": report["curve"]}


def _survey_uwb_by_point(site: SiteModel, trained: TrainedModels, located: list[dict], settings) -> dict:
    """Filtered_LSS on the located UWB survey reports: per surveyed point (x, y to the
    centimetre) the mean horizontal error and the median LOS count."""
    from app.locating.engine import window_screen

    truth = np.array([[r["x_m"], r["y_m"]] for r in located], dtype=float)
    error_m = np.full(len(located), np.nan)
    los_count = np.zeros(len(located), dtype=int)
    by_floor: dict[str, list[int]] = {}
    for i, row in enumerate(located):
        floors = [site.anchor_floor[r["anchor_id"]][0] for r in row["ranges"] if r["anchor_id"] in site.anchor_floor]
        if floors:
            values, counts = np.unique(floors, return_counts=True)
            by_floor.setdefault(str(values[np.argmax(counts)]), []).append(i)
    for floor_id, rows in by_floor.items():
        floor = site.floors[floor_id]
        n, m = len(rows), len(floor.anchor_ids)
        ranges, rx, fp = (np.full((n, m), np.nan) for _ in range(3))
        cells, windows = [], []
        for k, i in enumerate(rows):
            for r in located[i]["ranges"]:
                where = site.anchor_floor.get(r["anchor_id"])
                if where is None or where[0] != floor_id:
                    continue
                ranges[k, where[1]] = r["distance_m"]
                rx[k, where[1]] = np.nan if r.get("rx_power_dbm") is None else r["rx_power_dbm"]
                fp[k, where[1]] = np.nan if r.get("fp_power_dbm") is None else r["fp_power_dbm"]
                samples = r.get("samples_m") or ()
                if trained.window_svm is not None and len(samples) >= trained.window_svm.window:
                    cells.append((k, where[1]))
                    windows.append(samples[-trained.window_svm.window:])
        p_window = np.full((n, m), np.nan)
        if settings.nlos_classifier == "window_svm" and trained.window_svm is not None:
            p_window, ranges = window_screen(trained.window_svm, floor, ranges, cells, windows)
        estimator = build("filtered_lss", settings.estimator_settings()).fit(site.floor_survey(
            floor, [], tag_height_m=settings.default_tag_height_m))
        est = estimator.predict(RangeBatch.of(ranges, rx_power_dbm=rx, fp_power_dbm=fp,
                                              tag_height_m=settings.default_tag_height_m, nlos_probability=p_window))
        rows = np.asarray(rows)
        error_m[rows] = np.linalg.norm(est.position_m[:, :2] - truth[rows], axis=1)
        los_count[rows] = est.los_count
    keys = [(round(float(x), 2), round(float(y), 2)) for x, y in truth]
    out: dict[tuple[float, float], tuple[float, int]] = {}
    for key in dict.fromkeys(keys):
        at = np.array([k == key for k in keys])
        finite = np.isfinite(error_m[at])
        out[key] = (float(error_m[at][finite].mean()) if finite.any() else np.nan, int(np.median(los_count[at])))
    return out


# --------------------------------------------------------------------------- in the background


@dataclass
class ModelStatus:
    """What ``GET /api/v1/sites/{site_id}/models`` serves for one site."""

    state: str = "none"  # none (no survey) | training | ready | failed
    version: int | None = None  # the site version being trained or last trained
    reason: str | None = None
    fitted_at: float | None = None
    serving_version: int | None = None
    survey_lines: dict = field(default_factory=lambda: {"wifi": 0, "uwb": 0, "uwb_online": 0})
    methods: list[str] = field(default_factory=list)
    model_version: int | None = None  # the recorded version that serves (issue 12)

    def serve(self, trained: TrainedModels) -> None:
        self.state, self.fitted_at, self.reason = "ready", trained.fitted_at, None
        self.serving_version = trained.site_version
        self.survey_lines = dict(trained.survey_lines)
        self.methods = sorted(trained.methods)
        self.model_version = trained.number

    def to_dict(self, site_id: str) -> dict:
        from datetime import datetime, timezone

        fitted = None if self.fitted_at is None else datetime.fromtimestamp(self.fitted_at, timezone.utc).isoformat()
        return {"site_id": site_id, "status": self.state, "version": self.version, "reason": self.reason,
                "fitted_at": fitted, "serving_version": self.serving_version, "survey_lines": dict(self.survey_lines),
                "methods": list(self.methods), "model_version": self.model_version}


class Trainer:
    """One background thread that fits sites' survey models, newest request per site first
    served; ``install(site, trained)`` is called with each result (on that thread)."""

    def __init__(self, *, background: bool = True):
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="locus-training") if background else None
        self._lock = threading.Lock()
        self._status: dict[str, ModelStatus] = {}
        self._jobs: dict[str, Future] = {}

    def status(self, site_id: str) -> ModelStatus:
        with self._lock:
            return self._status.setdefault(site_id, ModelStatus())

    def serving(self, site_id: str, trained: TrainedModels) -> None:
        """``trained`` serves the site without a fit here (a version recorded or restored elsewhere)."""
        status = self.status(site_id)
        with self._lock:
            status.version = trained.site_version
            status.serve(trained)

    def submit(self, site: SiteModel, job: Callable[[], TrainedModels | None],
               install: Callable[[TrainedModels], TrainedModels]) -> Future:
        status = self.status(site.site_id)
        with self._lock:
            status.state, status.version, status.reason = "training", site.version, None

        def run() -> TrainedModels | None:
            try:
                trained = job()
            except Exception as exc:  # a failed fit never stops locating: the old models serve
                with self._lock:
                    if status.version == site.version:
                        status.state, status.reason = "failed", f"{type(exc).__name__}: {exc}"
                return None
            with self._lock:
                stale = status.version != site.version
            if trained is not None and not stale:
                trained = install(trained)
                with self._lock:
                    status.serve(trained)
            elif trained is None and not stale:
                with self._lock:
                    status.state = "none"
            return trained

        if self._pool is None:
            future: Future = Future()
            future.set_result(run())
        else:
            future = self._pool.submit(run)
        with self._lock:
            self._jobs[site.site_id] = future
        return future

    def wait(self, site_id: str, timeout_s: float | None = None) -> None:
        """Block until the site's latest training has finished (tests, ``locus eval``)."""
        with self._lock:
            future = self._jobs.get(site_id)
        if future is not None:
            future.result(timeout=timeout_s)

    def shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
