"""One contract over every range solver, then solver-specific behaviour."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.stats import f as f_distribution

from app.estimation import (
    SolveStatus,
    crlb_rmse_2d,
    llse,
    solve_ranges,
    weighted_centroid,
)
from app.estimation.trilateration import variance_factor
from tests.estimation.factories import (
    LOS_SIGMA_M,
    ROOM_ANCHORS_3D_M,
    ROOM_ANCHORS_M,
    noisy_ranges,
    tags_in_room,
    true_ranges,
)


@dataclass(frozen=True)
class Solver:
    name: str
    anchors_m: np.ndarray
    solve: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
    dimension: int


def _gn(dimension: str, loss: str = "linear"):
    def solve(anchors, ranges):
        sol = solve_ranges(
            anchors, ranges, dimension=dimension, loss=loss, range_sigma_m=LOS_SIGMA_M
        )
        return sol.position_m, sol.status

    return solve


SOLVERS = [
    Solver("llse", ROOM_ANCHORS_M, lambda a, d: llse(a, d, tag_height_m=1.0), 2),
    Solver("llse_3d", ROOM_ANCHORS_3D_M, lambda a, d: llse(a, d), 3),
    Solver("gn_2d", ROOM_ANCHORS_M, _gn("2d"), 2),
    Solver("gn_auto_2d", ROOM_ANCHORS_M, _gn("auto"), 2),
    Solver("gn_3d", ROOM_ANCHORS_3D_M, _gn("3d"), 3),
    Solver("huber", ROOM_ANCHORS_M, _gn("2d", "huber"), 2),
    Solver("soft_l1", ROOM_ANCHORS_M, _gn("2d", "soft_l1"), 2),
]


@pytest.fixture(params=SOLVERS, ids=lambda s: s.name)
def solver(request) -> Solver:
    return request.param


def _horizontal_crlb(solver: Solver, tag_m: np.ndarray) -> float:
    """CRLB of the horizontal RMSE for this solver's problem (2D: z known; 3D: z unknown)."""
    if solver.dimension == 2:
        return float(crlb_rmse_2d(solver.anchors_m, tag_m[None], range_sigma_m=LOS_SIGMA_M)[0])
    u = tag_m - solver.anchors_m
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    inv = np.linalg.inv(u.T @ u)
    return float(LOS_SIGMA_M * np.sqrt(inv[0, 0] + inv[1, 1]))


# --------------------------------------------------------------------------- the contract


def test_exact_recovery_from_noiseless_ranges(solver):
    tags = tags_in_room(50, seed=3)
    position, status = solver.solve(solver.anchors_m, true_ranges(solver.anchors_m, tags))
    assert np.all(status == SolveStatus.OK)
    assert np.max(np.abs(position - tags)) < 1e-6


@pytest.mark.parametrize("tag_xy", [(3.0, 2.5), (5.0, 4.0), (8.5, 1.5)])
def test_rmse_within_1p1_of_crlb(solver, tag_xy):
    n = 3000
    tag = np.array([*tag_xy, 1.0])
    tags = np.tile(tag, (n, 1))
    ranges = noisy_ranges(solver.anchors_m, tags, seed=int(10 * tag_xy[0]))
    position, status = solver.solve(solver.anchors_m, ranges)
    assert np.all(status == SolveStatus.OK)
    rmse = np.sqrt(np.mean(np.sum((position[:, :2] - tag[:2]) ** 2, axis=1)))
    ratio = rmse / _horizontal_crlb(solver, tag)
    # Below 0.9 would mean the bound (or the test) is wrong: no unbiased estimator beats it.
    assert 0.9 < ratio <= 1.1, ratio


def test_collinear_anchors_are_degenerate(solver):
    line = np.array([[x, 0.0, z] for x, z in zip(range(0, 10, 2), [0.3, 2.8, 0.3, 2.8, 0.3])])
    tags = tags_in_room(5, seed=4)
    position, status = solver.solve(line, true_ranges(line, tags))
    assert np.all(status == SolveStatus.DEGENERATE_GEOMETRY)
    assert np.isnan(position).all()


