"""One contract over every estimator the core registers (app/estimation/methods.py):
noiseless recovery, a batch equals its rows one by one, missing measurements, degenerate
input reported by status, covariance shape and symmetry, settings round trip."""

from __future__ import annotations

import numpy as np
import pytest

from app.estimation.contract import Estimate, RangeBatch, ScanBatch, SolveStatus, Survey, get_params
from app.estimation.methods import ESTIMATORS, METHODS, build

ANCHORS = np.array([[0, 0, 2.0], [10, 0, 2.0], [10, 8, 2.0], [0, 8, 2.0], [5, 0, 2.0], [5, 8, 2.0]])
LOS_SETS = np.array([[0, 3, 4], [1, 2, 5]])  # west half, east half
APS = np.array([[1.0, 1.0], [9.0, 1.0], [9.0, 7.0], [1.0, 7.0], [5.0, 4.0]])
TAG_Z = 1.0

# How close a noiseless fix must be (m): exact for range solvers and FAUL; for the methods
# that only know the survey's points, at a surveyed point: exact for the nearest-point ones,
# within the grid step for those that average neighbours; WCE is range-free.
RECOVERY_M = {"uwb": 1e-6, "filtered_lss": 1e-6, "lss": 1e-6, "llse": 1e-6, "faul": 1e-6, "fpe": 1e-9,
              "knn_distance": 0.5, "wce": 3.0, "wifi": 2.0, "wifi_dnn": 1e-9, "wifi_rp_knn": 1e-9,
              "wifi_gauss": 1e-9}
# Methods that state no covariance (a centroid, a vote over labelled vectors).
NO_COVARIANCE = {"wce", "knn_distance", "fpe"}


def ranges_at(xy: np.ndarray) -> np.ndarray:
    p = np.column_stack([xy, np.full(len(xy), TAG_Z)])
    return np.linalg.norm(p[:, None, :] - ANCHORS[None], axis=2)


def rss_at(xy: np.ndarray) -> np.ndarray:
    d = np.maximum(np.linalg.norm(xy[:, None, :] - APS[None], axis=2), 0.5)
    return -40.0 - 25.0 * np.log10(d)


def grid(step: float) -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(0.5, 10.0, step), np.arange(0.5, 8.0, step))
    return np.column_stack([xs.ravel(), ys.ravel()])


@pytest.fixture(scope="module")
def survey() -> Survey:
    uwb_points = grid(0.5)
    scans = np.repeat(grid(2.0), 3, axis=0)  # three scans per reference point
    return Survey(
        anchor_positions_m=ANCHORS, anchor_is_primary=np.ones(len(ANCHORS), dtype=bool), los_sets=LOS_SETS,
        ranges_m=ranges_at(uwb_points), positions_m=uwb_points,
        zones=(uwb_points[:, 0] >= 5.0).astype(np.int64),
        rss_dbm=rss_at(scans), scan_positions_m=scans, scan_floors=np.full(len(scans), "f0", dtype=object),
        scan_rp_ids=np.array([f"rp{i // 3}" for i in range(len(scans))], dtype=object), tag_height_m=TAG_Z,
    )


@pytest.fixture(scope="module", params=sorted(ESTIMATORS))
def fitted(request, survey):
    return request.param, build(request.param).fit(survey)


def test_every_method_names_registered_estimators():
    for spec in METHODS.values():
        assert spec.estimators and all(name in ESTIMATORS for name in spec.estimators)
        assert all(ESTIMATORS[name].kind == "uwb" for name in spec.uwb)
        assert spec.wifi is None or ESTIMATORS[spec.wifi].kind == "wifi"


def batch_at(name: str, xy: np.ndarray):
    if ESTIMATORS[name].kind == "uwb":
        return RangeBatch.of(ranges_at(xy), tag_height_m=TAG_Z)
    return ScanBatch(rss_at(xy))


def points_for(name: str, survey: Survey) -> np.ndarray:
    """Off the survey grid for methods that solve ranges, on it for those that match it."""
    if RECOVERY_M[name] <= 1e-6 and ESTIMATORS[name].kind == "uwb" and name != "fpe":
        return np.array([[2.3, 1.7], [7.9, 6.1], [4.4, 3.3], [6.2, 2.2], [1.1, 6.9]])
    points = survey.positions_m if ESTIMATORS[name].kind == "uwb" else survey.scan_positions_m
    return points[[0, 7, 23, 40, 55]] if len(points) > 55 else points[[0, 7, 23, 40, 50]]


def check_estimate(est: Estimate, n: int, m: int):
    assert isinstance(est, Estimate)
    assert est.position_m.shape == (n, 3) and est.covariance_m2.shape == (n, 2, 2)
    assert est.status.shape == (n,) and est.used_mask.shape == (n, m) and est.nlos_mask.shape == (n, m)
    assert est.method.shape == (n,) and est.los_only.shape == (n,)
    failed = ~est.ok
    assert np.isnan(est.position_m[failed]).all() and np.isnan(est.covariance_m2[failed]).all()
    for values in est.quality.values():
        assert values.shape == (n,)


