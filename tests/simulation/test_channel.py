"""UWB and WiFi channel models."""

import numpy as np
import pytest

from app.simulation.channel import UwbChannel, WifiChannel, walls_array

ANCHOR = np.array([[0.0, 0.0, 2.0]])


def _tags_at(x: float, n: int) -> np.ndarray:
    return np.tile([[x, 0.0, 2.0]], (n, 1))  # same height as the anchor: range = x


def _wall_stack(k: int) -> np.ndarray:
    """k parallel walls crossing the x axis between 1 and 4 m."""
    return np.array([[[1.0 + 0.5 * i, -5.0], [1.0 + 0.5 * i, 5.0]] for i in range(k)]).reshape(-1, 2, 2)


def test_los_noise_is_unbiased_with_dw1000_sigma():
    ch = UwbChannel(dropout_prob=0.0)
    obs = ch.simulate(_tags_at(5.0, 40_000), ANCHOR, None, rng=np.random.default_rng(1))
    err = obs.ranges_m[:, 0] - 5.0
    assert not obs.is_nlos.any()
    assert abs(err.mean()) < 0.002
    assert err.std() == pytest.approx(0.035, rel=0.03)


def test_nlos_bias_is_positive_and_grows_with_walls():
    ch = UwbChannel(dropout_prob=0.0)
    biases = []
    for k in (0, 1, 2, 3):
        obs = ch.simulate(_tags_at(5.0, 5_000), ANCHOR, _wall_stack(k), rng=np.random.default_rng(k))
        assert (obs.walls_crossed == k).all()
        assert (obs.is_nlos == (k > 0)).all()
        biases.append(np.nanmean(obs.ranges_m - 5.0))
    assert biases[1] > 0.15
    assert all(b2 > b1 + 0.1 for b1, b2 in zip(biases, biases[1:]))


def test_dropout_beyond_range_and_behind_too_many_walls():
    ch = UwbChannel(dropout_prob=0.0, max_range_m=30.0, max_walls=3)
    far = ch.simulate(_tags_at(31.0, 10), ANCHOR, None, rng=np.random.default_rng(0))
    assert np.isnan(far.ranges_m).all() and np.isnan(far.rx_power_dbm).all()
    near = ch.simulate(_tags_at(29.0, 10), ANCHOR, None, rng=np.random.default_rng(0))
    assert np.isfinite(near.ranges_m).all()
    walled = ch.simulate(_tags_at(5.0, 10), ANCHOR, _wall_stack(4), rng=np.random.default_rng(0))
    assert np.isnan(walled.ranges_m).all()


def test_random_dropout_rate():
    obs = UwbChannel(dropout_prob=0.02).simulate(_tags_at(3.0, 20_000), ANCHOR, None,
                                                 rng=np.random.default_rng(2))
    assert np.isnan(obs.ranges_m).mean() == pytest.approx(0.02, abs=0.005)


def test_power_gap_separates_los_from_nlos():
    ch = UwbChannel(dropout_prob=0.0)
    rng = np.random.default_rng(3)
    los = ch.simulate(_tags_at(4.0, 2_000), ANCHOR, None, rng=rng)
    nlos = ch.simulate(_tags_at(4.0, 2_000), ANCHOR, _wall_stack(1), rng=rng)
    gap_los = (los.rx_power_dbm - los.fp_power_dbm).ravel()
    gap_nlos = (nlos.rx_power_dbm - nlos.fp_power_dbm).ravel()
    assert 1.0 < np.median(gap_los) < 3.0
    assert 5.0 < np.median(gap_nlos) < 15.0
    correct = np.concatenate([gap_los <= 4.0, gap_nlos > 4.0]).mean()
    assert correct > 0.85
    assert -95.0 < np.median(los.rx_power_dbm) < -78.0
    assert np.median(nlos.rx_power_dbm) < np.median(los.rx_power_dbm)


def test_power_falls_with_log_distance():
    ch = UwbChannel(dropout_prob=0.0, power_sigma_db=0.0)
    obs = ch.simulate(np.array([[1.0, 0, 2.0], [10.0, 0, 2.0]]), ANCHOR, None, rng=np.random.default_rng(0))
    assert obs.rx_power_dbm[0, 0] - obs.rx_power_dbm[1, 0] == pytest.approx(10 * ch.path_loss_exponent)


def test_uwb_is_deterministic_given_a_seed():
    tags = np.random.default_rng(9).uniform(0, 10, (50, 3))
    anchors = np.array([[0, 0, 2.0], [10, 0, 2.0], [5, 8, 2.0]])
    walls = _wall_stack(2)
    a = UwbChannel().simulate(tags, anchors, walls, rng=np.random.default_rng(5))
    b = UwbChannel().simulate(tags, anchors, walls, rng=np.random.default_rng(5))
    c = UwbChannel().simulate(tags, anchors, walls, rng=np.random.default_rng(6))
    np.testing.assert_array_equal(a.ranges_m, b.ranges_m)
    np.testing.assert_array_equal(a.fp_power_dbm, b.fp_power_dbm)
    assert not np.array_equal(a.ranges_m, c.ranges_m, equal_nan=True)