def test_two_ranges_are_too_few(solver):
    tags = tags_in_room(4, seed=5)
    ranges = true_ranges(solver.anchors_m, tags)
    ranges[:, 2:] = np.nan
    position, status = solver.solve(solver.anchors_m, ranges)
    assert np.all(status == SolveStatus.TOO_FEW_RANGES)
    assert np.isnan(position).all()


def test_mixed_masks_in_one_batch_equal_rows_solved_alone(solver):
    rng = np.random.default_rng(6)
    tags = tags_in_room(40, seed=6)
    ranges = noisy_ranges(solver.anchors_m, tags, seed=7)
    keep = 4 if solver.dimension == 2 else 5
    for row in range(ranges.shape[0]):  # a different random subset per report
        drop = rng.choice(8, size=rng.integers(0, 8 - keep + 1), replace=False)
        ranges[row, drop] = np.nan
    ranges[0, 1:] = np.nan  # and one report that cannot be solved
    position, status = solver.solve(solver.anchors_m, ranges)
    for row in range(ranges.shape[0]):
        p1, s1 = solver.solve(solver.anchors_m, ranges[row : row + 1])
        assert s1[0] == status[row]
        # Equal up to the iteration's stopping tolerance (tolerance_m = 1e-6 m): batch and
        # single rows may stop one rounding-level step apart.
        np.testing.assert_allclose(p1[0], position[row], rtol=0, atol=1e-6)
    assert status[0] == SolveStatus.TOO_FEW_RANGES
    assert np.count_nonzero(status == SolveStatus.OK) == ranges.shape[0] - 1


# --------------------------------------------------------------------------- WCE (range-free)


def test_weighted_centroid_is_the_centre_when_equidistant_and_an_anchor_at_range_zero():
    square = np.array([[0, 0, 2], [4, 0, 2], [4, 4, 2], [0, 4, 2]], dtype=float)
    ranges = np.array([[3.0, 3.0, 3.0, 3.0], [0.0, 2.0, 5.0, 2.0], [1.0, 2.0, np.nan, np.nan]])
    p = weighted_centroid(square, ranges)
    np.testing.assert_allclose(p[0], [2, 2, 2])
    np.testing.assert_allclose(p[1], [0, 0, 2], atol=1e-6)
    np.testing.assert_allclose(p[2], [4 / 3, 0, 2])  # weights 1 and 1/2 (seed 003 eq. 18)
    p2 = weighted_centroid(square, ranges[2:], exponent=2.0)
    np.testing.assert_allclose(p2[0], [0.8, 0, 2])  # weights 1 and 1/4


# --------------------------------------------------------------------------- solve_ranges


def test_auto_dimension_follows_the_anchor_height_spread():
    tags = tags_in_room(3, seed=8, height_m=1.4)
    flat = solve_ranges(ROOM_ANCHORS_M, true_ranges(ROOM_ANCHORS_M, tags), tag_height_m=1.4)
    assert flat.dimension.tolist() == [2, 2, 2]
    assert np.all(flat.covariance_m2[:, 2, :] == 0) and np.all(flat.covariance_m2[:, :, 2] == 0)
    tall = solve_ranges(ROOM_ANCHORS_3D_M, true_ranges(ROOM_ANCHORS_3D_M, tags), tag_height_m=0.0)
    assert tall.dimension.tolist() == [3, 3, 3]
    np.testing.assert_allclose(tall.position_m, tags, atol=1e-6)  # z found, not the hint
    assert np.all(tall.covariance_m2[:, 2, 2] > 0)


def test_per_report_tag_height_fixes_z():
    tags = tags_in_room(4, seed=9)
    tags[:, 2] = [0.5, 1.0, 1.5, 0.2]
    sol = solve_ranges(ROOM_ANCHORS_M, true_ranges(ROOM_ANCHORS_M, tags), tag_height_m=tags[:, 2])
    np.testing.assert_allclose(sol.position_m, tags, atol=1e-6)


