"""AltDS-TWR (seed 000 eq. 1): intervals from a simulated exchange give the true distance back."""

from __future__ import annotations

import numpy as np

from app.estimation.ranging import SPEED_OF_LIGHT_M_S, twr_distance_m


def exchange(distance_m, reply1_s, reply2_s, *, drift_a=0.0, drift_b=0.0):
    """The four intervals of one exchange, as each radio's own clock (off by its drift) counts them."""
    tof_s = np.asarray(distance_m) / SPEED_OF_LIGHT_M_S
    round1 = (2 * tof_s + reply1_s) * (1 + drift_a)  # initiator
    reply2 = reply2_s * (1 + drift_a)
    reply1 = reply1_s * (1 + drift_b)  # responder
    round2 = (2 * tof_s + reply2_s) * (1 + drift_b)
    return round1, reply1, round2, reply2


def test_exact_with_ideal_clocks_and_unequal_replies():
    d = np.array([0.5, 3.214, 25.0, 120.0])
    got = twr_distance_m(*exchange(d, 280e-6, 410e-6))
    np.testing.assert_allclose(got, d, atol=1e-9)


def test_clock_drift_cancels_to_first_order():
    """20 ppm crystals on both sides: single-sided TWR is off by almost a metre, AltDS-TWR by
    well under a millimetre (the error is of order drift * time of flight)."""
    d = np.linspace(1.0, 50.0, 20)
    got = twr_distance_m(*exchange(d, 300e-6, 900e-6, drift_a=20e-6, drift_b=-20e-6))
    assert np.abs(got - d).max() < 1e-3
    single_sided = (exchange(d, 300e-6, 900e-6, drift_a=20e-6, drift_b=-20e-6)[0] - 300e-6) / 2 * SPEED_OF_LIGHT_M_S
    assert np.abs(single_sided - d).min() > 0.5  # 40 ppm of a 300 us reply: 0.9 m


def test_impossible_exchanges_are_nan_not_exceptions():
    """A reply far longer than its round, or a non-positive interval: no radio does that."""
    got = twr_distance_m([1e-3, 1e-3, 1e-3], [2e-3, -1e-6, 5e-4], [1e-3, 1e-3, 1e-3], [5e-4, 5e-4, 0.0])
    assert np.isnan(got).all()
