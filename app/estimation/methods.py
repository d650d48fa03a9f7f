"""The registry of locating methods: the one vocabulary the engine, the settings, the site
settings API and ``locus eval`` read.

Two kinds of entry:

- an **estimator** (:data:`ESTIMATORS`): one class of the core following
  :mod:`app.estimation.contract` (``fit(Survey)``, ``predict(batch) -> Estimate``), with the
  constructor arguments that make it this method;
- a **method** (:data:`METHODS`): what a site or ``locus eval`` selects. A plain method runs
  one estimator; a ladder names the estimators it tries on ranging reports (in turn: a row
  the first cannot fix goes to the next), the WiFi estimator, how the two combine
  (``"fuse"``: covariance-weighted fusion of a UWB fix that is not LOS-only with the tag's
  recent scan; ``"select"``: seed 001's tau rule) and whether a Kalman tracker follows.

Adding a method is one module with its estimator class and one entry here (and its README
row). :func:`build` makes an estimator from a mapping of settings: each constructor argument
named like a setting takes that setting's value, so a setting reaches every model that has
the argument.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass, field

from app.estimation.faul import DistanceFingerprintLocator, FaulLocator
from app.estimation.nlos import NLOS_CLASSIFIERS, ScreenedUwb
from app.estimation.trilateration import LinearLeastSquares, RangeLeastSquares, WeightedCentroid
from app.estimation.wifi import WifiLocator
from app.estimation.wifi_models import RpLocator

__all__ = ["ESTIMATORS", "METHODS", "NLOS_CLASSIFIERS", "EstimatorSpec", "MethodSpec", "build", "settings_of"]


@dataclass(frozen=True)
class EstimatorSpec:
    """An estimator class with the constructor arguments that make it one method."""

    cls: type
    fixed: Mapping = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return self.cls.kind

    @property
    def requires_survey(self) -> bool:
        return self.cls.requires_survey


ESTIMATORS: dict[str, EstimatorSpec] = {
    "uwb": EstimatorSpec(ScreenedUwb),
    "filtered_lss": EstimatorSpec(ScreenedUwb, {"rule_only": True}),
    "lss": EstimatorSpec(RangeLeastSquares),
    "llse": EstimatorSpec(LinearLeastSquares),
    "wce": EstimatorSpec(WeightedCentroid),
    "faul": EstimatorSpec(FaulLocator),
    "knn_distance": EstimatorSpec(DistanceFingerprintLocator, {"n_neighbors": 3}),
    "fpe": EstimatorSpec(DistanceFingerprintLocator, {"n_neighbors": 1}),
    "wifi": EstimatorSpec(WifiLocator),
    "wifi_dnn": EstimatorSpec(RpLocator, {"classifier": "dnn"}),
    "wifi_rp_knn": EstimatorSpec(RpLocator, {"classifier": "knn"}),
    "wifi_gauss": EstimatorSpec(RpLocator, {"classifier": "gauss"}),
}


@dataclass(frozen=True)
class MethodSpec:
    """What one method name selects (see the module doc)."""

    name: str
    description: str
    uwb: tuple[str, ...] = ()
    wifi: str | None = None
    combine: str | None = None
    tracking: bool = False

    @property
    def estimators(self) -> tuple[str, ...]:
        return (*self.uwb, *((self.wifi,) if self.wifi else ()))


def _plain(name: str, description: str) -> MethodSpec:
    kind = ESTIMATORS[name].kind
    return MethodSpec(name, description, uwb=(name,) if kind == "uwb" else (), wifi=name if kind == "wifi" else None)


METHODS: dict[str, MethodSpec] = {spec.name: spec for spec in (
    MethodSpec("auto", "the ladder: LOS UWB, FAUL virtual distances, NLOS-mitigated UWB fused with WiFi, WiFi "
                       "alone; through a Kalman tracker (range-only EKF for reports with too few ranges)",
               uwb=("faul", "uwb"), wifi="wifi", combine="fuse", tracking=True),
    MethodSpec("fused", "the ladder without the tracker", uwb=("faul", "uwb"), wifi="wifi", combine="fuse"),
    MethodSpec("selection", "seed 001: WiFi when the predicted reference point's accuracy > tau or < 3 LOS "
                            "ranges, else Filtered_LSS", uwb=("filtered_lss",), wifi="wifi_dnn", combine="select"),
    _plain("uwb", "LOS-screened UWB only: LOS-only trilateration when >= 3 LOS, else NLOS ranges bias-corrected "
                  "and down-weighted"),
    _plain("filtered_lss", "seed 001's Filtered_LSS: LOS-only trilateration when >= 3 LOS, else all ranges; LOS "
                           "by the rx - fp rule, or by seed 001's window SVMs with LOCUS_NLOS_CLASSIFIER=window_svm"),
    _plain("lss", "plain range least squares on every range, no screen (seed 001's LSS)"),
    _plain("llse", "linearised least squares only (seed 003)"),
    _plain("wce", "weighted centroid of the anchors, 1/d weights (seed 003, range-free)"),
    _plain("faul", "FAUL: zone by 3-NN on coarse positions, virtual distances, weighted LS w_p=3 w_s=1 (seed 000)"),
    _plain("knn_distance", "conventional kNN on labelled distance fingerprints, k=3 (seed 000's C-kNN)"),
    _plain("fpe", "nearest labelled distance fingerprint (seed 003's FPE)"),
    _plain("wifi", "WiFi weighted kNN only (k, metric and RSS representation chosen per site by "
                   "cross-validation unless LOCUS_WIFI_NEIGHBORS fixes k)"),
    _plain("wifi_dnn", "WiFi reference-point classification by an MLP 512-256-128-64 (seed 001's DNN)"),
    _plain("wifi_rp_knn", "WiFi reference-point classification by a weighted kNN vote"),
    _plain("wifi_gauss", "WiFi reference-point classification by per-AP Gaussians, maximum likelihood (seed 002)"),
)}


def settings_of(name: str) -> tuple[str, ...]:
    """The constructor arguments of estimator ``name`` that settings may give (those its
    registry entry does not fix)."""
    spec = ESTIMATORS[name]
    params = inspect.signature(spec.cls.__init__).parameters.values()
    return tuple(p.name for p in params if p.kind == p.KEYWORD_ONLY and p.name not in spec.fixed)


def build(name: str, settings: Mapping | None = None):
    """An unfitted estimator ``name`` with each of its free arguments taken from ``settings``
    where it names one (the others keep their defaults)."""
    if name not in ESTIMATORS:
        raise ValueError(f"Expected an estimator in {sorted(ESTIMATORS)}, got {name!r}")
    spec = ESTIMATORS[name]
    given = {k: settings[k] for k in settings_of(name) if settings and k in settings}
    return spec.cls(**given, **spec.fixed)