def test_weighted_solve_matches_scipy_least_squares():
    """FAUL eq. 2': min sum w_i (||a_i - p|| - d_i)^2."""
    tags = tags_in_room(10, seed=10)
    ranges = noisy_ranges(ROOM_ANCHORS_M, tags, sigma_m=0.2, seed=11)
    weights = np.tile([3, 3, 3, 1, 1, 1, 3, 1], (10, 1)).astype(float)
    sol = solve_ranges(ROOM_ANCHORS_M, ranges, weights=weights, dimension="2d", tolerance_m=1e-10)
    for i in range(10):
        def fun(xy, i=i):
            dist = np.linalg.norm(np.array([xy[0], xy[1], 1.0]) - ROOM_ANCHORS_M, axis=1)
            return np.sqrt(weights[i]) * (dist - ranges[i])

        ref = least_squares(fun, tags[i, :2], method="lm", xtol=1e-14, ftol=1e-14)
        np.testing.assert_allclose(sol.position_m[i, :2], ref.x, atol=1e-7)


def test_zero_weight_is_the_same_as_not_measured():
    tags = tags_in_room(6, seed=12)
    ranges = noisy_ranges(ROOM_ANCHORS_M, tags, seed=13)
    weights = np.ones_like(ranges)
    weights[:, [1, 4]] = 0.0
    masked = ranges.copy()
    masked[:, [1, 4]] = np.nan
    a = solve_ranges(ROOM_ANCHORS_M, ranges, weights=weights)
    b = solve_ranges(ROOM_ANCHORS_M, masked)
    np.testing.assert_allclose(a.position_m, b.position_m, atol=1e-12)
    assert a.n_ranges.tolist() == [6] * 6


def test_covariance_is_honest_and_grows_with_residuals():
    n = 4000
    tags = tags_in_room(n, seed=14)
    ranges = noisy_ranges(ROOM_ANCHORS_M, tags, seed=15)
    sol = solve_ranges(ROOM_ANCHORS_M, ranges, range_sigma_m=LOS_SIGMA_M)
    err2 = np.sum((sol.position_m[:, :2] - tags[:, :2]) ** 2, axis=1)
    # The a-posteriori factor is >= 1 and errs on the safe side: the predicted variance is
    # not below the empirical one, and not far above it.
    ratio = np.mean(sol.accuracy_m**2) / np.mean(err2)
    assert 1.0 <= ratio <= 1.4, ratio
    biased = ranges.copy()
    biased[:, 0] += 0.5
    worse = solve_ranges(ROOM_ANCHORS_M, biased, range_sigma_m=LOS_SIGMA_M)
    assert np.median(worse.accuracy_m) > 2 * np.median(sol.accuracy_m)
    assert np.median(worse.residual_rms_m) > 5 * np.median(sol.residual_rms_m)


# --------------------------------------------------------------------------- variance factor

GAUSSIAN_DRMS_COVERAGE = 1 - np.exp(-1)  # isotropic 2D Gaussian (68.3 % as it flattens)


def _coverage(sol, tags) -> float:
    err = np.linalg.norm(sol.position_m[:, :2] - tags[:, :2], axis=1)
    return float(np.mean(err[sol.ok] <= sol.accuracy_m[sol.ok]))


def _keep_random(ranges, n_keep, *, seed):
    """Each report keeps n_keep random ranges (a different subset per report)."""
    keep = np.argsort(np.random.default_rng(seed).random(ranges.shape), axis=1) < n_keep
    return np.where(keep, ranges, np.nan)


