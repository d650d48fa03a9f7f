"""From raw ranging times to distances.

Asymmetric double-sided two-way ranging (AltDS-TWR, seed 000 eq. 1): the initiator measures
``round1`` (poll sent -> response received) and ``reply2`` (response received -> final sent),
the responder ``reply1`` (poll received -> response sent) and ``round2`` (response sent ->
final received). The time of flight

    T_tof = (round1 * round2 - reply1 * reply2) / (round1 + round2 + reply1 + reply2)

cancels both clocks' offsets to first order, without the replies being equal.
"""

from __future__ import annotations

import numpy as np

#: Speed of light in vacuum (m/s); air slows UWB by ~0.03 %, well under DW1000 ranging noise.
SPEED_OF_LIGHT_M_S = 299_792_458.0
#: Each radio counts with its own crystal (+-20 to 50 ppm): a reply counted by one clock may
#: exceed the round counted by the other by up to their offset times the reply, when the tag is
#: close (2 x time of flight is small). Past this relative margin the exchange is impossible.
CLOCK_OFFSET_TOLERANCE = 1e-4


def twr_distance_m(round1_s, reply1_s, round2_s, reply2_s) -> np.ndarray:
    """Distance (m) from AltDS-TWR intervals (seed 000 eq. 1); any shape, broadcast.

    Each interval must be positive and each reply shorter than its round (within
    :data:`CLOCK_OFFSET_TOLERANCE`), else the exchange is not one radios can make: such rows come
    out NaN rather than raising, as a batch may hold a few."""
    r1, a, r2, b = (np.asarray(v, dtype=float) for v in (round1_s, reply1_s, round2_s, reply2_s))
    slack = 1.0 + CLOCK_OFFSET_TOLERANCE
    valid = (a > 0) & (b > 0) & (r1 > 0) & (r2 > 0) & (a < r1 * slack) & (b < r2 * slack)
    with np.errstate(invalid="ignore", divide="ignore"):
        tof_s = (r1 * r2 - a * b) / (r1 + r2 + a + b)
    return np.where(valid, tof_s * SPEED_OF_LIGHT_M_S, np.nan)