def test_uwb_rejects_bad_shapes():
    with pytest.raises(ValueError, match="tag_positions_m"):
        UwbChannel().simulate(np.zeros((3, 4)), ANCHOR, None, rng=np.random.default_rng(0))


def test_wifi_path_loss_walls_floor_and_device_offset():
    ch = WifiChannel(shadowing_sigma_db=0.0, scan_sigma_db=0.0)
    ap = np.array([[0.0, 0.0, 1.0]])
    pos = np.array([[1.0, 0.0, 1.0], [10.0, 0.0, 1.0], [1000.0, 0.0, 1.0]])
    rss = ch.simulate(pos, ap, None, rng=np.random.default_rng(0))[:, 0]
    assert rss[0] == pytest.approx(-40.0)
    assert rss[1] == pytest.approx(-40.0 - 10 * ch.path_loss_exponent)
    assert np.isnan(rss[2])  # below the -100 dBm floor
    walls = [{"from": [5.0, -1.0], "to": [5.0, 1.0], "attenuation_db": 7.0}]
    walled = ch.simulate(pos[:2], ap, walls, rng=np.random.default_rng(0))[:, 0]
    assert walled[1] == pytest.approx(rss[1] - 7.0)
    shifted = ch.simulate(pos[:2], ap, None, rng=np.random.default_rng(0), device_offset_db=-4.0)[:, 0]
    np.testing.assert_allclose(shifted, rss[:2] - 4.0)


def test_wifi_shadowing_is_static_in_space_and_spread_as_asked():
    ch = WifiChannel(scan_sigma_db=0.0, device_offset_sigma_db=0.0)
    pos = np.random.default_rng(0).uniform(0, 50, (4000, 2))
    field = ch.static_shadowing_db(pos, 3)
    assert field.std() == pytest.approx(4.0, rel=0.2)
    np.testing.assert_array_equal(field, ch.static_shadowing_db(pos, 3))
    ap = np.array([[25.0, 25.0, 2.5]])
    a = ch.simulate(pos[:10], ap, None, rng=np.random.default_rng(1))
    b = ch.simulate(pos[:10], ap, None, rng=np.random.default_rng(2))
    np.testing.assert_allclose(a, b)  # no per-scan noise: same place, same reading


def test_wifi_clip_and_seeded_noise():
    ch = WifiChannel()
    pos = np.random.default_rng(0).uniform(0, 30, (200, 3))
    aps = np.array([[0.0, 0.0, 2.5], [30.0, 30.0, 2.5]])
    a = ch.simulate(pos, aps, None, rng=np.random.default_rng(4))
    b = ch.simulate(pos, aps, None, rng=np.random.default_rng(4))
    np.testing.assert_array_equal(a, b)
    heard = a[np.isfinite(a)]
    assert heard.max() <= 0.0 and heard.min() >= -100.0


def test_walls_array_reads_deployment_walls():
    segs, att = walls_array([{"from": [0, 0], "to": [1, 0]}, {"from": [0, 1], "to": [1, 1], "attenuation_db": 9}])
    assert segs.shape == (2, 2, 2)
    np.testing.assert_array_equal(att, [5.0, 9.0])


