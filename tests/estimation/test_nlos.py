import csv
from pathlib import Path

import numpy as np
import pytest

from app.estimation import (
    DEFAULT_POWER_THRESHOLD_DB,
    SolveStatus,
    locate_uwb,
    nlos_from_power,
    nlos_from_residuals,
)
from tests.estimation.factories import ROOM_ANCHORS_M, noisy_ranges, tags_in_room

KOLAKOWSKI = Path("/work/shared/datasets/uwb-kolakowski-2018/ranges.csv")
SIX = ROOM_ANCHORS_M[:6]


def _biased_batch(n, *, seed, bias_m=1.0):
    tags = tags_in_room(n, seed=seed)
    ranges = noisy_ranges(SIX, tags, seed=seed + 1)
    bad = np.random.default_rng(seed + 2).integers(0, 6, n)
    ranges[np.arange(n), bad] += bias_m
    return tags, ranges, bad


def test_residual_test_finds_a_single_biased_range_among_six():
    n = 300
    _, ranges, bad = _biased_batch(n, seed=30)
    is_nlos = nlos_from_residuals(SIX, ranges, range_sigma_m=0.05)
    expected = np.zeros_like(is_nlos)
    expected[np.arange(n), bad] = True
    assert np.array_equal(is_nlos, expected)


def test_residual_test_leaves_clean_reports_alone():
    tags = tags_in_room(500, seed=31)
    is_nlos = nlos_from_residuals(SIX, noisy_ranges(SIX, tags, seed=32), range_sigma_m=0.05)
    assert is_nlos.sum() == 0


def test_residual_test_skips_reports_with_too_few_ranges():
    _, ranges, _ = _biased_batch(20, seed=33)
    ranges[:, 3:] = np.nan  # 3 ranges: no redundancy to tell which one is wrong
    assert not nlos_from_residuals(SIX, ranges).any()


def test_power_rule_and_diagnostics_mask():
    rx = np.array([[-80.0, -80.0, np.nan, -80.0]])
    fp = np.array([[-82.0, -90.0, -85.0, np.nan]])
    is_nlos, has = nlos_from_power(rx, fp, threshold_db=4.0)
    assert is_nlos.tolist() == [[False, True, False, False]]
    assert has.tolist() == [[True, True, False, False]]
    with pytest.raises(ValueError, match="Expected"):
        nlos_from_power(rx, fp[:, :3])


def _kolakowski():
    if not KOLAKOWSKI.exists():
        pytest.skip(f"{KOLAKOWSKI} not available")
    with KOLAKOWSKI.open() as fh:
        rows = list(csv.DictReader(fh))
    is_nlos = np.array([r["label"] != "LOS" for r in rows])
    rx = np.array([float(r["rx_power_dbm"]) for r in rows])
    fp = np.array([float(r["fp_power_dbm"]) for r in rows])
    return is_nlos, rx, fp


def test_power_rule_accuracy_on_kolakowski_2018():
    truth, rx, fp = _kolakowski()
    predicted, has = nlos_from_power(rx[None], fp[None])
    assert has.all()
    accuracy = np.mean(predicted[0] == truth)
    assert accuracy >= 0.80, accuracy
    assert accuracy > truth.mean() + 0.05  # clearly better than "always NLOS"


def test_default_threshold_is_near_the_best_on_kolakowski_2018():
    truth, rx, fp = _kolakowski()
    grid = np.arange(1.0, 10.01, 0.25)
    acc = np.array([np.mean(((rx - fp) > t) == truth) for t in grid])
    at_default = np.mean(((rx - fp) > DEFAULT_POWER_THRESHOLD_DB) == truth)
    assert at_default >= acc.max() - 0.02


