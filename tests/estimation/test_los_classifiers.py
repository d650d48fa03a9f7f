"""LOS/NLOS classifiers and NLOS bias correction (app/estimation/los_classifiers.py).

Real-data tests read Kolakowski et al. 2018 from ``../shared/datasets`` (or
``LOCUS_DATASETS_DIR``) and skip where it is absent. The leave-links-out recipe here is
written independently of ``app.training.nlos`` (LeaveOneGroupOut from scikit-learn).
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.estimation.los_classifiers import (
    DiagnosticsClassifier,
    NlosBiasModel,
    WindowStatisticsSvm,
    load_shipped_parameters,
    nlos_bias_correction,
)

ROOT = Path(__file__).resolve().parents[2]
RANGES = Path("uwb-kolakowski-2018") / "ranges.csv"


def datasets_dir() -> Path:
    env = os.environ.get("LOCUS_DATASETS_DIR")
    return Path(env) if env else ROOT.parent / "shared" / "datasets"


@pytest.fixture(scope="module")
def ranges_csv() -> Path:
    path = datasets_dir() / RANGES
    if not path.is_file():
        pytest.skip(f"real data set not found: {path} (set LOCUS_DATASETS_DIR)")
    return path


@pytest.fixture(scope="module")
def kolakowski(ranges_csv):
    from app.datasets.kolakowski import load_ranges

    return load_ranges(ranges_csv)


def leave_links_out(link_id):
    from sklearn.model_selection import LeaveOneGroupOut

    x = np.zeros((link_id.size, 1))
    return list(LeaveOneGroupOut().split(x, groups=link_id))


def synthetic_windows(n_per_class: int, *, k: int = 10, seed: int = 0, anchors=("A1", "A2")):
    """LOS windows N(d, 3 cm); NLOS windows d + 3 cm noise + Exp(0.3 m) bias per range."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(1.0, 8.0, (2 * n_per_class, 1))
    noise = rng.normal(0.0, 0.03, (2 * n_per_class, k))
    nlos = np.r_[np.zeros(n_per_class, bool), np.ones(n_per_class, bool)]
    bias = np.where(nlos[:, None], rng.exponential(0.3, (2 * n_per_class, k)), 0.0)
    anchor = rng.choice(np.array(anchors), 2 * n_per_class)
    return d + noise + bias, nlos, anchor


# --------------------------------------------------------------------------------------
# WindowStatisticsSvm
# --------------------------------------------------------------------------------------


def test_window_features_are_eq4_moments():
    from scipy import stats

    w = np.random.default_rng(1).gamma(2.0, 1.0, (50, 10))
    f = WindowStatisticsSvm.features(w)
    np.testing.assert_allclose(f[:, 0], w.mean(axis=1))
    np.testing.assert_allclose(f[:, 1], w.var(axis=1))
    np.testing.assert_allclose(f[:, 2], stats.skew(w, axis=1, bias=True))
    np.testing.assert_allclose(f[:, 3], stats.kurtosis(w, axis=1, fisher=False, bias=True))


def test_window_features_nan_and_constant_windows():
    w = np.array([[2.0] * 10, [1.0, np.nan] + [3.0] * 8, [np.nan] * 9 + [1.0]])
    f = WindowStatisticsSvm.features(w)
    np.testing.assert_allclose(f[0], [2.0, 0.0, 0.0, 1.0])
    assert f[1, 0] == pytest.approx((1.0 + 24.0) / 9)
    assert np.isnan(f[2]).all()


def test_window_svm_learns_synthetic_los_nlos():
    w, y, a = synthetic_windows(300, seed=0)
    model = WindowStatisticsSvm(window=10).fit(w, y, a)
    assert set(model.models_) == {"A1", "A2"}
    wt, yt, at = synthetic_windows(300, seed=1)
    acc = (model.predict(wt, at) == yt).mean()
    assert acc >= 0.9, acc
    # An anchor never seen in training uses the pooled model, as well as the others.
    acc_new = (model.predict(wt, np.full(yt.size, "A9")) == yt).mean()
    assert acc_new >= 0.9, acc_new


