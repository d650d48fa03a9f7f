"""The site's own rx - fp threshold (app/estimation/nlos_calibration.py), on simulated
sites built for it (app/simulation/nlos_sites.py): radios that shift or scale the gap,
sites with one population only."""

from __future__ import annotations

import numpy as np
import pytest

from app.estimation.nlos import DEFAULT_POWER_THRESHOLD_DB
from app.estimation.nlos_calibration import PowerThresholdCalibration, fit_power_threshold
from app.simulation.channel import UwbChannel
from app.simulation.nlos_sites import ENVIRONMENTS, RADIOS, apply_radio, simulate_site


def gap(site):
    return site.rx_power_dbm - site.fp_power_dbm


def accuracy(gap_db, nlos, threshold_db):
    return float(((gap_db > threshold_db) == nlos).mean())


@pytest.mark.parametrize("environment", sorted(ENVIRONMENTS))
def test_a_radio_offset_by_3_db_fails_the_fixed_rule_and_the_fitted_threshold_holds(environment):
    seen = simulate_site(environment, "offset_3db", seed=1)   # what the site ranged before, unlabelled
    test = simulate_site(environment, "offset_3db", seed=2)   # fresh tag points
    fit = fit_power_threshold(gap(seen))
    assert fit.adapted and fit.reason == "fitted"
    rule = accuracy(gap(test), test.nlos, DEFAULT_POWER_THRESHOLD_DB)
    adaptive = accuracy(gap(test), test.nlos, fit.threshold_db)
    assert rule < 0.84, rule
    assert adaptive >= 0.90, adaptive
    # The LOS peak moved with the radio: its fitted centre sits near the true LOS median.
    assert abs(fit.los_mean_db - np.median(gap(seen)[~seen.nlos])) < 0.6


@pytest.mark.parametrize("radio", sorted(RADIOS))
def test_the_fitted_threshold_is_never_far_worse_than_the_rule_on_the_factory_hall(radio):
    seen, test = simulate_site("factory_hall", radio, seed=3), simulate_site("factory_hall", radio, seed=4)
    fit = fit_power_threshold(gap(seen))
    assert accuracy(gap(test), test.nlos, fit.threshold_db) >= accuracy(gap(test), test.nlos, 4.0) - 0.02


def all_los_gaps(radio: str, *, seed: int = 0) -> np.ndarray:
    """An open hall: no wall, every link LOS."""
    env = ENVIRONMENTS["factory_hall"]
    rng = np.random.default_rng(seed)
    tags = np.column_stack([rng.uniform(0, 40, 400), rng.uniform(0, 25, 400), np.ones(400)])
    obs = UwbChannel(**RADIOS[radio]).simulate(tags, np.asarray(env.anchors_m), None, rng=rng)
    assert not obs.is_nlos.any()
    g = obs.rx_power_dbm - obs.fp_power_dbm
    return g[np.isfinite(g)]


def test_a_unimodal_all_los_site_gets_no_flood_of_false_nlos():
    g = all_los_gaps("dw1000")
    fit = fit_power_threshold(g)
    assert not fit.adapted and fit.reason in ("unimodal", "not_separated", "share")
    assert fit.threshold_db == DEFAULT_POWER_THRESHOLD_DB
    assert (g > fit.threshold_db).mean() < 0.02


def test_a_unimodal_site_keeps_the_rule_whatever_the_radio():
    # No second mode to find: the fixed rule, never a split of the one peak. (With an offset
    # radio the rule itself then calls most of the peak NLOS: README, "where it loses".)
    for radio in RADIOS:
        fit = fit_power_threshold(all_los_gaps(radio, seed=5))
        assert not fit.adapted, (radio, fit)


def test_a_gaussian_peak_alone_is_unimodal_and_noise_does_not_make_a_second_mode():
    rng = np.random.default_rng(9)
    for mu, sd in ((2.0, 0.8), (5.0, 0.8), (3.0, 2.0)):
        fit = fit_power_threshold(rng.normal(mu, sd, 3000))
        assert not fit.adapted and fit.reason == "unimodal", (mu, sd, fit)


def test_too_few_ranges_and_nan_fall_back_to_the_rule():
    g = np.full((10, 4), np.nan)
    g[:3] = 2.0
    fit = fit_power_threshold(g, fallback_db=4.5)
    assert (fit.threshold_db, fit.adapted, fit.reason, fit.n) == (4.5, False, "too_few", 12)
    with pytest.raises(ValueError, match="Expected a finite fallback_db"):
        fit_power_threshold(g, fallback_db=np.nan)


def test_the_fit_ignores_nan_and_shape():
    site = simulate_site("office", "gain_1.4", seed=6)
    g = gap(site)
    with_nan = np.concatenate([g, np.full(50, np.nan)]).reshape(-1, 2) if (g.size + 50) % 2 == 0 else \
        np.concatenate([g, np.full(51, np.nan)]).reshape(-1, 2)
    assert fit_power_threshold(with_nan).threshold_db == pytest.approx(fit_power_threshold(g).threshold_db)


