"""Wild ranges (issue 10 item 1): a range hundreds of metres off among good ones."""

import numpy as np
import pytest

from app.estimation.consensus import consistent_ranges
from app.estimation.contract import RangeBatch, SolveStatus, Survey
from app.estimation.methods import build
from app.estimation.trilateration import solve_ranges

ANCHORS = np.array([[0, 0, 2.5], [20, 0, 2.5], [20, 15, 2.5], [0, 15, 2.5], [10, 7, 2.8]], float)


def _reports(n, n_anchors, rng, *, wild=1, sigma=0.05):
    anchors = ANCHORS[:n_anchors]
    tags = np.column_stack([rng.uniform(1, 19, n), rng.uniform(1, 14, n), np.ones(n)])
    ranges = np.linalg.norm(tags[:, None] - anchors[None], axis=2) + rng.normal(0, sigma, (n, n_anchors))
    cols = np.argsort(rng.random((n, n_anchors)), axis=1)[:, :wild]
    rows = np.repeat(np.arange(n), wild)
    ranges[rows, cols.ravel()] += rng.uniform(100, 500, n * wild)
    return anchors, tags, ranges, cols


def _predict(name, anchors, ranges):
    return build(name, {}).fit(Survey(anchor_positions_m=anchors)).predict(RangeBatch.of(ranges, tag_height_m=1.0))


@pytest.mark.parametrize("name", ["uwb", "lss", "llse", "filtered_lss"])
@pytest.mark.parametrize("n_anchors", [4, 5])
def test_one_wild_range_leaves_the_fix_on_the_good_ones(name, n_anchors):
    anchors, tags, ranges, wild = _reports(200, n_anchors, np.random.default_rng(n_anchors))
    est = _predict(name, anchors, ranges)
    assert (est.status == SolveStatus.OK).all()
    error = np.linalg.norm(est.position_m[:, :2] - tags[:, :2], axis=1)
    assert error.max() < 0.5, error.max()
    # The wild range never entered the fix.
    assert not est.used_mask[np.arange(200), wild[:, 0]].any()


@pytest.mark.parametrize("name", ["uwb", "lss", "llse"])
def test_no_consistent_subset_gives_no_fix_and_says_so(name):
    anchors, _, ranges, _ = _reports(50, 4, np.random.default_rng(3), wild=2)
    est = _predict(name, anchors, ranges)
    assert (est.status == SolveStatus.INCONSISTENT_RANGES).all()
    assert np.isnan(est.position_m[:, :2]).all()


def test_consistent_reports_are_plain_least_squares():
    rng = np.random.default_rng(5)
    tags = np.column_stack([rng.uniform(1, 19, 100), rng.uniform(1, 14, 100), np.ones(100)])
    ranges = np.linalg.norm(tags[:, None] - ANCHORS[None], axis=2) + rng.normal(0, 0.05, (100, 5))
    est = _predict("lss", ANCHORS, ranges)
    plain = solve_ranges(ANCHORS, ranges, tag_height_m=1.0)
    np.testing.assert_array_equal(est.position_m, plain.position_m)
    consensus = consistent_ranges(ANCHORS, ranges, tag_height_m=1.0)
    assert consensus.used_mask.all() and not consensus.searched.any()


def test_consensus_names_the_wild_column_long_or_short():
    anchors, tags, ranges, wild = _reports(100, 5, np.random.default_rng(9))
    true_m = np.linalg.norm(tags - anchors[wild[:, 0]], axis=1)
    short = ranges.copy()
    short[np.arange(100), wild[:, 0]] = 0.01  # a decoding error reading almost nothing
    assert (true_m > 11.0).sum() > 20
    for r in (ranges, short[true_m > 11.0]):
        wild_cols = wild[:, 0] if r is ranges else wild[true_m > 11.0, 0]
        n = len(r)
        consensus = consistent_ranges(anchors, r, tag_height_m=1.0)
        expected = np.ones((n, 5), dtype=bool)
        expected[np.arange(n), wild_cols] = False
        np.testing.assert_array_equal(consensus.used_mask, expected)
        assert not consensus.inconsistent.any()


def test_three_ranges_with_a_wild_one_are_inconsistent():
    anchors, _, ranges, _ = _reports(30, 3, np.random.default_rng(2))
    consensus = consistent_ranges(anchors, ranges, tag_height_m=1.0)
    assert consensus.inconsistent.all()