def test_window_range_is_mean_and_nan_for_nlos():
    w, y, a = synthetic_windows(200, seed=2)
    model = WindowStatisticsSvm().fit(w, y, a)
    np.testing.assert_allclose(model.window_range_m(w), w.mean(axis=1))
    filtered = model.window_range_m(w, a)
    is_nlos = model.predict(w, a)
    assert np.isnan(filtered[is_nlos]).all()
    np.testing.assert_allclose(filtered[~is_nlos], w.mean(axis=1)[~is_nlos])


def test_window_svm_single_class_anchor_falls_back_to_pooled():
    w, y, a = synthetic_windows(200, seed=3)
    a = np.where(y, "A1", a)  # A2 has LOS windows only
    a[~y] = np.where(np.arange((~y).sum()) % 2 == 0, "A1", "A2")
    model = WindowStatisticsSvm().fit(w, y, a)
    assert "A2" not in model.models_ and "A1" in model.models_
    wt, yt, _ = synthetic_windows(200, seed=4)
    assert (model.predict(wt, np.full(yt.size, "A2")) == yt).mean() >= 0.9


def test_window_svm_rejects_bad_shapes():
    w, y, a = synthetic_windows(20)
    with pytest.raises(ValueError, match=r"\(n, 5\)"):
        WindowStatisticsSvm(window=5).fit(w, y, a)
    with pytest.raises(ValueError, match="anchor_ids"):
        WindowStatisticsSvm().fit(w, y, a[:-1])
    with pytest.raises(ValueError, match="not fitted"):
        WindowStatisticsSvm().predict(w, a)


def test_window_svm_on_real_data_reports_accuracy(kolakowski, capsys):
    from app.training.nlos import link_windows

    win = link_windows(kolakowski, 10)
    pred = np.zeros(win["nlos"].size, bool)
    for train, test in leave_links_out(win["link_id"]):
        m = WindowStatisticsSvm(window=10).fit(
            win["windows_m"][train], win["nlos"][train], win["anchor_id"][train]
        )
        pred[test] = m.predict(win["windows_m"][test], win["anchor_id"][test])
    acc = float((pred == win["nlos"]).mean())
    base = float(win["nlos"].mean())
    with capsys.disabled():
        print(f"\nseed-001 window SVM k=10 leave-links-out: {acc:.3f} (NLOS base rate {base:.3f})")
    # METHODS.md reports 68 %, below the 75 % NLOS base rate; measured here 72 %. The margin
    # catches a broken feature or a lost per-anchor model, not a claim that it beats the base.
    assert acc >= 0.65


# --------------------------------------------------------------------------------------
# DiagnosticsClassifier
# --------------------------------------------------------------------------------------


def synthetic_diagnostics(n: int, *, seed: int = 0):
    rng = np.random.default_rng(seed)
    nlos = rng.random(n) < 0.5
    d = rng.uniform(1.0, 7.0, n)
    rx = -75.0 - 10.0 * np.log10(d) - 6.0 * nlos + rng.normal(0, 1.0, n)
    fp = rx - np.where(nlos, rng.uniform(6, 15, n), rng.uniform(1, 4, n))
    return rx, fp, d, nlos


def test_diagnostics_classifier_learns_and_round_trips():
    rx, fp, d, y = synthetic_diagnostics(2000)
    clf = DiagnosticsClassifier().fit(rx, fp, d, y)
    rx2, fp2, d2, y2 = synthetic_diagnostics(1000, seed=1)
    assert (clf.predict(rx2, fp2, d2) == y2).mean() > 0.95
    back = DiagnosticsClassifier.from_dict(json.loads(json.dumps(clf.to_dict())))
    np.testing.assert_array_equal(back.predict_proba(rx2, fp2, d2), clf.predict_proba(rx2, fp2, d2))


