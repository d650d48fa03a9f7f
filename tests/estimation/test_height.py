"""Issue 10 item 4, the tag's height: z solved where the anchors observe it, a height prior's
error carried into the horizontal covariance where they do not, and tags' heights tracked."""

from __future__ import annotations

import numpy as np
import pytest

from app.estimation.contract import RangeBatch, SolveStatus, Survey
from app.estimation.nlos import ScreenedUwb
from app.estimation.tracking import height_filter
from app.estimation.trilateration import (
    crlb_rmse_2d,
    crlb_rmse_unknown_height,
    llse,
    solve_ranges,
    vertical_sigma_m,
)

SIGMA_M = 0.035
HALL_XY = [[0.1, 0.1], [7.0, 0.1], [13.9, 0.1], [13.9, 4.5], [13.9, 8.9], [7.0, 8.9], [0.1, 8.9], [0.1, 4.5]]


def hall(z_m) -> np.ndarray:
    """The 14 x 9 m hall's 8 perimeter anchors at heights ``z_m`` (one, or one per anchor in turn)."""
    z = np.resize(np.atleast_1d(np.asarray(z_m, dtype=float)), len(HALL_XY))
    return np.column_stack([np.asarray(HALL_XY), z])


def flying(anchors, n, rng, *, z_range=(0.1, 2.0), sigma=SIGMA_M):
    truth = np.column_stack([rng.uniform(1, 13, n), rng.uniform(1, 8, n), rng.uniform(*z_range, n)])
    ranges = np.linalg.norm(truth[:, None, :] - anchors[None], axis=2) + rng.normal(0, sigma, (n, len(anchors)))
    return truth, ranges


def horizontal_rmse(position, truth):
    return float(np.sqrt(np.mean(np.sum((position[:, :2] - truth[:, :2]) ** 2, axis=1))))


@pytest.mark.parametrize("z_m", [2.8, (0.5, 2.8)], ids=["one height", "half low half high"])
def test_a_flying_tag_is_solved_in_3d_at_the_bound(z_m):
    """Anchors at one height (z seen through the tag's offset from their plane) or spread in
    height, a tag at 0.1-2 m, the default 1.0 m +- 0.5 m as its prior: 3D fixes at the
    unknown-height CRLB, z with an honest sigma; the 2D fix at the default height is about
    twice as far off (what the old code gave for anchors at one height)."""
    anchors = hall(z_m)
    truth, ranges = flying(anchors, 3000, np.random.default_rng(1))
    sol = solve_ranges(anchors, ranges, tag_height_m=1.0, tag_height_sigma_m=0.5, range_sigma_m=SIGMA_M)
    assert sol.ok.all() and (sol.dimension == 3).mean() > 0.99
    h_bound, v_bound = crlb_rmse_unknown_height(anchors, truth, range_sigma_m=SIGMA_M, height_sigma_m=0.5)
    rmse = horizontal_rmse(sol.position_m, truth)
    assert rmse <= 1.1 * np.sqrt(np.mean(h_bound**2))
    z_err = sol.position_m[:, 2] - truth[:, 2]
    assert np.sqrt(np.mean(z_err**2)) <= 1.2 * np.sqrt(np.mean(v_bound**2))
    assert 0.55 <= np.mean(np.abs(z_err) <= sol.z_sigma_m) <= 0.85  # 1-sigma: ~68 %
    fixed = solve_ranges(anchors, ranges, tag_height_m=1.0, dimension="2d", range_sigma_m=SIGMA_M)
    assert rmse < 0.6 * horizontal_rmse(fixed.position_m, truth)
    # LLSE cancels a common height offset only for anchors at one height; 3D is as good there.
    position, _ = llse(anchors, ranges, tag_height_m=1.0)
    assert rmse <= 1.05 * horizontal_rmse(position, truth)


def test_anchors_at_one_height_keep_the_fix_on_the_prior_side_of_their_plane():
    """A fix and its reflection across the anchors' plane fit alike; the prior says which."""
    anchors = hall(2.8)
    truth, ranges = flying(anchors, 500, np.random.default_rng(2), z_range=(1.6, 2.2))
    below = solve_ranges(anchors, ranges, tag_height_m=1.0, tag_height_sigma_m=0.5, range_sigma_m=SIGMA_M)
    three = below.dimension == 3
    assert three.mean() > 0.9 and (below.position_m[three, 2] < 2.8).all()
    above = solve_ranges(anchors, ranges, tag_height_m=4.0, tag_height_sigma_m=0.5, range_sigma_m=SIGMA_M)
    three = above.dimension == 3
    assert (above.position_m[three, 2] > 2.8).all()


def test_a_known_height_solves_exactly_as_2d():
    anchors = hall((0.5, 2.8))
    truth, ranges = flying(anchors, 200, np.random.default_rng(3))
    known = solve_ranges(anchors, ranges, tag_height_m=truth[:, 2], tag_height_sigma_m=0.0, range_sigma_m=SIGMA_M)
    plain = solve_ranges(anchors, ranges, tag_height_m=truth[:, 2], dimension="2d", range_sigma_m=SIGMA_M)
    np.testing.assert_array_equal(known.position_m, plain.position_m)
    np.testing.assert_array_equal(known.covariance_m2, plain.covariance_m2)
    assert (known.z_sigma_m == 0).all() and np.isnan(plain.z_sigma_m).all()