def test_variance_factor_is_the_f_quantile_scale_floored_at_one():
    dof = np.array([1, 2, 3, 6, 50])
    sigma = 0.05
    # S0^2 = sigma^2 exactly: the factor is c(nu), the F(2, nu) quantile at 1 - 1/e.
    factor = variance_factor(dof * sigma**2, dof, range_sigma_m=sigma)
    np.testing.assert_allclose(factor, f_distribution.ppf(GAUSSIAN_DRMS_COVERAGE, 2, dof), rtol=1e-9)
    np.testing.assert_allclose(factor[:4], [3.1945, 1.7183, 1.4216, 1.1868], atol=1e-4)
    big = variance_factor(dof * (10 * sigma) ** 2, dof, range_sigma_m=sigma)
    np.testing.assert_allclose(big, 100 * factor, rtol=1e-12)
    # Residuals below the assumed noise never make a fix more confident; no redundancy, 1.
    assert variance_factor(np.array([1e-8, 0.3, np.nan]), np.array([4, 0, 2]),
                           range_sigma_m=sigma).tolist()[:2] == [1.0, 1.0]
    assert np.isnan(variance_factor(np.array([np.nan]), np.array([2]), range_sigma_m=sigma)[0])


@pytest.mark.parametrize("n_keep", [8, 4, 3])
def test_covariance_covers_like_a_gaussian_when_noise_is_10x_sigma(n_keep):
    n = 8000
    tags = tags_in_room(n, seed=40 + n_keep)
    ranges = _keep_random(noisy_ranges(ROOM_ANCHORS_M, tags, sigma_m=10 * LOS_SIGMA_M,
                                       seed=50 + n_keep), n_keep, seed=60 + n_keep)
    sol = solve_ranges(ROOM_ANCHORS_M, ranges, dimension="2d", range_sigma_m=LOS_SIGMA_M)
    assert sol.ok.mean() > 0.85  # 3 anchors on one wall are collinear (degenerate)
    assert np.median(sol.variance_factor[sol.ok]) > 50  # ~100 (the noise ratio squared)
    # Without the F quantile the S0 circle would hold 58 % (8 ranges) down to 42 % (3).
    assert 0.60 <= _coverage(sol, tags) <= 0.67


def test_covariance_covers_like_a_gaussian_in_3d():
    n = 8000
    tags = tags_in_room(n, seed=44)
    ranges = noisy_ranges(ROOM_ANCHORS_3D_M, tags, sigma_m=10 * LOS_SIGMA_M, seed=45)
    sol = solve_ranges(ROOM_ANCHORS_3D_M, ranges, dimension="3d", range_sigma_m=LOS_SIGMA_M)
    assert (sol.dimension == 3).all()
    assert 0.60 <= _coverage(sol, tags) <= 0.67


def test_variance_factor_stays_near_one_when_the_noise_matches_sigma():
    n = 8000
    tags = tags_in_room(n, seed=46)
    ranges = noisy_ranges(ROOM_ANCHORS_M, tags, seed=47)
    sol = solve_ranges(ROOM_ANCHORS_M, ranges, dimension="2d", range_sigma_m=LOS_SIGMA_M)
    assert np.all(sol.variance_factor[sol.ok] >= 1.0)
    assert np.median(sol.variance_factor) < 1.15
    prior = solve_ranges(ROOM_ANCHORS_M, ranges, dimension="2d", range_sigma_m=LOS_SIGMA_M,
                         covariance="prior")
    assert 0.60 <= _coverage(prior, tags) <= 0.67  # the prior is right here ...
    assert 0.63 <= _coverage(sol, tags) <= 0.75  # ... and the floor at 1 errs a little safe


def test_weights_set_the_noise_the_factor_expects():
    """A weight w means sigma / sqrt(w): ranges that noisy leave the factor near 1."""
    n = 4000
    tags = tags_in_room(n, seed=48)
    weights = np.tile([3.0, 3, 3, 1, 1, 1, 3, 1], (n, 1))
    noise = np.random.default_rng(49).normal(0.0, LOS_SIGMA_M / np.sqrt(weights))
    ranges = true_ranges(ROOM_ANCHORS_M, tags) + noise
    sol = solve_ranges(ROOM_ANCHORS_M, ranges, weights=weights, dimension="2d",
                       range_sigma_m=LOS_SIGMA_M)
    assert np.median(sol.variance_factor) < 1.15
    assert 0.63 <= _coverage(sol, tags) <= 0.75


