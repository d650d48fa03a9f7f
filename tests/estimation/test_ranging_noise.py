"""A site's ranging sigma from its own residuals (issue 10 item 2)."""

import numpy as np
import pytest

from app.estimation.ranging_noise import (MIN_SIGMA_M, RangingNoise, fix_residuals, normalised_residuals,
                                          redundant_residuals, robust_sigma, survey_residuals, trimmed_sigma)
from app.estimation.trilateration import solve_ranges

ANCHORS = np.array([[0, 0, 2.5], [14, 0, 2.5], [14, 9, 2.5], [0, 9, 2.5], [7, 0, 2.5], [7, 9, 2.5]], float)


def _ranges(n, anchors, sigma, rng, *, nlos_share=0.0):
    tags = np.column_stack([rng.uniform(1, 13, n), rng.uniform(1, 8, n), np.ones(n)])
    r = np.linalg.norm(tags[:, None] - anchors[None], axis=2) + rng.normal(0, sigma, (n, len(anchors)))
    r += (rng.random(r.shape) < nlos_share) * rng.uniform(0.5, 2.0, r.shape)
    return tags, r


@pytest.mark.parametrize("n_anchors", [4, 6])
@pytest.mark.parametrize("sigma", [0.03, 0.15])
def test_the_sigma_is_recovered_at_any_redundancy(n_anchors, sigma):
    anchors = ANCHORS[:n_anchors]
    _, r = _ranges(400, anchors, sigma, np.random.default_rng(1))
    z = redundant_residuals(anchors, r, tag_height_m=1.0)
    assert robust_sigma(z) == pytest.approx(sigma, rel=0.08)


def test_without_the_dof_correction_four_ranges_would_read_low():
    anchors = ANCHORS[:4]
    _, r = _ranges(128, anchors, 0.15, np.random.default_rng(2))
    sol = solve_ranges(anchors, r, tag_height_m=1.0, dimension="2d")
    raw = np.linalg.norm(sol.position_m[:, None] - anchors[None], axis=2) - r
    used = np.isfinite(r)
    corrected = normalised_residuals(anchors, r, sol.position_m, used)
    assert robust_sigma(raw) < 0.8 * 0.15  # 2 dof of 4: raw residuals are ~sqrt(1/2) short
    assert robust_sigma(corrected) == pytest.approx(0.15, rel=0.1)


def test_a_minority_of_nlos_ranges_barely_moves_it():
    _, r = _ranges(400, ANCHORS, 0.10, np.random.default_rng(3), nlos_share=0.08)
    assert robust_sigma(redundant_residuals(ANCHORS, r, tag_height_m=1.0)) == pytest.approx(0.10, rel=0.2)


def test_powers_exclude_ranges_and_three_ranges_give_nothing():
    _, r = _ranges(50, ANCHORS, 0.1, np.random.default_rng(4))
    exclude = np.zeros(r.shape, dtype=bool)
    exclude[:, :3] = True  # 3 left: no redundancy beyond one dof
    assert redundant_residuals(ANCHORS, r, tag_height_m=1.0, exclude=exclude).size == 0


def test_the_pool_waits_for_enough_residuals_then_follows_them():
    noise = RangingNoise(min_residuals=60)
    assert noise.estimate().sigma_m is None and noise.estimate().source is None
    rng = np.random.default_rng(5)
    noise.prior(rng.normal(0, 0.2, 200))
    assert noise.estimate().source == "survey" and noise.estimate().sigma_m == pytest.approx(0.2, rel=0.15)
    noise.add(rng.normal(0, 0.1, 500))
    est = noise.estimate()
    assert est.source == "residuals" and est.n_residuals == 500 and est.sigma_m == pytest.approx(0.1, rel=0.1)
    noise.add(np.zeros(5000))  # a noiseless simulation: floored
    assert noise.estimate().sigma_m == MIN_SIGMA_M


def test_survey_residuals_are_errors_against_the_truth():
    tags, r = _ranges(100, ANCHORS, 0.12, np.random.default_rng(6))
    e = survey_residuals(ANCHORS, r, tags)
    assert robust_sigma(e) == pytest.approx(0.12, rel=0.1)


def _screened_fixes(anchors, r, sigma_assumed):
    """``locate_uwb``'s fixes at ``sigma_assumed`` (no diagnostics: the residual screen
    decides) and what ``fix_residuals`` is given: the ranges each fit used, all measured."""
    from app.estimation.nlos import locate_uwb

    fix = locate_uwb(anchors, r, tag_height_m=1.0, range_sigma_m=sigma_assumed, dimension="2d")
    fitted = fix.used_mask & ~fix.nlos_mask
    return fix.solution.position_m, fitted, np.isfinite(r)