def test_locate_uwb_drops_power_flagged_ranges():
    n = 200
    tags, ranges, bad = _biased_batch(n, seed=34)
    rx = np.full_like(ranges, -80.0)
    fp = np.full_like(ranges, -81.0)
    fp[np.arange(n), bad] = -95.0  # weak first path on the biased link
    fix = locate_uwb(SIX, ranges, rx_power_dbm=rx, fp_power_dbm=fp)
    assert fix.los_only.all()
    assert not fix.used_mask[np.arange(n), bad].any()
    assert fix.nlos_mask.sum() == n
    err = np.linalg.norm(fix.solution.position_m[:, :2] - tags[:, :2], axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.06


def test_locate_uwb_uses_residuals_without_diagnostics():
    n = 200
    tags, ranges, bad = _biased_batch(n, seed=35)
    fix = locate_uwb(SIX, ranges)
    assert fix.nlos_mask[np.arange(n), bad].all()
    err = np.linalg.norm(fix.solution.position_m[:, :2] - tags[:, :2], axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.06


def test_locate_uwb_falls_back_to_down_weighted_nlos_when_fewer_than_three_los():
    tags = tags_in_room(5, seed=36)
    ranges = noisy_ranges(SIX, tags, seed=37)
    ranges[:, 4:] = np.nan  # 4 ranges left
    rx = np.full_like(ranges, -80.0)
    fp = np.full_like(ranges, -81.0)
    fp[:, [0, 1]] = -95.0  # two NLOS -> 2 LOS only
    fix = locate_uwb(SIX, ranges, rx_power_dbm=rx, fp_power_dbm=fp, nlos_weight=0.1)
    assert not fix.los_only.any()
    assert fix.used_mask[:, :4].all() and fix.used_mask[:, 4:].sum() == 0
    assert fix.nlos_mask[:, :2].all() and not fix.nlos_mask[:, 2:].any()
    assert np.all(fix.solution.status == SolveStatus.OK)
    err = np.linalg.norm(fix.solution.position_m[:, :2] - tags[:, :2], axis=1)
    assert err.max() < 0.3


def test_locate_uwb_covariance_covers_like_a_gaussian_when_ranges_are_noisier_than_sigma():
    """The solve's a-posteriori factor reaches the screened fixes: ranges 10x noisier than
    range_sigma_m still give a DRMS circle holding ~63 % of the errors (1 - 1/e)."""
    n = 6000
    tags = tags_in_room(n, seed=38)
    ranges = noisy_ranges(SIX, tags, sigma_m=0.35, seed=39)
    bad = np.random.default_rng(40).integers(0, 6, n)
    ranges[np.arange(n), bad] += 1.0
    rx = np.full_like(ranges, -80.0)
    fp = np.full_like(ranges, -81.0)
    fp[np.arange(n), bad] = -95.0
    fix = locate_uwb(SIX, ranges, rx_power_dbm=rx, fp_power_dbm=fp, range_sigma_m=0.035)
    sol = fix.solution
    assert fix.los_only.all() and sol.ok.mean() > 0.99
    assert np.median(sol.variance_factor[sol.ok]) > 50
    err = np.linalg.norm(sol.position_m[:, :2] - tags[:, :2], axis=1)
    assert 0.60 <= np.mean(err[sol.ok] <= sol.accuracy_m[sol.ok]) <= 0.67


def test_locate_uwb_fallback_covariance_grows_with_the_down_weighted_nlos_bias():
    tags = tags_in_room(300, seed=41)
    ranges = noisy_ranges(SIX, tags, seed=42)
    ranges[:, 4:] = np.nan  # 4 ranges, 2 of them NLOS: the weighted fallback
    rx = np.full_like(ranges, -80.0)
    fp = np.full_like(ranges, -81.0)
    fp[:, [0, 1]] = -95.0
    clean = locate_uwb(SIX, ranges, rx_power_dbm=rx, fp_power_dbm=fp, range_sigma_m=0.035)
    biased_ranges = ranges.copy()
    biased_ranges[:, [0, 1]] += [1.5, 0.3]  # NLOS, biased long and unequally
    biased = locate_uwb(SIX, biased_ranges, rx_power_dbm=rx, fp_power_dbm=fp, range_sigma_m=0.035)
    assert not biased.los_only.any()
    assert np.median(clean.solution.variance_factor) < 1.5
    assert np.median(biased.solution.variance_factor) > 10
    err = np.linalg.norm(biased.solution.position_m[:, :2] - tags[:, :2], axis=1)
    unscaled = biased.solution.accuracy_m / np.sqrt(biased.solution.variance_factor)
    assert np.mean(err <= biased.solution.accuracy_m) > np.mean(err <= unscaled) + 0.3


@pytest.mark.parametrize("heights", ["known", "uncertain"])
def test_a_clean_report_costs_one_solve_and_a_screened_one_is_solved_again(monkeypatch, heights):
    """The fit of every range serves the consensus check, the residual screen's first fit and
    the final fix of a report where nothing is dropped; a report with a dropped range is
    solved again without it, as it was before the shortcut (the final solve on its LOS
    ranges alone)."""
    import app.estimation.nlos as nlos_module
    from app.estimation.trilateration import solve_ranges

    spread = None if heights == "known" else np.full(40, 0.3)
    dimension = "2d" if spread is None else "auto"
    tags = tags_in_room(40, seed=40)
    clean = noisy_ranges(SIX, tags, seed=41)
    calls = []

    def counted(*args, **kwargs):
        calls.append(np.shape(args[1])[0])
        return solve_ranges(*args, **kwargs)

    monkeypatch.setattr(nlos_module, "solve_ranges", counted)
    fix = locate_uwb(SIX, clean, tag_height_m=1.0, tag_height_sigma_m=spread, dimension=dimension)
    assert calls == [40]  # the residual screen found nothing: no leave-one-out round either
    alone = solve_ranges(SIX, clean, tag_height_m=1.0, tag_height_sigma_m=spread, dimension=dimension)
    np.testing.assert_array_equal(fix.solution.position_m, alone.position_m)
    np.testing.assert_array_equal(fix.solution.covariance_m2, alone.covariance_m2)

    biased = clean.copy()
    biased[:5, 2] += 1.5  # five reports with one NLOS range, no diagnostics
    calls.clear()
    fix = locate_uwb(SIX, biased, tag_height_m=1.0, tag_height_sigma_m=spread, dimension=dimension)
    assert fix.nlos_mask[:5, 2].all() and not fix.nlos_mask[5:].any()
    assert calls[-1] == 5  # only the screened reports are solved again
    without = solve_ranges(SIX, np.where(fix.nlos_mask, np.nan, biased)[:5], tag_height_m=1.0,
                           tag_height_sigma_m=None if spread is None else spread[:5], dimension=dimension)
    np.testing.assert_array_equal(fix.solution.position_m[:5], without.position_m)
    np.testing.assert_array_equal(fix.solution.position_m[5:], alone.position_m[5:])
