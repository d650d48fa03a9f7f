"""Simulated environments and radios for LOS/NLOS classification across sites (issue 10 item 6).

A power-difference rule or a model fitted in one place meets other places and other radios.
They differ the way real ones do:

- the environment: how many links are blocked (the NLOS share), what blocks them (plaster,
  brick, metal racks take more or less from the first path than from the total power), how
  much dense multipath widens the LOS gap (a metal hall's LOS ``rx - fp`` is higher and
  wider than a furnished room's);
- the radio: the reported ``rx - fp`` is the chip's own estimate, with its own offset and
  scale (``UwbChannel.diag_gap_offset_db`` / ``diag_gap_gain``), first-path noise
  (``fp_noise_db``) and absolute power calibration (``power_offset_db``).

``ENVIRONMENTS`` x ``RADIOS`` give the sites; :func:`simulate_site` draws ranges from random
tag points to every anchor, labelled by the floor plan (NLOS = a wall or obstacle crosses
the straight path). Pure numpy, seeded.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from app.simulation.channel import UwbChannel, UwbObservation

__all__ = ["ENVIRONMENTS", "RADIOS", "Environment", "SiteRanges", "apply_radio", "simulate_site", "site_names"]


def _seg(x0: float, y0: float, x1: float, y1: float) -> list[list[float]]:
    return [[x0, y0], [x1, y1]]


def _office_walls() -> list:
    """30 x 20 m: open-plan south of a corridor wall at y = 11.5 (1 m doors), 5 m rooms
    north of it, and two meeting rooms in the open plan."""
    walls = []
    for x0 in range(0, 30, 5):
        walls += [_seg(x0, 11.5, x0 + 2.0, 11.5), _seg(x0 + 3.0, 11.5, x0 + 5.0, 11.5)]
    for x in range(5, 30, 5):
        walls += [_seg(x, 11.5, x, 20.0)]
    walls += [_seg(10.0, 0.0, 10.0, 4.0), _seg(10.0, 4.0, 14.0, 4.0), _seg(14.0, 4.0, 14.0, 0.0)]
    walls += [_seg(20.0, 0.0, 20.0, 4.0), _seg(20.0, 4.0, 24.0, 4.0)]
    return walls


def _hall_walls() -> list:
    """40 x 25 m hall: three rows of metal racks (x 10-30) and two machines."""
    walls = [_seg(10.0, y, 30.0, y) for y in (7.0, 12.5, 18.0)]
    walls += [_seg(36.0, 3.0, 38.0, 3.0), _seg(36.0, 3.0, 36.0, 8.0), _seg(2.0, 18.0, 4.0, 22.0)]
    return walls


def _flat_walls() -> list:
    """12 x 9 m flat: five rooms off a hall, 0.9 m doors."""
    return [
        _seg(0.0, 4.0, 2.0, 4.0), _seg(2.9, 4.0, 7.0, 4.0), _seg(7.9, 4.0, 12.0, 4.0),
        _seg(0.0, 5.5, 3.0, 5.5), _seg(3.9, 5.5, 8.0, 5.5), _seg(8.9, 5.5, 12.0, 5.5),
        _seg(4.0, 0.0, 4.0, 4.0), _seg(8.0, 0.0, 8.0, 4.0), _seg(6.0, 5.5, 6.0, 9.0),
    ]


@dataclass(frozen=True)
class Environment:
    """A floor plan, its anchors (x, y, z m), its area and its channel (walls' material)."""

    name: str
    width_m: float
    height_m: float
    walls: tuple
    anchors_m: tuple
    channel: UwbChannel


ENVIRONMENTS: dict[str, Environment] = {
    # Plasterboard rooms off a corridor: anchors in the corridor and in a few rooms.
    "office": Environment(
        "office", 30.0, 20.0, tuple(map(tuple, _office_walls())),
        ((0.5, 10.0, 2.6), (15.0, 10.5, 2.6), (29.5, 10.0, 2.6), (0.5, 0.5, 2.6),
         (29.5, 0.5, 2.6), (17.5, 6.0, 2.6), (7.5, 17.0, 2.6), (22.5, 17.0, 2.6)),
        UwbChannel(rx_wall_loss_db=1.5, fp_wall_loss_db=5.0, nlos_gap_sigma_db=2.0),
    ),
    # Metal racks block hard (the first path loses much more than the total), and dense
    # multipath off metal raises and widens the LOS gap.
    "factory_hall": Environment(
        "factory_hall", 40.0, 25.0, tuple(map(tuple, _hall_walls())),
        ((0.5, 0.5, 6.0), (20.0, 0.5, 6.0), (39.5, 0.5, 6.0), (39.5, 24.5, 6.0),
         (20.0, 24.5, 6.0), (0.5, 24.5, 6.0), (0.5, 12.5, 6.0), (39.5, 12.5, 6.0)),
        UwbChannel(rx_wall_loss_db=3.0, fp_wall_loss_db=11.0, los_fp_gap_db=3.2, los_gap_sigma_db=1.3,
                   nlos_gap_sigma_db=3.0, wall_bias_m=0.3, nlos_tail_m=0.4, max_range_m=45.0, max_walls=2),
    ),
    # Brick walls, one anchor per room: most links are NLOS.
    "flat": Environment(
        "flat", 12.0, 9.0, tuple(map(tuple, _flat_walls())),
        ((1.0, 1.0, 2.4), (6.0, 0.5, 2.4), (11.0, 2.0, 2.4), (1.0, 8.0, 2.4), (10.0, 8.5, 2.4),
         (6.0, 4.75, 2.4)),
        UwbChannel(rx_wall_loss_db=2.5, fp_wall_loss_db=7.5, nlos_gap_sigma_db=2.5),
    ),
}

#: What different radios report for the same channel (``UwbChannel`` radio fields).
RADIOS: dict[str, dict] = {
    "dw1000": {},
    # A chip whose first-path estimate reads lower: every gap +3 dB, a little noisier.
    "offset_3db": {"diag_gap_offset_db": 3.0, "fp_noise_db": 0.8},
    # A chip that scales the gap (1.4x) and reads it 1 dB low, with another transmit power.
    "gain_1.4": {"diag_gap_gain": 1.4, "diag_gap_offset_db": -1.0, "power_offset_db": 6.0},
    # A noisy first-path estimator and a weaker antenna.
    "noisy_fp": {"fp_noise_db": 2.0, "power_offset_db": -5.0},
}


@dataclass(frozen=True)
class SiteRanges:
    """One simulated site's ranges, tags x anchors (``observation``), flattened for classifiers.

    ``rx_power_dbm``, ``fp_power_dbm``, ``distance_m``, ``true_distance_m``, ``nlos``,
    ``anchor`` (index), ``point`` (tag point index): (k,) over the ranges that were measured.
    """

    name: str
    environment: str
    radio: str
    anchors_m: np.ndarray
    tags_m: np.ndarray
    observation: UwbObservation
    rx_power_dbm: np.ndarray
    fp_power_dbm: np.ndarray
    distance_m: np.ndarray
    true_distance_m: np.ndarray
    nlos: np.ndarray
    anchor: np.ndarray
    point: np.ndarray


def site_names() -> list[str]:
    return [f"{e}/{r}" for e in ENVIRONMENTS for r in RADIOS]


def simulate_site(environment: str, radio: str = "dw1000", *, n_points: int = 300, seed: int = 0,
                  tag_height_m: float = 1.0, channel: UwbChannel | None = None) -> SiteRanges:
    """Ranges from ``n_points`` uniform tag points to every anchor of ``environment`` through
    ``radio`` (keys of ``ENVIRONMENTS`` and ``RADIOS``); ``channel`` overrides the environment's."""
    if environment not in ENVIRONMENTS:
        raise ValueError(f"Expected environment in {sorted(ENVIRONMENTS)}, got {environment!r}")
    if radio not in RADIOS:
        raise ValueError(f"Expected radio in {sorted(RADIOS)}, got {radio!r}")
    env = ENVIRONMENTS[environment]
    ch = replace(channel or env.channel, **RADIOS[radio])
    rng = np.random.default_rng([seed, len(environment), len(radio)])
    tags = np.column_stack([rng.uniform(0.2, env.width_m - 0.2, n_points),
                            rng.uniform(0.2, env.height_m - 0.2, n_points), np.full(n_points, tag_height_m)])
    anchors = np.asarray(env.anchors_m, dtype=float)
    obs = ch.simulate(tags, anchors, np.asarray(env.walls, dtype=float), rng=rng)
    ok = np.isfinite(obs.ranges_m)
    point, anchor = np.nonzero(ok)
    return SiteRanges(
        name=f"{environment}/{radio}", environment=environment, radio=radio, anchors_m=anchors, tags_m=tags,
        observation=obs, rx_power_dbm=obs.rx_power_dbm[ok], fp_power_dbm=obs.fp_power_dbm[ok],
        distance_m=obs.ranges_m[ok], true_distance_m=obs.true_ranges_m[ok], nlos=obs.is_nlos[ok],
        anchor=anchor, point=point,
    )


def apply_radio(rx_power_dbm: np.ndarray, fp_power_dbm: np.ndarray, radio: str, *,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Measured powers as ``radio`` would report them (the ``UwbChannel`` radio fields): how
    real ranges of one chip are turned into another chip's, for a real set's radio cases."""
    spec = {"diag_gap_gain": 1.0, "diag_gap_offset_db": 0.0, "fp_noise_db": 0.0, "power_offset_db": 0.0,
            **RADIOS[radio]}
    rx = np.asarray(rx_power_dbm, dtype=float)
    gap = spec["diag_gap_gain"] * (rx - np.asarray(fp_power_dbm, dtype=float)) + spec["diag_gap_offset_db"]
    fp = rx - gap + spec["fp_noise_db"] * rng.standard_normal(rx.shape)
    return rx + spec["power_offset_db"], fp + spec["power_offset_db"]