def test_noiseless_input_is_recovered(fitted, survey):
    name, estimator = fitted
    xy = points_for(name, survey)
    est = estimator.predict(batch_at(name, xy))
    check_estimate(est, len(xy), ANCHORS.shape[0] if estimator.kind == "uwb" else APS.shape[0])
    assert est.ok.all(), est.status
    error = np.linalg.norm(est.position_m[:, :2] - xy, axis=1)
    assert error.max() <= RECOVERY_M[name], error
    if name != "faul":  # FAUL calls the ranges outside the zone's LOS-set NLOS by design
        assert not est.nlos_mask.any()  # noiseless ranges are never called NLOS


def test_a_batch_equals_its_rows_one_by_one(fitted, survey):
    name, estimator = fitted
    xy = points_for(name, survey)
    batch = batch_at(name, xy)
    whole = estimator.predict(batch)
    rows = [estimator.predict(batch.take([i])) for i in range(len(xy))]
    np.testing.assert_array_equal(whole.status, [r.status[0] for r in rows])
    np.testing.assert_allclose(whole.position_m, np.vstack([r.position_m for r in rows]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(whole.covariance_m2, np.concatenate([r.covariance_m2 for r in rows]),
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(whole.used_mask, np.vstack([r.used_mask for r in rows]))
    np.testing.assert_array_equal(whole.method, np.concatenate([r.method for r in rows]))


def test_missing_measurements_are_left_out(fitted, survey):
    name, estimator = fitted
    xy = points_for(name, survey)
    batch = batch_at(name, xy)
    if estimator.kind == "uwb":
        ranges = batch.ranges_m.copy()
        # One anchor outside both LOS-sets... every anchor is in one: drop the far one.
        far = np.argmax(ranges, axis=1)
        ranges[np.arange(len(xy)), far] = np.nan
        missing = RangeBatch.of(ranges, tag_height_m=TAG_Z)
    else:
        rss = batch.rss_dbm.copy()
        weakest = np.argmin(rss, axis=1)
        rss[np.arange(len(xy)), weakest] = np.nan
        missing = ScanBatch(rss)
    est = estimator.predict(missing)
    dropped = np.isnan(missing.ranges_m if estimator.kind == "uwb" else missing.rss_dbm)
    assert est.ok.all(), est.status
    assert not (est.used_mask & dropped).any()
    if estimator.kind == "uwb":  # for WiFi an AP not heard is itself a signal: no exact answer
        error = np.linalg.norm(est.position_m[:, :2] - xy, axis=1)
        assert error.max() <= max(RECOVERY_M[name], 1e-6), error


def test_degenerate_input_is_a_status_not_an_exception(fitted, survey):
    name, estimator = fitted
    n = 3
    if estimator.kind == "uwb":
        ranges = np.full((n, ANCHORS.shape[0]), np.nan)
        ranges[1, :2] = ranges_at(np.array([[3.0, 3.0]]))[0, :2]  # two ranges: too few to fix
        if name in ("wce", "knn_distance", "fpe"):
            ranges[1] = np.nan  # a centroid or a fingerprint match needs one range
        est = estimator.predict(RangeBatch.of(ranges, tag_height_m=TAG_Z))
    else:
        est = estimator.predict(ScanBatch(np.full((n, APS.shape[0]), np.nan)))  # nothing heard
    check_estimate(est, n, ANCHORS.shape[0] if estimator.kind == "uwb" else APS.shape[0])
    assert not est.ok.any()
    assert set(est.status.tolist()) <= {SolveStatus.TOO_FEW_RANGES, SolveStatus.NO_SIGNAL, SolveStatus.NOT_FITTED}


def test_without_a_survey_a_survey_method_says_not_fitted(survey):
    empty = Survey(anchor_positions_m=ANCHORS, anchor_is_primary=np.ones(len(ANCHORS), dtype=bool),
                   rss_dbm=np.zeros((0, APS.shape[0])))
    for name, spec in ESTIMATORS.items():
        estimator = build(name).fit(empty)
        xy = np.array([[2.0, 2.0], [6.0, 5.0]])
        est = estimator.predict(batch_at(name, xy))
        if spec.requires_survey:
            assert (est.status == SolveStatus.NOT_FITTED).all(), name
        else:
            assert est.ok.all(), name


def test_covariance_is_symmetric_positive_semidefinite(fitted, survey):
    name, estimator = fitted
    xy = points_for(name, survey)
    est = estimator.predict(batch_at(name, xy))
    P = est.covariance_m2[est.ok]
    if name in NO_COVARIANCE:
        assert np.isnan(P).all()
        return
    assert np.isfinite(P).all()
    np.testing.assert_allclose(P, np.swapaxes(P, 1, 2), rtol=0, atol=1e-15)
    assert (np.linalg.eigvalsh(P) >= -1e-15).all()
    assert (est.accuracy_m[est.ok] > 0).all()


def test_bad_input_raises_naming_what_was_expected(fitted):
    name, estimator = fitted
    with pytest.raises(ValueError, match="Expected"):
        if estimator.kind == "uwb":
            estimator.predict(RangeBatch.of(np.ones((2, ANCHORS.shape[0] + 1))))
        else:
            estimator.predict(ScanBatch(np.ones((2, APS.shape[0] + 1))))


def test_settings_round_trip_through_get_params(fitted):
    name, estimator = fitted
    params = get_params(estimator)
    assert params == estimator.get_params()
    clone = type(estimator)(**params)
    assert get_params(clone) == params
