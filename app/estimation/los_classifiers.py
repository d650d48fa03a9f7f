"""Learned LOS/NLOS identification of UWB ranges and NLOS range mitigation, on batches.

Three pieces (METHODS.md "LOS/NLOS handling"):

- ``WindowStatisticsSvm``: seed 001's classifier. Per anchor j one SVM labels a window of
  k consecutive ranges LOS/NLOS from its mean, variance, skewness and kurtosis (seed 001
  eq. 4); a LOS window contributes its mean range to Filtered_LSS. Kept for ranges without
  channel diagnostics; on real DW1000 data it is weak (about 68 % leave-links-out on
  Kolakowski et al. 2018, below the 75 % NLOS base rate).
- ``DiagnosticsClassifier``: a logistic regression on the DW1000 channel diagnostics
  (total and first-path power) and the measured range. The shipped parameters
  (``data/nlos_diagnostics.json``, written by ``python -m app.training.nlos``) carry their
  provenance and leave-links-out accuracy. Prediction is numpy only; no pickle.
- ``NlosBiasModel`` / ``nlos_bias_correction``: mitigation beyond the papers. NLOS ranges
  are long (seed 000); the expected excess over a LOS range is learned as a median (least absolute
  deviations) regression on the diagnostics of NLOS ranges, subtracted in proportion to P(NLOS), and
  each range gets an inverse-variance weight of the LOS/NLOS error mixture.

Everything takes arrays of any shape ((n,) ranges or (n_reports, n_anchors) with NaN where
not measured) and returns arrays of the same shape.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from importlib import resources
from typing import Any

import numpy as np

__all__ = [
    "DIAGNOSTIC_FEATURES",
    "DiagnosticsClassifier",
    "NlosBiasModel",
    "PARAMETERS_FORMAT",
    "WindowStatisticsSvm",
    "SVM_WINDOW",
    "NLOS_LABEL_EXCESS_M",
    "MIN_SVM_WINDOWS",
    "load_shipped_parameters",
    "survey_windows",
    "nlos_bias_correction",
]

SHIPPED_FILE = "nlos_diagnostics.json"
PARAMETERS_FORMAT = "locus.nlos-diagnostics/1"

#: Features a ``DiagnosticsClassifier`` or ``NlosBiasModel`` may use, by name.
DIAGNOSTIC_FEATURES = ("rx_power_dbm", "fp_power_dbm", "rx_minus_fp_db", "distance_m")


# --------------------------------------------------------------------------------------
# Shared helpers
# --------------------------------------------------------------------------------------


def load_shipped_parameters() -> dict[str, Any]:
    """The shipped ``app/estimation/data/nlos_diagnostics.json`` as a dict."""
    text = resources.files("app.estimation").joinpath("data", SHIPPED_FILE).read_text("utf-8")
    doc = json.loads(text)
    if doc.get("format") != PARAMETERS_FORMAT:
        raise ValueError(
            f"Expected {SHIPPED_FILE} in format {PARAMETERS_FORMAT!r}, got {doc.get('format')!r}"
        )
    return doc


def _as_float(x: Any, name: str) -> np.ndarray:
    return np.asarray(x, dtype=float)


def _same_shape(**arrays: np.ndarray) -> tuple[int, ...]:
    shapes = {k: np.shape(v) for k, v in arrays.items()}
    if len(set(shapes.values())) != 1:
        listed = ", ".join(f"{k} {s}" for k, s in shapes.items())
        raise ValueError(f"Expected arrays of one shape, got {listed}")
    return next(iter(shapes.values()))


def _check_features(features: Sequence[str], *, allowed: Sequence[str] = DIAGNOSTIC_FEATURES):
    features = tuple(str(f) for f in features)
    unknown = [f for f in features if f not in allowed]
    if unknown or len(set(features)) != len(features):
        raise ValueError(
            f"Expected distinct features from {allowed}, but features = {features}"
        )
    return features


def _feature_matrix(
    features: Sequence[str],
    rx_power_dbm: np.ndarray,
    fp_power_dbm: np.ndarray,
    distance_m: np.ndarray,
) -> np.ndarray:
    """(N, len(features)) from flat arrays; NaN propagates."""
    cols = {
        "rx_power_dbm": rx_power_dbm,
        "fp_power_dbm": fp_power_dbm,
        "rx_minus_fp_db": rx_power_dbm - fp_power_dbm,
        "distance_m": distance_m,
    }
    return np.column_stack([cols[f] for f in features]) if features else np.zeros(
        (rx_power_dbm.size, 0)
    )


def _sigmoid(z: np.ndarray) -> np.ndarray:
    out = np.empty_like(z)
    pos = z >= 0
    out[pos] = 1.0 / (1.0 + np.exp(-z[pos]))
    ez = np.exp(z[~pos])
    out[~pos] = ez / (1.0 + ez)
    return out


# --------------------------------------------------------------------------------------
# Seed 001: window statistics + one SVM per anchor
# --------------------------------------------------------------------------------------


#: Seed 001's windows: k ranges per window (METHODS.md: "statistics of 10 ranges"), and the
#: label of a surveyed window: NLOS when its mean exceeds the true distance by more than
#: this (twice seed 000's ~15 cm through-wall excess: a bias that hurts a fix). Fewer
#: labelled windows than ``MIN_SVM_WINDOWS`` train nothing.
SVM_WINDOW = 10
NLOS_LABEL_EXCESS_M = 0.3
MIN_SVM_WINDOWS = 20


def survey_windows(samples_m: list[np.ndarray], true_distance_m: np.ndarray, *, window: int = SVM_WINDOW,
                   excess_m: float = NLOS_LABEL_EXCESS_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labelled windows of surveyed links (seed 001's offline phase).

    samples_m : list of (k_i,) arrays, the successive ranges of one anchor-tag link at a
        known point; a link gives floor(k_i / window) consecutive windows, shorter ones none.
    true_distance_m : (links,) float, the anchor's distance from the known point.

    Returns (w, window) ranges, (w,) NLOS labels (window mean - true distance > excess_m)
    and (w,) the link of each window.
    """
    windows, labels, links = [], [], []
    for link, (samples, true_m) in enumerate(zip(samples_m, np.asarray(true_distance_m, dtype=float).tolist())):
        samples = np.asarray(samples, dtype=float)
        for start in range(0, samples.size - window + 1, window):
            chunk = samples[start:start + window]
            windows.append(chunk)
            labels.append(chunk.mean() - true_m > excess_m)
            links.append(link)
    if not windows:
        return np.zeros((0, window)), np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int64)
    return np.array(windows), np.array(labels), np.array(links, dtype=np.int64)


