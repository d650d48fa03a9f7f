"""A site's ranging sigma from its own residuals (issue 10 item 2)."""

import numpy as np
import pytest

from app.estimation.ranging_noise import (MIN_SIGMA_M, RangingNoise, normalised_residuals, redundant_residuals,
                                          robust_sigma, survey_residuals)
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
