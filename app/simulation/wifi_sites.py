"""Simulated WiFi fingerprinting sites as arrays: a survey and a later, test-like set of scans.

What a model choice must generalise across (issue 10 item 5): the survey is taken by one
device along walks, the live scans come later from other devices at places the survey
did not stand. Two survey styles on one floor of an office (rooms off corridors, walls of
``WifiChannel().wall_attenuation_db``, APs in a grid):

- ``scans_per_point = 1``: a surveyor walks the rows of the floor ``row_spacing_m`` apart
  and scans every ``step_m`` (one scan per point; neighbouring points of a walk are a
  metre apart and nearly the same radio map, which a leave-one-scan-out test mistakes for
  a new place);
- ``scans_per_point > 1``: reference points on a grid ``row_spacing_m`` apart, each scanned
  ``scans_per_point`` times (the repeated scans are near-duplicates of each other).

Test scans are at uniform random points of the floor, each from one of ``test_devices``
devices with its own RSS offset (``WifiChannel.device_offset_sigma_db``), scanned with a
fresh per-scan noise over the same static shadowing field (``WifiChannel``).
"""

from __future__ import annotations

import numpy as np

from app.simulation.channel import WifiChannel

__all__ = ["office_walls", "simulated_wifi_site"]


def office_walls(width_m: float, height_m: float, *, room_m: float = 6.0, corridor_y_m: float | None = None
                 ) -> np.ndarray:
    """(w, 2, 2) wall segments of a floor: rooms ``room_m`` wide on both sides of a corridor
    2 m wide across the middle (doors are left as 1.2 m gaps next to the corridor)."""
    y_c = height_m / 2.0 if corridor_y_m is None else corridor_y_m
    walls: list[list[list[float]]] = [
        [[0.0, y_c - 1.0], [width_m, y_c - 1.0]], [[0.0, y_c + 1.0], [width_m, y_c + 1.0]]]
    for x in np.arange(room_m, width_m - 1e-9, room_m):
        walls.append([[x, 0.0], [x, y_c - 2.2]])
        walls.append([[x, y_c + 2.2], [x, height_m]])
    return np.array(walls, dtype=float)


def simulated_wifi_site(
    *,
    rng: np.random.Generator | int,
    scans_per_point: int = 1,
    width_m: float = 60.0,
    height_m: float = 30.0,
    row_spacing_m: float = 3.0,
    step_m: float = 1.0,
    ap_spacing_m: float = 10.0,
    n_test: int = 600,
    test_devices: int = 6,
    channel: WifiChannel | None = None,
) -> dict:
    """One simulated floor: survey and test arrays (module docstring).

    Returns a dict with ``rss`` (f, a) dBm (NaN = not heard), ``pos`` (f, 2) m, ``floors``
    (f,) object, ``rp`` (f,) reference-point id of each survey scan (its walk point or grid
    point), ``walk`` (f,) the survey walk (row) of each scan, and ``test_rss``,
    ``test_pos``, ``test_floors`` for the test scans.
    """
    rng = np.random.default_rng(rng)
    channel = WifiChannel() if channel is None else channel
    walls = office_walls(width_m, height_m)
    ax = np.arange(ap_spacing_m / 2.0, width_m, ap_spacing_m)
    ay = np.arange(ap_spacing_m / 2.0, height_m, ap_spacing_m)
    aps = np.array([[x, y, 2.5] for x in ax for y in ay], dtype=float)
    rows_y = np.arange(row_spacing_m / 2.0, height_m, row_spacing_m)
    if scans_per_point == 1:
        xs = np.arange(step_m / 2.0, width_m, step_m)
    else:
        xs = np.arange(row_spacing_m / 2.0, width_m, row_spacing_m)
    points, walk = [], []
    for i, y in enumerate(rows_y):
        # A walk goes along its row and back along the next one (boustrophedon).
        for x in (xs if i % 2 == 0 else xs[::-1]):
            points.append((x, y))
            walk.append(i // 2)
    points = np.array(points, dtype=float)
    pos = np.repeat(points, scans_per_point, axis=0)
    rp = np.repeat(np.arange(points.shape[0]), scans_per_point)
    walk = np.repeat(np.array(walk), scans_per_point)
    rss = channel.simulate(pos, aps, walls, rng=rng, device_offset_db=0.0)
    test_pos = np.column_stack([rng.uniform(0.0, width_m, n_test), rng.uniform(0.0, height_m, n_test)])
    device = rng.integers(0, test_devices, n_test)
    offsets = np.array([channel.draw_device_offset(rng) for _ in range(test_devices)])
    test_rss = channel.simulate(test_pos, aps, walls, rng=rng) + offsets[device][:, None]
    heard = np.isfinite(rss).any(axis=1)
    test_heard = np.isfinite(test_rss).any(axis=1)
    return {
        "rss": rss[heard], "pos": pos[heard], "floors": np.full(int(heard.sum()), "f0", dtype=object),
        "rp": rp[heard], "walk": walk[heard],
        "test_rss": test_rss[test_heard], "test_pos": test_pos[test_heard],
        "test_floors": np.full(int(test_heard.sum()), "f0", dtype=object),
    }