def test_the_real_flat_through_another_radio_keeps_its_balanced_accuracy():
    """Kolakowski's real powers as a +3 dB radio would report them: the rule calls nearly
    every range NLOS (balanced accuracy ~0.5); the site's own fit recovers LOS ranges."""
    from tests.estimation.test_los_classifiers import RANGES, datasets_dir

    path = datasets_dir() / RANGES
    if not path.is_file():
        pytest.skip(f"real data set not found: {path}")
    from app.datasets.kolakowski import load_ranges

    r = load_ranges(path)
    rx, fp = apply_radio(r["rx_power_dbm"], r["fp_power_dbm"], "offset_3db", rng=np.random.default_rng(7))
    g, y = rx - fp, r["nlos"]

    def balanced(pred):
        return 0.5 * (pred[y].mean() + (~pred[~y]).mean())

    fit = fit_power_threshold(g)
    assert fit.adapted
    assert balanced(g > 4.0) < 0.55
    assert balanced(g > fit.threshold_db) > 0.70


# ------------------------------------------------------------------ the site's running fit


def reports_of(site) -> np.ndarray:
    obs = site.observation
    return obs.rx_power_dbm - obs.fp_power_dbm


def test_the_running_fit_starts_at_the_rule_and_adapts_after_its_first_blocks():
    g = reports_of(simulate_site("factory_hall", "offset_3db", n_points=600, seed=7))
    cal = PowerThresholdCalibration()
    thresholds = cal.feed(g)
    assert (thresholds[:64] == DEFAULT_POWER_THRESHOLD_DB).all()
    assert cal.fit_.adapted
    assert thresholds[-1] > 8.0  # the hall's LOS gap with the offset radio sits near 6 dB


def test_the_running_fit_gives_the_same_thresholds_in_any_batch_size():
    g = reports_of(simulate_site("office", "offset_3db", n_points=700, seed=8))
    whole = PowerThresholdCalibration().feed(g)
    cal = PowerThresholdCalibration()
    pieces = np.concatenate([cal.feed(g[i:i + 37]) for i in range(0, g.shape[0], 37)])
    np.testing.assert_array_equal(whole, pieces)


# ------------------------------------------------------------ diagnostics on the site's scale


def test_diagnostics_normalised_per_site_carry_a_model_to_another_radio_and_raw_ones_do_not():
    from sklearn.linear_model import LogisticRegression

    from app.estimation.nlos_calibration import SiteNormalisation

    train = simulate_site("flat", "dw1000", seed=10)
    other = simulate_site("flat", "gain_1.4", seed=11)  # +6 dB transmit power, gap x1.4 - 1 dB

    def scaled(site):
        return SiteNormalisation.fit(site.rx_power_dbm, site.fp_power_dbm, site.distance_m).features(
            site.rx_power_dbm, site.fp_power_dbm, site.distance_m)

    def raw(site):
        return np.column_stack([site.rx_power_dbm, site.fp_power_dbm, site.distance_m])

    for features, expect_ok in ((scaled, True), (raw, False)):
        model = LogisticRegression(class_weight="balanced", max_iter=1000).fit(features(train), train.nlos)
        acc = float((model.predict(features(other)) == other.nlos).mean())
        assert (acc >= 0.93) == expect_ok, (features.__name__, acc)


def test_site_normalisation_reads_the_site_path_loss_and_refuses_mismatched_shapes():
    from app.estimation.nlos_calibration import SiteNormalisation

    site = simulate_site("factory_hall", "noisy_fp", seed=12)  # rx 5 dB low: a weaker antenna
    norm = SiteNormalisation.fit(site.rx_power_dbm, site.fp_power_dbm, site.distance_m)
    ch = ENVIRONMENTS["factory_hall"].channel
    assert norm.rx_at_1m_dbm == pytest.approx(ch.rx_power_1m_dbm - 5.0, abs=1.5)
    assert norm.rx_slope_db == pytest.approx(-10 * ch.path_loss_exponent, abs=3.0)
    f = norm.features(site.rx_power_dbm[:5], site.fp_power_dbm[:5], site.distance_m[:5])
    assert f.shape == (5, 2)
    with pytest.raises(ValueError, match="one shape"):
        SiteNormalisation.fit(site.rx_power_dbm, site.fp_power_dbm[:-1], site.distance_m)


def test_the_shipped_site_model_round_trips_and_holds_on_an_offset_radio_site():
    from app.estimation.nlos_calibration import SiteDiagnosticsClassifier, SiteNormalisation, SiteScaleCalibration

    clf = SiteDiagnosticsClassifier.default()
    again = SiteDiagnosticsClassifier.from_dict(clf.to_dict())
    seen, test = simulate_site("office", "offset_3db", seed=13), simulate_site("office", "offset_3db", seed=14)
    scale = SiteNormalisation.fit(seen.rx_power_dbm, seen.fp_power_dbm, seen.distance_m)
    x = scale.features(test.rx_power_dbm, test.fp_power_dbm, test.distance_m)
    np.testing.assert_array_equal(clf.predict_proba(x), again.predict_proba(x))
    assert ((clf.predict_proba(x) >= 0.5) == test.nlos).mean() >= 0.90
    with pytest.raises(ValueError, match="features"):
        SiteDiagnosticsClassifier.from_dict({**clf.to_dict(), "features": ["rx_power_dbm", "fp_power_dbm"]})
    # The running scale: None for the first block, then fitted; the same in any batch size.
    obs = test.observation
    whole = SiteScaleCalibration().feed(obs.rx_power_dbm, obs.fp_power_dbm, obs.ranges_m)
    assert whole[0][2] is None and whole[-1][2] is not None
    cal = SiteScaleCalibration()
    pieces = [seg for i in range(0, obs.ranges_m.shape[0], 50)
              for seg in cal.feed(obs.rx_power_dbm[i:i + 50], obs.fp_power_dbm[i:i + 50], obs.ranges_m[i:i + 50])]
    assert pieces[-1][2] == whole[-1][2]