def test_diagnostics_nan_gives_nan_proba_and_false_and_keeps_shape():
    clf = DiagnosticsClassifier.default()
    rx = np.array([[-80.0, np.nan, -85.0], [-90.0, -79.0, -95.0]])
    fp = np.array([[-95.0, -90.0, np.nan], [-105.0, -81.0, -110.0]])
    d = np.array([[3.0, 3.0, 3.0], [np.nan, 2.0, 4.0]])
    p = clf.predict_proba(rx, fp, d)
    assert p.shape == (2, 3)
    missing = np.array([[False, True, True], [True, False, False]])
    assert np.isnan(p[missing]).all() and np.isfinite(p[~missing]).all()
    pred = clf.predict(rx, fp, d)
    assert pred.dtype == bool and not pred[missing].any()
    # 15 dB below the total power is a blocked direct path; 2 dB is a clear one.
    assert pred[0, 0] and not pred[1, 1]


def test_diagnostics_classifier_rejects_bad_input():
    with pytest.raises(ValueError, match="one shape"):
        DiagnosticsClassifier.default().predict_proba(np.zeros(3), np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="model"):
        DiagnosticsClassifier(model="forest").fit(*synthetic_diagnostics(50))
    with pytest.raises(ValueError, match="features"):
        DiagnosticsClassifier(features=("snr",)).fit(*synthetic_diagnostics(50))
    with pytest.raises(ValueError, match="lack"):
        DiagnosticsClassifier.from_dict({"model": "logistic"})


def test_shipped_file_provenance_matches_data(ranges_csv, kolakowski):
    doc = load_shipped_parameters()
    assert doc["dataset"]["name"] == "uwb-kolakowski-2018"
    assert doc["dataset"]["sha256"] == hashlib.sha256(ranges_csv.read_bytes()).hexdigest()
    assert doc["dataset"]["rows"] == kolakowski["link_id"].size
    for key in ("command", "trained_at", "sklearn_version", "cv_recipe"):
        assert doc[key]
    assert doc["classifier"]["provenance"]["sha256"] == doc["dataset"]["sha256"]


def test_shipped_classifier_scores_at_least_080_leaving_links_out(kolakowski):
    r = kolakowski
    shipped = DiagnosticsClassifier.default()
    settings = {k: v for k, v in shipped.to_dict().items()
                if k in ("model", "features", "C", "class_weight", "threshold")}
    rx, fp, d, y = r["rx_power_dbm"], r["fp_power_dbm"], r["distance_m"], r["nlos"]
    pred = np.zeros(y.size, bool)
    for train, test in leave_links_out(r["link_id"]):
        m = DiagnosticsClassifier(**settings).fit(rx[train], fp[train], d[train], y[train])
        pred[test] = m.predict(rx[test], fp[test], d[test])
    acc = float((pred == y).mean())
    rule = float(((rx - fp > 4.0) == y).mean())
    assert acc >= 0.80, acc
    assert acc > rule, (acc, rule)
    recorded = load_shipped_parameters()["leave_links_out"]["classifier"]["accuracy"]
    assert abs(recorded - acc) <= 0.02, (recorded, acc)
    # The shipped parameters are the full-data fit of the same recipe.
    full = DiagnosticsClassifier(**settings).fit(rx, fp, d, y)
    np.testing.assert_allclose(
        full.predict_proba(rx, fp, d), shipped.predict_proba(rx, fp, d), atol=1e-6
    )


# --------------------------------------------------------------------------------------
# NLOS bias correction
# --------------------------------------------------------------------------------------