def test_variance_factor_changes_covariances_only():
    tags = tags_in_room(300, seed=51)
    ranges = noisy_ranges(ROOM_ANCHORS_M, tags, sigma_m=0.3, seed=52)
    ranges = _keep_random(ranges, 5, seed=53)
    kwargs = dict(range_sigma_m=LOS_SIGMA_M)
    for loss in ("linear", "huber"):
        post = solve_ranges(ROOM_ANCHORS_M, ranges, loss=loss, **kwargs)
        prior = solve_ranges(ROOM_ANCHORS_M, ranges, loss=loss, covariance="prior", **kwargs)
        assert np.array_equal(post.position_m, prior.position_m)
        assert np.array_equal(post.status, prior.status)
        assert np.array_equal(post.n_iterations, prior.n_iterations)
        np.testing.assert_allclose(
            post.covariance_m2, prior.covariance_m2 * post.variance_factor[:, None, None], rtol=1e-12
        )
        assert np.all(prior.variance_factor == 1.0)
        assert np.median(post.variance_factor) > 10


def test_variance_factor_of_masked_rows_follows_each_rows_redundancy():
    n = 60
    tags = tags_in_room(n, seed=54)
    ranges = noisy_ranges(ROOM_ANCHORS_M, tags, sigma_m=0.2, seed=55)
    n_keep = np.random.default_rng(56).integers(3, 9, n)
    for row in range(n):
        ranges[row] = _keep_random(ranges[row : row + 1], n_keep[row], seed=row)[0]
    ranges[0, 2:] = np.nan  # two ranges: too few
    ranges[1] = np.nan  # none at all
    sol = solve_ranges(ROOM_ANCHORS_M, ranges, dimension="2d", range_sigma_m=LOS_SIGMA_M)
    assert sol.status[:2].tolist() == [SolveStatus.TOO_FEW_RANGES] * 2
    ok = sol.ok
    assert ok.sum() > 50  # the rest: 3 anchors on one wall (degenerate)
    assert np.isnan(sol.variance_factor[~ok]).all() and np.isnan(sol.covariance_m2[~ok]).all()
    ss = sol.residual_rms_m**2 * sol.n_ranges  # unit weights
    nu = np.maximum(sol.n_ranges - 2, 1)
    expected = np.maximum(1.0, ss * np.expm1(2.0 / nu) / (2 * LOS_SIGMA_M**2))
    np.testing.assert_allclose(sol.variance_factor[ok], expected[ok], rtol=1e-9)
    assert len(set(sol.n_ranges[ok].tolist())) == 6  # every redundancy from 1 to 6
    for row in np.flatnonzero(ok)[:5]:  # the batch gives every row what it would get alone
        alone = solve_ranges(ROOM_ANCHORS_M, ranges[row : row + 1], dimension="2d",
                             range_sigma_m=LOS_SIGMA_M)
        np.testing.assert_allclose(alone.variance_factor[0], sol.variance_factor[row], rtol=1e-6)


def test_gdop_times_sigma_is_the_2d_crlb():
    tags = tags_in_room(20, seed=16)
    sol = solve_ranges(ROOM_ANCHORS_M, true_ranges(ROOM_ANCHORS_M, tags), dimension="2d")
    crlb = crlb_rmse_2d(ROOM_ANCHORS_M, tags, range_sigma_m=LOS_SIGMA_M)
    np.testing.assert_allclose(sol.gdop * LOS_SIGMA_M, crlb, rtol=1e-9)


def test_crlb_of_a_square_at_its_centre_is_sigma():
    square = np.array([[0, 0, 1], [4, 0, 1], [4, 4, 1], [0, 4, 1]], dtype=float)
    crlb = crlb_rmse_2d(square, np.array([[2, 2, 1]]), range_sigma_m=0.05)
    assert crlb[0] == pytest.approx(0.05)  # U^T U = 2 I -> trace of the inverse = 1
    masked = crlb_rmse_2d(
        square, np.array([[2, 2, 1]]), range_sigma_m=0.05, mask=np.array([[1, 0, 1, 0]], bool)
    )
    assert np.isinf(masked[0])  # two opposite anchors do not fix a 2D position