def test_where_z_is_not_observable_accuracy_covers_the_height_error():
    """Anchors at the tag's prior height: z is unobservable near their plane (VDOP -> inf)
    and the first order of a height error vanishes, leaving its ``e^2 / 2h`` per range.
    The fix stays 2D at the prior height and ``accuracy_m`` grows to hold what a wrong
    height does (the old covariance, blind to it, held too little)."""
    rng = np.random.default_rng(4)
    anchors = hall(1.0)
    n = 3000
    truth = np.column_stack([rng.uniform(1, 13, n), rng.uniform(1, 8, n), rng.normal(1.0, 0.5, n)])
    ranges = np.linalg.norm(truth[:, None, :] - anchors[None], axis=2) + rng.normal(0, SIGMA_M, (n, len(anchors)))
    sol = solve_ranges(anchors, ranges, tag_height_m=1.0, tag_height_sigma_m=0.5, range_sigma_m=SIGMA_M,
                       covariance="prior")
    old = solve_ranges(anchors, ranges, tag_height_m=1.0, range_sigma_m=SIGMA_M, covariance="prior")
    assert (sol.dimension == 2).all()
    e = np.hypot(*(sol.position_m[:, :2] - truth[:, :2]).T)
    covered, was = np.mean(e <= sol.accuracy_m), np.mean(e <= old.accuracy_m)
    assert covered >= 0.63 and covered > was + 0.05, (covered, was)
    np.testing.assert_array_equal(sol.position_m, old.position_m)  # the same 2D fixes
    np.testing.assert_array_equal(sol.z_sigma_m, 0.5)


def test_vertical_sigma_is_the_3d_bound_and_infinite_in_the_anchors_plane():
    anchors = hall(2.8)
    p = np.array([[5.0, 4.0, 1.0], [5.0, 4.0, 2.8]])
    used = np.ones((2, len(anchors)), dtype=bool)
    s = vertical_sigma_m(anchors, p, used, range_sigma_m=SIGMA_M)
    _, v = crlb_rmse_unknown_height(anchors, p[:1], range_sigma_m=SIGMA_M)
    assert s[0] == pytest.approx(v[0]) and np.isinf(s[1])
    h, v = crlb_rmse_unknown_height(anchors, p[:1], range_sigma_m=SIGMA_M, height_sigma_m=0.0)
    assert h[0] == pytest.approx(crlb_rmse_2d(anchors, p[:1], range_sigma_m=SIGMA_M)[0]) and v[0] == 0


def test_tag_height_sigma_is_checked():
    anchors = hall(2.8)
    with pytest.raises(ValueError, match="tag_height_sigma_m"):
        solve_ranges(anchors, np.full((1, 8), 5.0), tag_height_sigma_m=-0.1)
    with pytest.raises(ValueError, match="tag_height_sigma_m"):
        solve_ranges(anchors, np.full((2, 8), 5.0), tag_height_sigma_m=np.ones(3))


def test_the_screened_method_states_z_and_its_sigma():
    anchors = hall(2.8)
    truth, ranges = flying(anchors, 300, np.random.default_rng(5))
    method = ScreenedUwb(range_sigma_m=SIGMA_M).fit(Survey(anchor_positions_m=anchors))
    batch = RangeBatch.of(ranges, tag_height_m=1.0)
    est = method.predict(RangeBatch(batch.ranges_m, batch.rx_power_dbm, batch.fp_power_dbm, batch.tag_height_m,
                                    batch.nlos_probability, None, np.full(300, 0.5)))
    assert (est.status == SolveStatus.OK).all()
    assert np.sqrt(np.mean((est.position_m[:, 2] - truth[:, 2]) ** 2)) < 0.1
    assert (est.quality["z_sigma_m"] < 0.2).all()
    old = method.predict(batch)  # no height sigma: the height is known, 2D as before
    assert "z_sigma_m" not in old.quality
    assert horizontal_rmse(est.position_m, truth) < 0.6 * horizontal_rmse(old.position_m, truth)


def test_height_filter_predicts_updates_and_starts():
    z, P = height_filter(np.array([1.0]), np.array([0.01]), np.array([2.0]), q_m2_per_s=0.05)
    assert z[0] == 1.0 and P[0] == pytest.approx(0.11)
    z, P = height_filter(np.array([1.0, 0.0]), np.array([0.04, np.inf]), np.array([0.0, 0.0]),
                         np.array([2.0, 0.7]), np.array([0.04, 0.01]))
    assert z[0] == pytest.approx(1.5) and P[0] == pytest.approx(0.02)
    assert z[1] == 0.7 and P[1] == 0.01


def test_the_scalar_height_step_is_the_batched_filter():
    from app.estimation.tracking import height_step

    cases = [(1.0, 0.04, 0.5, 2.0, 0.04), (0.0, np.inf, 0.0, 0.7, 0.01), (1.2, 0.09, 3.0, None, None)]
    for z, var, dt, zo, ro in cases:
        batched = height_filter(np.array([z]), np.array([var]), np.array([dt]),
                                None if zo is None else np.array([zo]), None if ro is None else np.array([ro]))
        assert height_step(z, var, dt, zo, ro) == pytest.approx((batched[0][0], batched[1][0]))