def test_offline_modules_import_numpy_only():
    import subprocess
    import sys

    code = ("import sys, app.simulation.channel, app.simulation.scenarios, app.simulation.walker; "
            "print(','.join(m for m in ('httpx', 'fastapi', 'sqlalchemy', 'pydantic') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


# --- static multipath and people (seed 001's sites)


def _grid(n: int) -> np.ndarray:
    g = np.linspace(1.0, 19.0, n)
    xx, yy = np.meshgrid(g, g)
    return np.column_stack([xx.ravel(), yy.ravel(), np.ones(xx.size)])


def test_static_bias_is_fixed_by_place_not_by_the_call():
    ch = UwbChannel(dropout_prob=0.0, los_sigma_m=1e-6, static_bias_sigma_m=0.1)
    tags, anchors = _grid(4), np.array([[0.0, 0.0, 2.0], [20.0, 0.0, 2.0]])
    a = ch.simulate(tags, anchors, None, rng=np.random.default_rng(1))
    b = ch.simulate(tags[::-1], anchors, None, rng=np.random.default_rng(2))
    np.testing.assert_allclose(a.ranges_m, b.ranges_m[::-1], atol=1e-4)
    # The two anchors see different biases at one place.
    assert np.abs((a.ranges_m - a.true_ranges_m)[:, 0] - (a.ranges_m - a.true_ranges_m)[:, 1]).max() > 0.05


def test_static_bias_has_the_requested_sigma_and_no_mean():
    ch = UwbChannel(static_bias_sigma_m=0.1)
    bias, excess = ch.static_fields(_grid(60)[:, :2], np.array([[0.0, 0.0], [20.0, 0.0], [10.0, 20.0]]))
    assert abs(bias.mean()) < 0.02
    assert bias.std() == pytest.approx(0.1, rel=0.2)
    assert (excess == 0).all()


def test_static_nlos_excess_is_positive_with_the_requested_mean_per_wall():
    ch = UwbChannel(dropout_prob=0.0, nlos_static_excess_m=0.6, nlos_tail_m=1e-9, nlos_sigma_m=0.0,
                    los_sigma_m=1e-6)
    tags = np.column_stack([np.full(3000, 5.0), np.linspace(-4.0, 4.0, 3000), np.full(3000, 2.0)])
    one = ch.simulate(tags, ANCHOR, _wall_stack(1), rng=np.random.default_rng(3))
    two = ch.simulate(tags, ANCHOR, _wall_stack(2), rng=np.random.default_rng(3))
    ex1 = one.ranges_m[:, 0] - one.true_ranges_m[:, 0] - ch.wall_bias_m
    ex2 = two.ranges_m[:, 0] - two.true_ranges_m[:, 0] - 2 * ch.wall_bias_m
    assert (ex1 > -1e-3).all()
    np.testing.assert_allclose(ex2, 2 * ex1, atol=1e-3)  # the same field, once per wall
    assert ex1.mean() == pytest.approx(0.6, rel=0.5)  # one correlated field along a 8 m line


def test_people_block_the_requested_share_and_weaken_the_first_path():
    quiet = UwbChannel(dropout_prob=0.0)
    busy = UwbChannel(dropout_prob=0.0, body_block_prob=0.2, body_excess_m=0.6)
    tags = _tags_at(5.0, 20_000)
    a = quiet.simulate(tags, ANCHOR, None, rng=np.random.default_rng(4))
    b = busy.simulate(tags, ANCHOR, None, rng=np.random.default_rng(4))
    # Same draws up to the body term (drawn last), so the difference is the body excess.
    extra = b.ranges_m[:, 0] - a.ranges_m[:, 0]
    blocked = extra > 0
    assert blocked.mean() == pytest.approx(0.2, abs=0.01)
    assert extra[blocked].mean() == pytest.approx(0.6, rel=0.05)
    gap = (b.rx_power_dbm - b.fp_power_dbm)[:, 0] - (a.rx_power_dbm - a.fp_power_dbm)[:, 0]
    np.testing.assert_allclose(gap[blocked], busy.body_fp_loss_db)
    assert not b.is_nlos.any()


def test_channels_without_people_or_static_bias_draw_as_before():
    tags = _grid(5)
    anchors = np.array([[0.0, 0.0, 2.0], [20.0, 20.0, 2.0]])
    walls = _wall_stack(2)
    a = UwbChannel().simulate(tags, anchors, walls, rng=np.random.default_rng(9))
    b = UwbChannel(body_excess_m=3.0, static_corr_m=7.0).simulate(tags, anchors, walls, rng=np.random.default_rng(9))
    np.testing.assert_array_equal(a.ranges_m, b.ranges_m)


def test_a_radio_shifts_and_scales_the_reported_gap_and_identity_keeps_the_draws():
    from dataclasses import replace

    import numpy as np

    from app.simulation.channel import UwbChannel

    tags = np.array([[1.0, 1.0], [4.0, 2.0], [6.0, 5.0]])
    anchors = np.array([[0.0, 0.0], [8.0, 0.0], [8.0, 6.0], [0.0, 6.0]])
    walls = np.array([[[3.0, -1.0], [3.0, 7.0]]])
    base = UwbChannel(dropout_prob=0.0)
    a = base.simulate(tags, anchors, walls, rng=np.random.default_rng(1))
    same = replace(base, diag_gap_gain=1.0).simulate(tags, anchors, walls, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(a.fp_power_dbm, same.fp_power_dbm)
    radio = replace(base, diag_gap_gain=1.5, diag_gap_offset_db=2.0, power_offset_db=-3.0)
    b = radio.simulate(tags, anchors, walls, rng=np.random.default_rng(1))
    np.testing.assert_allclose(b.rx_power_dbm - b.fp_power_dbm, 1.5 * (a.rx_power_dbm - a.fp_power_dbm) + 2.0)
    np.testing.assert_allclose(b.rx_power_dbm, a.rx_power_dbm - 3.0)
    np.testing.assert_array_equal(b.ranges_m, a.ranges_m)
