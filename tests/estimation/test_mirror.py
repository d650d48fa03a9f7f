"""Mirror geometry (issue 10 item 3): anchors nearly on one line in plan."""

import numpy as np
import pytest

from app.estimation.contract import RangeBatch, SolveStatus, Survey
from app.estimation.methods import build
from app.estimation.mirror import check_mirror
from app.estimation.tracking import PositionTracker
from app.estimation.trilateration import _spread_ratio, solve_ranges

# 4 anchors along y = 4 m, 0.25 m either side: spread ratio ~0.026 (the degenerate test
# fires below 1e-3 only).
LINE = np.array([[2, 3.75, 2.5], [11, 4.25, 2.5], [19, 3.75, 2.5], [28, 4.25, 2.5]], float)
ROOM = np.array([[0, 0, 2.5], [30, 0, 2.5], [30, 8, 2.5], [0, 8, 2.5]], float)


def _reports(anchors, n, rng, sigma=0.035):
    tags = np.column_stack([rng.uniform(1, 29, n), rng.uniform(0.5, 7.5, n), np.ones(n)])
    ranges = np.linalg.norm(tags[:, None] - anchors[None], axis=2) + rng.normal(0, sigma, (n, len(anchors)))
    return tags, ranges


def test_the_geometry_is_not_called_degenerate():
    ratio = _spread_ratio(LINE[:, :2], np.ones((1, 4), dtype=bool))[0]
    assert 0.02 < ratio < 0.03


@pytest.mark.parametrize("name", ["uwb", "lss"])
def test_mirror_fixes_are_flagged_and_covered(name):
    tags, ranges = _reports(LINE, 1000, np.random.default_rng(1))
    est = build(name, {}).fit(Survey(anchor_positions_m=LINE)).predict(RangeBatch.of(ranges, tag_height_m=1.0))
    ok = est.status == SolveStatus.OK
    assert ok.mean() > 0.95  # tags within ~0.5 m of the line may not converge (as before)
    error = np.linalg.norm(est.position_m[:, :2] - tags[:, :2], axis=1)
    far = ok & (error > 1.0)
    assert far.sum() >= 10  # the mirror side is taken: the case exists
    flagged = est.quality["mirror_ambiguous"].astype(bool)
    assert flagged[far].mean() >= 0.7
    assert (error <= est.accuracy_m)[far].mean() >= 0.7  # before: none of them
    # A flagged fix names the other branch, across the line from it.
    flagged &= ok
    other_y = est.quality["mirror_y_m"][flagged]
    assert np.all((other_y - 4.0) * (est.position_m[flagged, 1] - 4.0) < 0.5)


def test_well_spread_anchors_are_never_flagged():
    tags, ranges = _reports(ROOM, 300, np.random.default_rng(2))
    est = build("uwb", {}).fit(Survey(anchor_positions_m=ROOM)).predict(RangeBatch.of(ranges, tag_height_m=1.0))
    assert not est.quality["mirror_ambiguous"].astype(bool).any()
    assert np.isnan(est.quality["mirror_x_m"]).all()


def test_the_better_branch_is_the_fix():
    """Started on the wrong side, the check moves a fix to the branch with the smaller
    residuals when the data decide."""
    tag = np.array([[15.0, 7.0, 1.0]])
    ranges = np.linalg.norm(tag[:, None] - LINE[None], axis=2)
    wrong = tag.copy()
    wrong[0, 1] = 1.0
    sol = solve_ranges(LINE, ranges, tag_height_m=1.0, dimension="2d", initial_position_m=wrong)
    assert sol.position_m[0, 1] < 4.0  # the solver stayed on the wrong side
    check = check_mirror(LINE, ranges, np.ones_like(ranges), sol, tag_height_m=np.ones(1), range_sigma_m=0.001)
    assert check.solution.position_m[0, :2] == pytest.approx(tag[0, :2], abs=1e-3)
    assert not check.ambiguous[0]


def test_a_running_track_takes_the_branch_it_agrees_with():
    tracker = PositionTracker()
    R = np.eye(2)[None] * 0.01
    for k in range(5):  # a track along y = 6
        tracker.update(["t"], [float(k)], np.array([[10.0 + 0.5 * k, 6.0]]), R)
    wide = np.array([[[0.5, 0.0], [0.0, 16.0]]])
    out = tracker.update_mixed(["t"], [5.0], np.array([False]), z_m=np.array([[12.5, 2.0]]), R_m2=wide,
                               anchor_positions_m=np.zeros((1, 3)), ranges_m=np.zeros(1), range_sigma_m=1.0,
                               alternative_z_m=np.array([[12.5, 6.0]]), branch_R_m2=R)
    assert out.branch[0] == 2
    assert out.position_m[0] == pytest.approx([12.5, 6.0], abs=0.1)
    assert np.trace(out.covariance_m2[0]) < 0.05