@pytest.mark.parametrize("n_anchors", [4, 6])
@pytest.mark.parametrize("sigma", [0.03, 0.15])
def test_the_fixes_own_residuals_give_the_sigma(n_anchors, sigma):
    anchors = ANCHORS[:n_anchors]
    _, r = _ranges(600, anchors, sigma, np.random.default_rng(11))
    position, fitted, candidates = _screened_fixes(anchors, r, sigma)
    z = fix_residuals(anchors, r, position, fitted, candidates)
    assert trimmed_sigma(z) == pytest.approx(sigma, rel=0.08)


@pytest.mark.parametrize("n_anchors", [4, 5, 6])
def test_a_screen_at_too_low_a_sigma_is_corrected_block_by_block(n_anchors):
    """Fixes screened at 3 cm on 15 cm hardware drop good ranges, and their residuals read
    low; the next block, screened at that figure (as the engine does block by block), is
    within 8 % of the truth. The dropped ranges' prediction residuals make the first block's
    figure the closer one (the fitted ranges alone read lower still)."""
    anchors = ANCHORS[:n_anchors]
    _, r = _ranges(800, anchors, 0.15, np.random.default_rng(12))
    position, fitted, candidates = _screened_fixes(anchors, r, 0.03)
    assert (fitted.sum(axis=1) < n_anchors).mean() > 0.3  # the screen did drop ranges
    first = trimmed_sigma(fix_residuals(anchors, r, position, fitted, candidates))
    assert 0.03 < first < 0.15
    assert first > 1.15 * trimmed_sigma(fix_residuals(anchors, r, position, fitted, fitted))
    position, fitted, candidates = _screened_fixes(anchors, r, first)
    assert trimmed_sigma(fix_residuals(anchors, r, position, fitted, candidates)) == pytest.approx(0.15, rel=0.08)


def test_a_left_out_range_has_the_prediction_residual_variance():
    """``r / sqrt(1 + h)`` of a range outside the fit has standard deviation sigma (and a
    plain residual would not: h is large where the geometry extrapolates)."""
    anchors = ANCHORS[:5]
    tags, r = _ranges(3000, anchors, 0.1, np.random.default_rng(13))
    used = np.ones(r.shape, dtype=bool)
    used[:, 4] = False  # the fits use the first 4
    sol = solve_ranges(anchors, np.where(used, r, np.nan), tag_height_m=1.0, dimension="2d")
    z = normalised_residuals(anchors, r, sol.position_m, used, left_out=~used)
    assert np.isnan(z[:, :4]).sum() == 0 and np.std(z[:, 4]) == pytest.approx(0.1, rel=0.05)
    raw = np.linalg.norm(sol.position_m - anchors[4], axis=1) - r[:, 4]
    assert np.std(raw) > 1.05 * 0.1


def test_the_trimmed_sigma_is_the_mad_on_gaussian_residuals_and_drops_far_outliers():
    rng = np.random.default_rng(14)
    z = rng.normal(0, 0.1, 20000)
    assert trimmed_sigma(z) == pytest.approx(robust_sigma(z), rel=0.01)
    dirty = np.concatenate([z, rng.uniform(1.0, 3.0, 1700)])  # 8 % far NLOS excess
    assert robust_sigma(dirty) > 1.07 * 0.1
    assert trimmed_sigma(dirty) == pytest.approx(0.1, rel=0.02)
    assert np.isnan(trimmed_sigma(np.array([np.nan])))


def test_blocks_are_counted_in_reports_whatever_the_segments():
    """The same reports taken in any segment sizes give the same estimate before each report."""
    rng = np.random.default_rng(15)
    z_per_report = [rng.normal(0, 0.1, 6) for _ in range(300)]

    def run(sizes):
        noise = RangingNoise(min_residuals=40, block_sizes=(8, 16, 32))
        before, k, s = [], 0, 0
        while k < 300:
            count, sigma = noise.segment(min(sizes[s % len(sizes)], 300 - k))
            before += [sigma] * count
            noise.take(count, residuals=np.concatenate(z_per_report[k:k + count]))
            k, s = k + count, s + 1
        return before

    one = run([1])
    assert run([7]) == run([300]) == run([5, 64, 1]) == one
    assert one[:8] == [None] * 8 and one[8] is not None and one[8] != one[24]


def test_reports_without_screened_fixes_are_fitted_when_their_block_is_complete():
    _, r = _ranges(64, ANCHORS, 0.1, np.random.default_rng(16))
    noise = RangingNoise(min_residuals=40, block_sizes=(32,))
    noise.take(20, anchor_positions_m=ANCHORS, ranges_m=r[:20], tag_height_m=np.ones(20))
    assert noise.estimate().n_residuals == 0
    noise.take(12, anchor_positions_m=ANCHORS, ranges_m=r[20:32], tag_height_m=np.ones(12))
    est = noise.estimate()
    assert est.source == "residuals" and est.sigma_m == pytest.approx(0.1, rel=0.2)