def test_bias_correction_shapes_nan_and_weights():
    model = NlosBiasModel.default()
    d = np.array([[3.0, np.nan, 5.0, 4.0]])
    p = np.array([[0.0, 0.5, 1.0, np.nan]])
    rx = np.array([[-80.0, -80.0, -95.0, -80.0]])
    corrected, w = nlos_bias_correction(d, p, rx_power_dbm=rx, fp_power_dbm=rx - 10, model=model)
    assert corrected.shape == w.shape == (1, 4)
    assert corrected[0, 0] == 3.0 and w[0, 0] == 1.0  # sure LOS: unchanged
    assert np.isnan(corrected[0, 1]) and w[0, 1] == 0.0  # not measured
    excess = model.excess_m(rx, rx - 10, d)[0, 2]
    assert excess > model.constant_excess_m_  # weak total power: longer excess
    assert corrected[0, 2] == pytest.approx(5.0 - excess)
    assert w[0, 2] == pytest.approx(min(1.0, model.los_sigma_m_**2 / model.nlos_sigma_m_**2))
    assert corrected[0, 3] == 4.0 and w[0, 3] == 1.0  # unknown P(NLOS): untouched
    # Without diagnostics the constant excess applies; weights fall as P(NLOS) rises.
    c, w2 = nlos_bias_correction(np.full(3, 4.0), np.array([0.0, 0.5, 1.0]), model=model)
    np.testing.assert_allclose(c, 4.0 - np.array([0.0, 0.5, 1.0]) * model.constant_excess_m_)
    assert w2[0] > w2[1] > w2[2] > 0
    with pytest.raises(ValueError, match="p_nlos"):
        nlos_bias_correction(np.ones(2), np.array([0.5, 1.5]), model=model)


def test_bias_model_round_trip():
    model = NlosBiasModel.default()
    back = NlosBiasModel.from_dict(json.loads(json.dumps(model.to_dict())))
    rx = np.linspace(-100, -75, 11)
    np.testing.assert_array_equal(back.excess_m(rx, rx - 8, np.full(11, 3.0)),
                                  model.excess_m(rx, rx - 8, np.full(11, 3.0)))


def test_bias_correction_reduces_nlos_range_error_leaving_links_out(kolakowski):
    r = kolakowski
    rx, fp, d, y, b = (r[k] for k in ("rx_power_dbm", "fp_power_dbm", "distance_m", "nlos", "bias_m"))
    features = tuple(load_shipped_parameters()["bias_correction"]["features"])
    settings = {k: v for k, v in DiagnosticsClassifier.default().to_dict().items()
                if k in ("model", "features", "C", "class_weight", "threshold")}
    corrected = np.full(y.size, np.nan)
    for train, test in leave_links_out(r["link_id"]):
        clf = DiagnosticsClassifier(**settings).fit(rx[train], fp[train], d[train], y[train])
        bias = NlosBiasModel(features=features).fit(rx[train], fp[train], d[train], b[train], y[train])
        p = clf.predict_proba(rx[test], fp[test], d[test])
        corrected[test], _ = nlos_bias_correction(
            d[test], p, rx_power_dbm=rx[test], fp_power_dbm=fp[test], model=bias
        )
    err_raw = np.abs(d - r["true_distance_m"])
    err = np.abs(corrected - r["true_distance_m"])
    assert err[y].mean() < 0.8 * err_raw[y].mean(), (err[y].mean(), err_raw[y].mean())
    # The LOS ranges, hit only by misclassification, must not get worse overall.
    assert err[~y].mean() <= err_raw[~y].mean() + 0.01


def test_module_loads_no_service_modules():
    code = (
        "import json, sys; import app.estimation.los_classifiers as m; "
        "m.DiagnosticsClassifier.default(); "
        "print(json.dumps(sorted({k.split('.')[0] for k in sys.modules})))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, check=True)
    loaded = set(json.loads(out.stdout))
    forbidden = {"fastapi", "starlette", "pydantic", "sqlalchemy", "uvicorn", "alembic"}
    assert "numpy" in loaded and not loaded & forbidden
    # Prediction from shipped parameters needs no scikit-learn.
    assert "sklearn" not in loaded