class WindowStatisticsSvm:
    """Seed 001's LOS/NLOS classifier: one SVM per anchor over windows of k ranges.

    Each window of k consecutive ranges of one anchor-tag link is described by its mean,
    variance, skewness and kurtosis (seed 001 eq. 4, population moments, kurtosis not
    excess); the features are standardised per model (an RBF SVM on raw metres and m^2
    would see only the mean). ``fit`` trains one SVM per anchor id whose windows hold
    both classes, plus a pooled SVM over all anchors that serves anchors never seen or
    seen with one class only.

    Parameters
    ----------
    window : int >= 3, k, the number of ranges per window.
    C : float > 0, SVM regularisation.
    kernel : scikit-learn SVC kernel ("rbf", "linear", ...).
    """

    def __init__(self, *, window: int = 10, C: float = 1.0, kernel: str = "rbf"):
        self.window = window
        self.C = C
        self.kernel = kernel

    # -- features ---------------------------------------------------------------------

    @staticmethod
    def features(windows_m: np.ndarray) -> np.ndarray:
        """Seed 001 eq. 4 statistics of each window, ignoring NaN entries.

        Parameters
        ----------
        windows_m : (n, k) float, ranges in metres, NaN where not measured.

        Returns
        -------
        (n, 4) float: mean (m), variance (m^2), skewness, kurtosis
        ``E[(X-mu)^4] / E[(X-mu)^2]^2``. A constant window has skewness 0 and kurtosis 1
        (the limit of a two-valued window; its variance 0 already tells it apart). Rows
        with fewer than 2 finite ranges are NaN.
        """
        w = np.asarray(windows_m, dtype=float)
        if w.ndim != 2 or w.shape[1] < 1:
            raise ValueError(f"Expected windows_m of shape (n, k), got {w.shape}")
        finite = np.isfinite(w)
        count = finite.sum(axis=1)
        safe = np.where(finite, w, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = safe.sum(axis=1) / count
            dev = np.where(finite, w - mean[:, None], 0.0)
            m2 = (dev**2).sum(axis=1) / count
            m3 = (dev**3).sum(axis=1) / count
            m4 = (dev**4).sum(axis=1) / count
            # DW1000 ranges are quantised, so float noise below this is "constant".
            flat = m2 <= (1e-12 * np.maximum(mean**2, 1.0))
            skew = np.where(flat, 0.0, m3 / m2**1.5)
            kurt = np.where(flat, 1.0, m4 / m2**2)
        out = np.column_stack([mean, m2, skew, kurt])
        out[count < 2] = np.nan
        return out

    def window_range_m(
        self, windows_m: np.ndarray, anchor_ids: np.ndarray | None = None
    ) -> np.ndarray:
        """The range a window contributes (seed 001): its mean, NaN-aware.

        Without ``anchor_ids`` every window's mean range; with ``anchor_ids`` (the
        Filtered_LSS input) NaN where the window is classified NLOS.

        Returns
        -------
        (n,) float, metres.
        """
        mean = self.features(windows_m)[:, 0]
        if anchor_ids is None:
            return mean
        return np.where(self.predict(windows_m, anchor_ids), np.nan, mean)

    # -- fit / predict -------------------------------------------------------------------

    def _new_model(self):
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler
        from sklearn.svm import SVC

        return make_pipeline(StandardScaler(), SVC(C=self.C, kernel=self.kernel))

    def _check_settings(self) -> None:
        if int(self.window) != self.window or self.window < 3:
            raise ValueError(f"Expected an integer window >= 3, got window = {self.window}")
        if not (float(self.C) > 0):
            raise ValueError(f"Expected C > 0, got C = {self.C}")

    def _check_windows(self, windows_m, anchor_ids, labels=None):
        w = np.asarray(windows_m, dtype=float)
        if w.ndim != 2 or w.shape[1] != self.window:
            raise ValueError(
                f"Expected windows_m of shape (n, {self.window}) (window = {self.window}), "
                f"got {w.shape}"
            )
        a = np.asarray(anchor_ids)
        if a.shape != (w.shape[0],):
            raise ValueError(f"Expected anchor_ids of shape ({w.shape[0]},), got {a.shape}")
        if labels is not None:
            y = np.asarray(labels)
            if y.shape != (w.shape[0],):
                raise ValueError(
                    f"Expected labels_nlos of shape ({w.shape[0]},), got {y.shape}"
                )
            return w, a, y.astype(bool)
        return w, a

    def fit(self, windows_m, labels_nlos, anchor_ids) -> WindowStatisticsSvm:
        """Train one SVM per anchor id (both classes needed) and a pooled fallback.

        Parameters
        ----------
        windows_m : (n, k) float, metres; windows with < 2 finite ranges are ignored.
        labels_nlos : (n,) bool, True = NLOS.
        anchor_ids : (n,) anchor identifiers (any hashable dtype numpy can compare).
        """
        self._check_settings()
        w, a, y = self._check_windows(windows_m, anchor_ids, labels_nlos)
        x = self.features(w)
        ok = np.isfinite(x).all(axis=1)
        x, a, y = x[ok], a[ok], y[ok]
        if x.shape[0] == 0:
            raise ValueError("Expected at least one window with 2 or more finite ranges")
        self.classes_seen_ = {}
        self.models_ = {}
        for anchor in np.unique(a):
            rows = a == anchor
            self.classes_seen_[anchor.item()] = sorted({bool(v) for v in y[rows]})
            if len(np.unique(y[rows])) == 2:
                self.models_[anchor.item()] = self._new_model().fit(x[rows], y[rows])
        if len(np.unique(y)) == 2:
            self.pooled_ = self._new_model().fit(x, y)
            self.pooled_constant_ = None
        else:
            self.pooled_ = None
            self.pooled_constant_ = bool(y[0])
        return self

    def predict(self, windows_m, anchor_ids) -> np.ndarray:
        """(n,) bool, True = NLOS; False where a window has < 2 finite ranges."""
        if not hasattr(self, "models_"):
            raise ValueError("WindowStatisticsSvm is not fitted; call fit first")
        w, a = self._check_windows(windows_m, anchor_ids)
        x = self.features(w)
        ok = np.isfinite(x).all(axis=1)
        out = np.zeros(w.shape[0], dtype=bool)
        own = np.array([ai.item() in self.models_ for ai in a], dtype=bool) & ok
        for anchor in np.unique(a[own]):
            rows = own & (a == anchor)
            out[rows] = self.models_[anchor.item()].predict(x[rows])
        rest = ok & ~own
        if rest.any():
            if self.pooled_ is not None:
                out[rest] = self.pooled_.predict(x[rest])
            else:
                out[rest] = self.pooled_constant_
        return out


# --------------------------------------------------------------------------------------
# Channel diagnostics: logistic regression, JSON parameters
# --------------------------------------------------------------------------------------


class DiagnosticsClassifier:
    """P(NLOS) of a range from its DW1000 diagnostics and length: a logistic regression.

    ``z = b + sum_i w_i (x_i - mean_i) / scale_i``, ``P(NLOS) = 1 / (1 + exp(-z))`` over
    ``features``. The default features (rx power, first-path power, measured range) span
    the rule's ``rx - fp`` difference linearly, so the classifier contains the rule's
    feature; adding the range lets the power be judged against the distance it travelled.

    With ``class_weight="balanced"`` (the shipped choice, it scored best leaving links out)
    the probabilities are those of equal LOS/NLOS priors, i.e. not tied to the 75 % NLOS
    rate of the training flat; ``predict`` thresholds them at ``threshold``.

    Parameters
    ----------
    model : "logistic" (the only model; it beat an RBF SVM on the same features in the
        leave-links-out comparison printed by ``python -m app.training.nlos``).
    features : names from ``DIAGNOSTIC_FEATURES``.
    C : float > 0, inverse L2 strength on the standardised features.
    class_weight : None or "balanced".
    threshold : P(NLOS) at or above which ``predict`` says NLOS.
    """

    def __init__(
        self,
        *,
        model: str = "logistic",
        features: Sequence[str] = ("rx_power_dbm", "fp_power_dbm", "distance_m"),
        C: float = 1.0,
        class_weight: str | None = "balanced",
        threshold: float = 0.5,
    ):
        self.model = model
        self.features = tuple(features)
        self.C = C
        self.class_weight = class_weight
        self.threshold = threshold
        self.provenance: dict[str, Any] = {}

    def _check_settings(self) -> None:
        if self.model != "logistic":
            raise ValueError(f"Expected model = 'logistic', got model = {self.model!r}")
        _check_features(self.features)
        if not self.features:
            raise ValueError("Expected at least one feature")
        if not (float(self.C) > 0):
            raise ValueError(f"Expected C > 0, got C = {self.C}")
        if self.class_weight not in (None, "balanced"):
            raise ValueError(
                f"Expected class_weight None or 'balanced', got {self.class_weight!r}"
            )
        if not (0.0 < float(self.threshold) < 1.0):
            raise ValueError(f"Expected 0 < threshold < 1, got threshold = {self.threshold}")

    def _inputs(self, rx_power_dbm, fp_power_dbm, distance_m):
        rx = _as_float(rx_power_dbm, "rx_power_dbm")
        fp = _as_float(fp_power_dbm, "fp_power_dbm")
        d = _as_float(distance_m, "distance_m")
        shape = _same_shape(rx_power_dbm=rx, fp_power_dbm=fp, distance_m=d)
        x = _feature_matrix(self.features, rx.ravel(), fp.ravel(), d.ravel())
        return x, shape

    def fit(self, rx_power_dbm, fp_power_dbm, distance_m, labels_nlos) -> DiagnosticsClassifier:
        """Fit on ranges with complete diagnostics (rows with NaN are left out).

        Parameters
        ----------
        rx_power_dbm, fp_power_dbm : (n,) float, dBm.
        distance_m : (n,) float, measured range, metres.
        labels_nlos : (n,) bool, True = NLOS (both classes required).
        """
        from sklearn.linear_model import LogisticRegression

        self._check_settings()
        x, shape = self._inputs(rx_power_dbm, fp_power_dbm, distance_m)
        y = np.asarray(labels_nlos).astype(bool).ravel()
        if y.shape[0] != x.shape[0]:
            raise ValueError(f"Expected labels_nlos of shape {shape}, got {np.shape(labels_nlos)}")
        ok = np.isfinite(x).all(axis=1)
        x, y = x[ok], y[ok]
        if len(np.unique(y)) != 2:
            raise ValueError(
                f"Expected both LOS and NLOS ranges with diagnostics, got {int(y.sum())} "
                f"NLOS of {y.size}"
            )
        mean = x.mean(axis=0)
        scale = x.std(axis=0)
        scale[scale == 0] = 1.0
        lr = LogisticRegression(C=float(self.C), class_weight=self.class_weight, max_iter=1000)
        lr.fit((x - mean) / scale, y)
        self.mean_ = mean
        self.scale_ = scale
        self.coef_ = lr.coef_[0].astype(float)
        self.intercept_ = float(lr.intercept_[0])
        self.n_train_ = int(y.size)
        return self

    def decision_function(self, rx_power_dbm, fp_power_dbm, distance_m) -> np.ndarray:
        """Log-odds of NLOS, same shape as the inputs, NaN where diagnostics are missing."""
        if not hasattr(self, "coef_"):
            raise ValueError("DiagnosticsClassifier is not fitted; call fit or from_dict")
        x, shape = self._inputs(rx_power_dbm, fp_power_dbm, distance_m)
        z = ((x - self.mean_) / self.scale_) @ self.coef_ + self.intercept_
        return z.reshape(shape)

    def predict_proba(self, rx_power_dbm, fp_power_dbm, distance_m) -> np.ndarray:
        """P(NLOS), same shape as the inputs ((n,) or (n, m)), NaN where any input is NaN."""
        z = self.decision_function(rx_power_dbm, fp_power_dbm, distance_m)
        p = np.full(z.shape, np.nan)
        ok = np.isfinite(z)
        p[ok] = _sigmoid(z[ok])
        return p

    def predict(self, rx_power_dbm, fp_power_dbm, distance_m) -> np.ndarray:
        """NLOS decisions, same shape as the inputs; False where diagnostics are missing
        (like ``nlos_from_power``; ``np.isfinite(predict_proba(...))`` is the mask of
        ranges that were judged)."""
        p = self.predict_proba(rx_power_dbm, fp_power_dbm, distance_m)
        with np.errstate(invalid="ignore"):
            return np.isfinite(p) & (p >= float(self.threshold))

    # -- serialisation -------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable settings and learned parameters (plus ``provenance``)."""
        if not hasattr(self, "coef_"):
            raise ValueError("DiagnosticsClassifier is not fitted; nothing to serialise")
        return {
            "model": self.model,
            "features": list(self.features),
            "C": float(self.C),
            "class_weight": self.class_weight,
            "threshold": float(self.threshold),
            "standardise_mean": [float(v) for v in self.mean_],
            "standardise_scale": [float(v) for v in self.scale_],
            "coef": [float(v) for v in self.coef_],
            "intercept": float(self.intercept_),
            "n_train": int(self.n_train_),
            "provenance": dict(self.provenance),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DiagnosticsClassifier:
        try:
            obj = cls(
                model=d["model"],
                features=d["features"],
                C=d["C"],
                class_weight=d["class_weight"],
                threshold=d["threshold"],
            )
            obj._check_settings()
            k = len(obj.features)
            mean = np.asarray(d["standardise_mean"], dtype=float)
            scale = np.asarray(d["standardise_scale"], dtype=float)
            coef = np.asarray(d["coef"], dtype=float)
            if not (mean.shape == scale.shape == coef.shape == (k,)):
                raise ValueError(
                    f"Expected {k} means, scales and coefficients for features "
                    f"{obj.features}, got {mean.shape}, {scale.shape}, {coef.shape}"
                )
            if not (np.isfinite([*mean, *scale, *coef]).all() and (scale > 0).all()):
                raise ValueError("Expected finite parameters and positive scales")
            obj.mean_, obj.scale_, obj.coef_ = mean, scale, coef
            obj.intercept_ = float(d["intercept"])
            obj.n_train_ = int(d.get("n_train", 0))
            obj.provenance = dict(d.get("provenance", {}))
        except KeyError as exc:
            raise ValueError(f"DiagnosticsClassifier parameters lack {exc}") from exc
        return obj

    @classmethod
    def default(cls) -> DiagnosticsClassifier:
        """The shipped classifier (``app/estimation/data/nlos_diagnostics.json``)."""
        return cls.from_dict(load_shipped_parameters()["classifier"])


# --------------------------------------------------------------------------------------
# NLOS mitigation: expected excess range and mixture weights
# --------------------------------------------------------------------------------------


class NlosBiasModel:
    """Expected NLOS excess range from the diagnostics, and the error spreads for weights.

    Range error ``e = d_measured - d_true``. LOS ranges have ``e ~ los_offset_m`` (an
    antenna-delay calibration matter of the hardware, applied only on request) with spread
    ``los_sigma_m``. NLOS ranges have ``e = los_offset_m + excess(x)``: the excess is a
    median (L1) regression on standardised ``features`` of the NLOS ranges' ``e -
    los_offset_m``, clipped to ``[0, max_excess_m]`` (NLOS only lengthens a range; the cap
    stops extrapolation), with residual spread ``nlos_sigma_m``. Ranges without the
    features get ``constant_excess_m``, the median NLOS excess.

    Parameters
    ----------
    features : names from ``DIAGNOSTIC_FEATURES``; () fits the constant only.
    """

    def __init__(self, *, features: Sequence[str] = ("rx_power_dbm",)):
        self.features = tuple(features)

    def fit(
        self, rx_power_dbm, fp_power_dbm, distance_m, bias_m, labels_nlos
    ) -> NlosBiasModel:
        """Learn from labelled ranges.

        Parameters
        ----------
        rx_power_dbm, fp_power_dbm, distance_m : (n,) float, diagnostics and measured range.
        bias_m : (n,) float, measured - true range, metres.
        labels_nlos : (n,) bool, True = NLOS (both classes required).
        """
        _check_features(self.features)
        rx, fp, d, b = (np.asarray(v, dtype=float).ravel() for v in (
            rx_power_dbm, fp_power_dbm, distance_m, bias_m))
        y = np.asarray(labels_nlos).astype(bool).ravel()
        _same_shape(rx_power_dbm=rx, fp_power_dbm=fp, distance_m=d, bias_m=b, labels_nlos=y)
        x = _feature_matrix(self.features, rx, fp, d)
        ok = np.isfinite(x).all(axis=1) & np.isfinite(b)
        los, nlos = ok & ~y, ok & y
        if not (los.any() and nlos.sum() >= 2):
            raise ValueError(
                f"Expected LOS and >= 2 NLOS ranges with finite data, got {int(los.sum())} "
                f"LOS and {int(nlos.sum())} NLOS"
            )
        self.los_offset_m_ = float(np.median(b[los]))
        self.los_sigma_m_ = float(np.sqrt(np.mean((b[los] - self.los_offset_m_) ** 2)))
        excess = b[nlos] - self.los_offset_m_
        self.constant_excess_m_ = float(max(np.median(excess), 0.0))
        self.max_excess_m_ = float(max(np.quantile(excess, 0.99), 0.0))
        xn = x[nlos]
        self.mean_ = xn.mean(axis=0)
        self.scale_ = xn.std(axis=0)
        self.scale_[self.scale_ == 0] = 1.0
        if self.features:
            beta = _median_regression((xn - self.mean_) / self.scale_, excess)
            self.intercept_, self.coef_ = float(beta[0]), beta[1:]
        else:
            self.coef_ = np.zeros(0)
            self.intercept_ = self.constant_excess_m_
        fitted = self.excess_m(rx[nlos], fp[nlos], d[nlos])
        self.nlos_sigma_m_ = float(np.sqrt(np.mean((excess - fitted) ** 2)))
        return self

    def excess_m(self, rx_power_dbm, fp_power_dbm, distance_m) -> np.ndarray:
        """Expected NLOS excess range (m), same shape as the inputs; the constant where
        a feature is NaN."""
        if not hasattr(self, "coef_"):
            raise ValueError("NlosBiasModel is not fitted; call fit or from_dict")
        rx, fp, d = (np.asarray(v, dtype=float) for v in (rx_power_dbm, fp_power_dbm, distance_m))
        shape = _same_shape(rx_power_dbm=rx, fp_power_dbm=fp, distance_m=d)
        x = _feature_matrix(self.features, rx.ravel(), fp.ravel(), d.ravel())
        z = ((x - self.mean_) / self.scale_) @ self.coef_ + self.intercept_
        z = np.where(np.isfinite(z), z, self.constant_excess_m_)
        return np.clip(z, 0.0, self.max_excess_m_).reshape(shape)

    def to_dict(self) -> dict[str, Any]:
        if not hasattr(self, "coef_"):
            raise ValueError("NlosBiasModel is not fitted; nothing to serialise")
        return {
            "model": "median_regression",
            "features": list(self.features),
            "standardise_mean": [float(v) for v in self.mean_],
            "standardise_scale": [float(v) for v in self.scale_],
            "coef": [float(v) for v in self.coef_],
            "intercept_m": float(self.intercept_),
            "constant_excess_m": self.constant_excess_m_,
            "max_excess_m": self.max_excess_m_,
            "los_offset_m": self.los_offset_m_,
            "los_sigma_m": self.los_sigma_m_,
            "nlos_sigma_m": self.nlos_sigma_m_,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> NlosBiasModel:
        try:
            obj = cls(features=d["features"])
            _check_features(obj.features)
            k = len(obj.features)
            obj.mean_ = np.asarray(d["standardise_mean"], dtype=float)
            obj.scale_ = np.asarray(d["standardise_scale"], dtype=float)
            obj.coef_ = np.asarray(d["coef"], dtype=float)
            if not (obj.mean_.shape == obj.scale_.shape == obj.coef_.shape == (k,)):
                raise ValueError(f"Expected {k} means, scales and coefficients")
            obj.intercept_ = float(d["intercept_m"])
            for key in ("constant_excess_m", "max_excess_m", "los_offset_m",
                        "los_sigma_m", "nlos_sigma_m"):
                setattr(obj, key + "_", float(d[key]))
        except KeyError as exc:
            raise ValueError(f"NlosBiasModel parameters lack {exc}") from exc
        if not (obj.los_sigma_m_ > 0 and obj.nlos_sigma_m_ > 0):
            raise ValueError("Expected positive los_sigma_m and nlos_sigma_m")
        return obj

    @classmethod
    def default(cls) -> NlosBiasModel:
        """The shipped model (``bias_correction`` of ``nlos_diagnostics.json``)."""
        return cls.from_dict(load_shipped_parameters()["bias_correction"])


def _median_regression(x: np.ndarray, y: np.ndarray, *, iterations: int = 500) -> np.ndarray:
    """[intercept, coef...] minimising sum |y - b - x w| (least absolute deviations).

    Iteratively reweighted least squares with weights 1 / max(|residual|, 1e-6); matches
    scikit-learn's ``QuantileRegressor(quantile=0.5, alpha=0)`` LP solution to ~1e-6 on
    the Kolakowski ranges at a hundredth of its cost.
    """
    a = np.column_stack([np.ones(y.size), x])
    beta = np.linalg.lstsq(a, y, rcond=None)[0]
    for _ in range(iterations):
        w = 1.0 / np.maximum(np.abs(y - a @ beta), 1e-6)
        new = np.linalg.solve(a.T @ (a * w[:, None]), a.T @ (w * y))
        done = np.max(np.abs(new - beta)) < 1e-10
        beta = new
        if done:
            break
    return beta


def nlos_bias_correction(
    distance_m,
    p_nlos,
    *,
    rx_power_dbm=None,
    fp_power_dbm=None,
    model: NlosBiasModel | None = None,
    subtract_los_offset: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """NLOS-mitigated ranges and their weights (beyond seeds 000/001).

    ``corrected = d - p * excess(x)`` (minus ``los_offset_m`` too when
    ``subtract_los_offset``), the expected range error of the LOS/NLOS mixture removed.
    ``weight = los_sigma^2 / Var``, ``Var = (1-p) los_sigma^2 + p nlos_sigma^2 +
    p (1-p) excess^2`` (the corrected range's error variance under the mixture), so a sure
    LOS range weighs 1 and a sure NLOS one ``los_sigma^2 / nlos_sigma^2``.

    Parameters
    ----------
    distance_m : (n,) or (n, m) float, measured ranges, NaN where not measured.
    p_nlos : same shape (or broadcastable), P(NLOS), e.g. from
        ``DiagnosticsClassifier.predict_proba`` or 0/1 from ``WindowStatisticsSvm``. NaN
        means unknown: the range is returned unchanged with weight 1.
    rx_power_dbm, fp_power_dbm : same shape or None; where missing the model's constant
        excess is used.
    model : NlosBiasModel, default the shipped one.
    subtract_los_offset : also remove the LOS offset of the training hardware (an
        antenna-delay calibration error of that data set; leave False on calibrated
        anchors).

    Returns
    -------
    corrected_m : float array, shape of ``distance_m``; NaN where ``distance_m`` is NaN.
    weights : float array in (0, 1], same shape; 0 where ``distance_m`` is NaN.
    """
    m = NlosBiasModel.default() if model is None else model
    d = np.asarray(distance_m, dtype=float)
    p = np.broadcast_to(np.asarray(p_nlos, dtype=float), d.shape)
    with np.errstate(invalid="ignore"):
        if np.any((p < 0) | (p > 1)):
            raise ValueError("Expected p_nlos in [0, 1] (or NaN for unknown)")
    nan = np.full(d.shape, np.nan)
    rx = nan if rx_power_dbm is None else np.broadcast_to(np.asarray(rx_power_dbm, float), d.shape)
    fp = nan if fp_power_dbm is None else np.broadcast_to(np.asarray(fp_power_dbm, float), d.shape)
    excess = m.excess_m(rx, fp, d)
    known = np.isfinite(p)
    pk = np.where(known, p, 0.0)
    offset = m.los_offset_m_ if subtract_los_offset else 0.0
    corrected = d - np.where(known, pk * excess + offset, 0.0)
    s_los2, s_nlos2 = m.los_sigma_m_**2, m.nlos_sigma_m_**2
    var = (1 - pk) * s_los2 + pk * s_nlos2 + pk * (1 - pk) * excess**2
    weights = np.where(known, s_los2 / var, 1.0)
    weights = np.where(np.isfinite(d), np.minimum(weights, 1.0), 0.0)
    return corrected, weights