def test_robust_losses_resist_an_outlier():
    n = 500
    tags = tags_in_room(n, seed=17)
    ranges = noisy_ranges(ROOM_ANCHORS_M, tags, seed=18)
    ranges[:, 3] += 1.0
    err = {}
    for loss in ("linear", "huber", "soft_l1"):
        sol = solve_ranges(ROOM_ANCHORS_M, ranges, loss=loss, loss_scale_m=0.1)
        err[loss] = np.sqrt(np.mean(np.sum((sol.position_m[:, :2] - tags[:, :2]) ** 2, axis=1)))
    assert err["huber"] < 0.6 * err["linear"]
    assert err["soft_l1"] < 0.6 * err["linear"]


def test_not_converged_keeps_the_last_iterate():
    tags = tags_in_room(3, seed=19)
    ranges = true_ranges(ROOM_ANCHORS_M, tags)
    start = tags + np.array([3.0, -2.0, 0.0])
    sol = solve_ranges(ROOM_ANCHORS_M, ranges, initial_position_m=start, max_iterations=1)
    assert np.all(sol.status == SolveStatus.NOT_CONVERGED)
    assert np.isfinite(sol.position_m).all()
    assert np.isnan(sol.accuracy_m).all()
    done = solve_ranges(ROOM_ANCHORS_M, ranges, initial_position_m=start)
    assert np.all(done.status == SolveStatus.OK)
    np.testing.assert_allclose(done.position_m, tags, atol=1e-6)
    assert np.all(done.n_iterations > 1)


def test_llse_without_tag_height_on_coplanar_anchors_leaves_z_unobservable():
    tags = tags_in_room(5, seed=20)
    position, status = llse(ROOM_ANCHORS_M, true_ranges(ROOM_ANCHORS_M, tags))
    assert np.all(status == SolveStatus.OK)
    np.testing.assert_allclose(position[:, :2], tags[:, :2], atol=1e-6)
    assert np.isnan(position[:, 2]).all()


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: solve_ranges(np.zeros((4, 2)), np.ones((1, 4))), "anchor_positions_m"),
        (lambda: solve_ranges(ROOM_ANCHORS_M, np.ones((2, 7))), "ranges_m"),
        (lambda: solve_ranges(ROOM_ANCHORS_M, -np.ones((1, 8))), "non-negative"),
        (lambda: solve_ranges(ROOM_ANCHORS_M, np.ones((1, 8)), range_sigma_m=-1), "range_sigma_m"),
        (lambda: solve_ranges(ROOM_ANCHORS_M, np.ones((1, 8)), weights=-np.ones((1, 8))), "weights"),
        (lambda: solve_ranges(ROOM_ANCHORS_M, np.ones((1, 8)), loss="cauchy"), "loss"),
        (lambda: solve_ranges(ROOM_ANCHORS_M, np.ones((1, 8)), dimension="4d"), "dimension"),
        (lambda: solve_ranges(ROOM_ANCHORS_M, np.ones((2, 8)), tag_height_m=[1, 2, 3]), "tag_height_m"),
        (lambda: solve_ranges(ROOM_ANCHORS_M, np.ones((1, 8)), covariance="fixed"), "covariance"),
        (lambda: variance_factor(np.ones(2), np.ones(3), range_sigma_m=0.1), "dof"),
        (lambda: variance_factor(-np.ones(2), np.ones(2), range_sigma_m=0.1), "weighted_ss_m2"),
        (lambda: variance_factor(np.ones(2), np.ones(2), range_sigma_m=0.0), "range_sigma_m"),
        (lambda: crlb_rmse_2d(ROOM_ANCHORS_M, np.ones((1, 3)), range_sigma_m=0), "range_sigma_m"),
    ],
)
def test_bad_input_raises_value_error(call, message):
    with pytest.raises(ValueError, match=f"Expected.*{message}|{message}.*got|Expected"):
        call()
