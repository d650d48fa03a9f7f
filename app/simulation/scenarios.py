"""Simulated sites as CONTRACT §2 deployment dicts, and their survey/test JSON Lines (§5).

Scenarios (each a function returning a fresh deployment dict):

- :func:`five_room_flat` — the 80 m2 five-room apartment of seed 000 (FAUL), 7 zones,
  6 primary anchors and 10 secondary placeholders.
- :func:`los_hall` / :func:`nlos_lobby` — the two sites of seed 001 (UWB + WiFi selection).
- :func:`open_area_100m` — the 100 x 100 m, 3-anchor area of seed 003 (LOS, or NLOS with
  obstacles).
- :func:`demo_deployment` — the flat as the server's demo site.

Generators (lists of JSON-ready dicts, timestamps increasing):

- :func:`survey_lines` — FAUL survey (``uwb_fingerprint``) and WiFi radio map
  (``wifi_fingerprint``), the training file of ``locus eval``.
- :func:`test_lines` — ``uwb`` / ``wifi`` replay lines with ``truth``, optionally as the
  p-PLOS test cases of seed 000 §4.2.

Everything random comes from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from app.estimation.geometry import points_in_polygon, polygon_area_m2
from app.simulation.channel import UwbChannel, WifiChannel, walls_array

__all__ = [
    "five_room_flat",
    "los_hall",
    "nlos_lobby",
    "open_area_100m",
    "open_area_100m_nlos",
    "demo_deployment",
    "demo_fingerprints",
    "demo_survey_lines",
    "survey_lines",
    "test_lines",
    "walk_lines",
    "height_hall",
    "flying_lines",
    "flight_lines",
    "sample_in_polygon",
    "write_scenario",
    "write_jsonl",
    "SCENARIOS",
    "CHANNELS",
    "DEFAULT_T0_S",
    "SEED000_ROUNDS",
    "seed000_grid",
    "SEED000_SITES",
    "SEED001_SAMPLES_PER_RANGE",
    "SEED001_SITES",
    "SEED001_WINDOWS_PER_RP",
]

#: First timestamp of generated lines (epoch seconds, 2025-12-14); lines are spaced after it.
DEFAULT_T0_S = 1_765_704_000.0

_ANCHOR_Z_M = 2.0
_TAG_Z_M = 1.0


# --------------------------------------------------------------------------- builders


def _wall(x0: float, y0: float, x1: float, y1: float, att_db: float = 5.0) -> dict:
    return {"from": [float(x0), float(y0)], "to": [float(x1), float(y1)], "attenuation_db": float(att_db)}


def _box_walls(cx: float, cy: float, w: float, h: float, att_db: float) -> list[dict]:
    """Four walls around a w x h rectangle centred at (cx, cy) (pillars, stairs, buildings)."""
    x0, x1, y0, y1 = cx - w / 2, cx + w / 2, cy - h / 2, cy + h / 2
    return [
        _wall(x0, y0, x1, y0, att_db),
        _wall(x1, y0, x1, y1, att_db),
        _wall(x1, y1, x0, y1, att_db),
        _wall(x0, y1, x0, y0, att_db),
    ]


def _outline(width: float, height: float, att_db: float = 12.0) -> list[dict]:
    return [
        _wall(0, 0, width, 0, att_db),
        _wall(width, 0, width, height, att_db),
        _wall(width, height, 0, height, att_db),
        _wall(0, height, 0, 0, att_db),
    ]


def _anchor(aid: str, index: int, x: float, y: float, role: str = "primary", floor: str = "f0",
            z: float = _ANCHOR_Z_M) -> dict:
    return {"id": aid, "index": index, "floor": floor, "x_m": float(x), "y_m": float(y),
            "z_m": float(z), "role": role}


def _rect(x0: float, y0: float, x1: float, y1: float) -> list[list[float]]:
    return [[float(x0), float(y0)], [float(x1), float(y0)], [float(x1), float(y1)], [float(x0), float(y1)]]


def _zone(zid: str, name: str, polygon: list, los_set: list[str] | None, floor: str = "f0") -> dict:
    z = {"id": zid, "floor": floor, "name": name, "polygon": polygon}
    if los_set is not None:
        z["los_set"] = list(los_set)
    return z


def _aps(positions: list[tuple[float, float, float]], floor: str = "f0") -> list[dict]:
    return [
        {"bssid": f"02:00:00:00:00:{i + 1:02x}", "floor": floor, "x_m": float(x), "y_m": float(y), "z_m": float(z)}
        for i, (x, y, z) in enumerate(positions)
    ]


def _rps(points: list[tuple[float, float]], floor: str = "f0") -> list[dict]:
    return [{"id": f"RP{i + 1}", "floor": floor, "x_m": round(float(x), 3), "y_m": round(float(y), 3)}
            for i, (x, y) in enumerate(points)]


def _deployment(site_id: str, name: str, *, width: float, height: float, floor_name: str,
                walls: list[dict], anchors: list[dict], aps: list[dict], zones: list[dict],
                rps: list[dict], tags: list[dict] | None = None) -> dict:
    return {
        "version": 1,
        "site": {"id": site_id, "name": name},
        "floors": [{"id": "f0", "level": 0, "building": None, "name": floor_name,
                    "floorplan": {"width_m": float(width), "height_m": float(height)},
                    "walls": walls}],
        "anchors": anchors,
        "wifi_aps": aps,
        "zones": zones,
        "reference_points": rps,
        "tags": tags if tags is not None else [{"id": "t1", "name": "Test tag", "height_m": _TAG_Z_M}],
    }


# --------------------------------------------------------------------------- scenarios


def five_room_flat() -> dict:
    """The 80 m2 five-room apartment of seed 000 (FAUL), Fig. 1, as a deployment.

    What the paper states (seed 000 §3-4): five rooms A..E, 80 m2; rooms A and E are split
    into two zones each (7 zones Z1..Z7); six permanent anchors ("primary access points"
    1..6) mounted on walls 2 m above the floor, the tag at 1 m; LOS-sets Z1 = {1, 7, 8},
    Z2 = {2, 7, 8}, Z7 = {6, 15, 16}; Z3 is the only 2-PLOS zone, Z5 is covered by
    secondary placeholders only, the other zones are 1-PLOS; from Z7 the five primaries
    1..5 are all in (NLOS) range; Z7 holds the 2.0 x 3.6 m test grid of §4.2.

    Invented here (the figure is not in the text): a 10 x 8 m outline; room A (living room,
    x 0-6.5, y 4.5-8; Z1 west / Z2 east of x = 3.25) open to room B (kitchen, Z3) through a
    2.5 m arch, so anchor P2 on the arch sees all of Z3 (which makes Z3 2-PLOS:
    {P2, P3, S9}); bottom row room C (bedroom, Z4, x 0-3.5), room D (hall, Z5, x 3.5-5.5),
    room E (bedroom, x 5.5-10; Z6 west / Z7 east of x = 7.5); doors D-A, D-C, D-E; P5 sits
    in Z6, so "the five primaries in other rooms" of §4.2 becomes "four in other rooms and
    P5 across the room" here. LOS-sets Z4 = {P4, S10, S11}, Z5 = {S12, S13, S14},
    Z6 = {P5, S15, S16}. Interior walls 15 cm, 5 dB; outer walls 12 dB. Four WiFi APs, 80
    reference points on a 1 m grid. Anchor ids: ``P1``..``P6`` (index 0..5) are the paper's
    primary APs 1..6, ``S7``..``S16`` (index 6..15) its secondary APs 7..16.
    """
    W, H = 10.0, 8.0
    walls = _outline(W, H) + [
        # y = 4.5 between the top row (A, B) and the bottom row (C, D, E); door D->A at x 3.8-5.2
        _wall(0.0, 4.5, 3.8, 4.5), _wall(5.2, 4.5, 10.0, 4.5),
        # A | B: a 1 m stub, then a 2.5 m open arch (y 5.5-8.0)
        _wall(6.5, 4.5, 6.5, 5.5),
        # C | D with a door at y 3.0-3.9, D | E with a door at y 3.0-3.9
        _wall(3.5, 0.0, 3.5, 3.0), _wall(3.5, 3.9, 3.5, 4.5),
        _wall(5.5, 0.0, 5.5, 3.0), _wall(5.5, 3.9, 5.5, 4.5),
    ]
    anchors = [
        _anchor("P1", 0, 0.1, 7.9),
        _anchor("P2", 1, 6.4, 7.85),
        _anchor("P3", 2, 9.9, 4.6),
        _anchor("P4", 3, 0.1, 0.1),
        _anchor("P5", 4, 5.6, 0.1),
        _anchor("P6", 5, 9.9, 0.1),
        _anchor("S7", 6, 3.25, 7.9, "secondary"),
        _anchor("S8", 7, 3.25, 4.6, "secondary"),
        _anchor("S9", 8, 9.9, 7.9, "secondary"),
        _anchor("S10", 9, 3.4, 0.1, "secondary"),
        _anchor("S11", 10, 0.1, 4.4, "secondary"),
        _anchor("S12", 11, 3.6, 0.1, "secondary"),
        _anchor("S13", 12, 5.4, 0.1, "secondary"),
        _anchor("S14", 13, 4.5, 4.4, "secondary"),
        _anchor("S15", 14, 9.9, 4.4, "secondary"),
        _anchor("S16", 15, 7.5, 4.4, "secondary"),
    ]
    zones = [
        _zone("Z1", "Living room (west)", _rect(0.0, 4.5, 3.25, 8.0), ["P1", "S7", "S8"]),
        _zone("Z2", "Living room (east)", _rect(3.25, 4.5, 6.5, 8.0), ["P2", "S7", "S8"]),
        _zone("Z3", "Kitchen", _rect(6.5, 4.5, 10.0, 8.0), ["P2", "P3", "S9"]),
        _zone("Z4", "Bedroom", _rect(0.0, 0.0, 3.5, 4.5), ["P4", "S10", "S11"]),
        _zone("Z5", "Hall", _rect(3.5, 0.0, 5.5, 4.5), ["S12", "S13", "S14"]),
        _zone("Z6", "Master bedroom (west)", _rect(5.5, 0.0, 7.5, 4.5), ["P5", "S15", "S16"]),
        _zone("Z7", "Master bedroom (east)", _rect(7.5, 0.0, 10.0, 4.5), ["P6", "S15", "S16"]),
    ]
    aps = _aps([(0.5, 7.5, 2.4), (9.5, 7.5, 2.4), (1.0, 0.5, 2.4), (9.5, 0.5, 2.4)])
    rps = _rps([(0.75 + i, 0.75 + j) for j in range(8) for i in range(10)])
    return _deployment("apartment", "Five-room apartment", width=W, height=H, floor_name="Apartment",
                       walls=walls, anchors=anchors, aps=aps, zones=zones, rps=rps)


def los_hall() -> dict:
    """Seed 001, 1st case: a 14 x 9 m hall with few obstacles, 8 anchors, 44 RPs at 1.2 m.

    Invented: the stair in the centre is a 3 x 2 m box (x 5.5-8.5, y 5.6-7.6, low
    attenuation), the 44 RPs an 11 x 4 grid (x 1.0-13.0, y 0.9-4.5) south of it, the anchors
    on the perimeter (corners and mid-sides, 2 m), 4 WiFi APs, two zones (south and north
    of y = 5.0) without LOS-sets (seed 001 has none; the stair hides some anchors).
    """
    W, H = 14.0, 9.0
    walls = _outline(W, H) + _box_walls(7.0, 6.6, 3.0, 2.0, 3.0)
    pos = [(0.2, 0.2), (7.0, 0.2), (13.8, 0.2), (13.8, 4.5), (13.8, 8.8), (7.0, 8.8), (0.2, 8.8), (0.2, 4.5)]
    anchors = [_anchor(f"A{i + 1}", i, x, y) for i, (x, y) in enumerate(pos)]
    zones = [
        _zone("south", "South hall", _rect(0.0, 0.0, W, 5.0), None),
        _zone("north", "North hall", _rect(0.0, 5.0, W, H), None),
    ]
    aps = _aps([(0.5, 0.5, 2.5), (13.5, 0.5, 2.5), (13.5, 8.5, 2.5), (0.5, 8.5, 2.5)])
    rps = _rps([(1.0 + 1.2 * i, 0.9 + 1.2 * j) for j in range(4) for i in range(11)])
    return _deployment("los-hall", "LOS hall (seed 001, 1st case)", width=W, height=H,
                       floor_name="2nd floor entrance", walls=walls, anchors=anchors, aps=aps,
                       zones=zones, rps=rps)


def open_hall() -> dict:
    """Issue 10's LOS case: seed 001's 14 x 9 m hall (its 8 perimeter anchors, RPs, APs and
    zones) with nothing inside it, so every range is line of sight. Simulated with a
    ranging noise other than the DW1000's 3.5 cm (``noisy_ranging_channel``)."""
    doc = los_hall()
    doc["site"] = {"id": "open-hall", "name": "Open hall (issue 10, LOS)"}
    doc["floors"][0]["walls"] = _outline(14.0, 9.0)
    return doc


def noisy_ranging_channel(sigma_m: float) -> UwbChannel:
    """A LOS ranging channel of ``sigma_m`` noise (hardware noisier than a DW1000 in a
    clean room: 10-20 cm is common), no static bias, no people."""
    return UwbChannel(los_sigma_m=float(sigma_m))


def without_diagnostics(lines: list[dict]) -> list[dict]:
    """``lines`` with the channel diagnostics (rx / fp power) removed from every range, as
    hardware that reports none sends them: NLOS is then judged by residuals only."""
    out = []
    for line in lines:
        if "ranges" in line:
            line = {**line, "ranges": [{k: v for k, v in r.items() if k not in ("rx_power_dbm", "fp_power_dbm")}
                                       for r in line["ranges"]]}
        out.append(line)
    return out


def collinear_anchors(spread_m: float = 0.5) -> dict:
    """Issue 10's mirror case: a 30 x 8 m corridor-like room whose 4 anchors stand almost
    on one line in plan (y = 4 m, alternately ``spread_m`` / 2 above and below it, 2.5 m
    high): spread ratio ~0.026, far above the 1e-3 that calls the geometry degenerate, yet
    a fix has two near-equal minima mirrored across the line."""
    W, H = 30.0, 8.0
    walls = _outline(W, H)
    xs = [2.0, 11.0, 19.0, 28.0]
    anchors = [_anchor(f"A{i + 1}", i, x, 4.0 + (spread_m / 2 if i % 2 else -spread_m / 2), z=2.5)
               for i, x in enumerate(xs)]
    zones = [_zone("south", "South side", _rect(0.0, 0.0, W, 4.0), None),
             _zone("north", "North side", _rect(0.0, 4.0, W, H), None)]
    return _deployment("collinear", "Collinear anchors (issue 10, mirror)", width=W, height=H,
                       floor_name="Corridor", walls=walls, anchors=anchors, aps=[], zones=zones, rps=[])


def height_hall(*, anchor_z_m: float | tuple[float, ...] = 2.8) -> dict:
    """Issue 10's height case: the open hall (14 x 9 m, 8 perimeter anchors, all LOS) with
    the anchors at ``anchor_z_m`` (one height for all, or one per anchor in turn, e.g.
    ``(0.5, 2.8)`` for half low and half high) and a tag that declares no height, so the
    deployment's default tag height is all a 2D solve has. Test it with :func:`flying_lines`."""
    doc = open_hall()
    doc["site"] = {"id": "height-hall", "name": "Height hall (issue 10, tag height)"}
    heights = (anchor_z_m,) if np.ndim(anchor_z_m) == 0 else tuple(anchor_z_m)
    for i, a in enumerate(doc["anchors"]):
        a["z_m"] = float(heights[i % len(heights)])
    doc["tags"] = [{"id": "drone", "name": "Flying tag (no declared height)"}]
    return doc


def flying_lines(deployment: dict, *, rng: np.random.Generator, n_points: int = 300,
                 z_range_m: tuple[float, float] = (0.1, 2.0), channel: UwbChannel | None = None,
                 tag_id: str = "drone", t0_s: float = DEFAULT_T0_S, dt_s: float = 0.2) -> list[dict]:
    """``uwb`` replay lines of a tag at random points of the deployment's zones, each at its
    own height drawn uniformly from ``z_range_m`` (a drone, a tag on a forklift's mast):
    the truth carries ``z_m``, the reports no ``height_m``. Each point is its own tag
    (``{tag_id}-{i}``, as in :func:`test_lines`), so a tracker does not join the points."""
    channel = channel or UwbChannel()
    site = _Site(deployment)
    floor = site.floors[0] if site.floors else "f0"
    zl = [z for z in site.zones if z["floor"] == floor]
    areas = np.array([polygon_area_m2(np.asarray(z["polygon"], float)) for z in zl])
    counts = rng.multinomial(int(n_points), areas / areas.sum())
    xy = np.vstack([sample_in_polygon(z["polygon"], c, rng) for z, c in zip(zl, counts)])
    xy = xy[rng.permutation(xy.shape[0])]
    z = rng.uniform(z_range_m[0], z_range_m[1], xy.shape[0])
    anchors = site.anchors_on(floor, role="primary")
    segs, _ = site.walls[floor]
    obs = channel.simulate(np.column_stack([xy, z]), _anchor_xyz(anchors), segs, rng=rng)
    lines = []
    for i in range(xy.shape[0]):
        ranges = [{"anchor_id": a["id"], "distance_m": _r(obs.ranges_m[i, j], 4),
                   "rx_power_dbm": _r(obs.rx_power_dbm[i, j], 2), "fp_power_dbm": _r(obs.fp_power_dbm[i, j], 2)}
                  for j, a in enumerate(anchors) if np.isfinite(obs.ranges_m[i, j])]
        if ranges:
            lines.append({"kind": "uwb", "tag_id": f"{tag_id}-{i}", "site_id": site.site_id,
                          "timestamp": _r(t0_s + i * dt_s, 3), "gateway_id": "sim-gw", "seq": i, "ranges": ranges,
                          "truth": {"x_m": _r(xy[i, 0], 4), "y_m": _r(xy[i, 1], 4), "z_m": _r(z[i], 3),
                                    "floor": floor, "zone": site.zone_of(floor, xy[i])[0]}})
    return lines


def flight_lines(deployment: dict, *, rng: np.random.Generator, duration_s: float = 60.0, rate_hz: float = 5.0,
                 short_every: int = 3, short_ranges: int = 3, channel: UwbChannel | None = None,
                 tag_id: str = "drone", t0_s: float = DEFAULT_T0_S) -> list[dict]:
    """``uwb`` replay lines of one tag flying an ellipse over the floor (centre of the floor
    plan, semi-axes a third of its sides, 0.1 m/s^2-smooth) while its height swings between
    0.3 and 1.7 m (period 40 s); every ``short_every``-th report keeps only its
    ``short_ranges`` nearest anchors (the others blocked), too few to see z. No
    ``height_m`` in the reports; the truth carries ``z_m``."""
    channel = channel or UwbChannel()
    site = _Site(deployment)
    floor = site.floors[0] if site.floors else "f0"
    plan = next(f for f in deployment["floors"] if f["id"] == floor).get("floorplan") or {}
    w, h = float(plan.get("width_m", 10.0)), float(plan.get("height_m", 10.0))
    t = np.arange(0.0, float(duration_s), 1.0 / float(rate_hz))
    omega = 2 * np.pi / 30.0
    pos = np.column_stack([w / 2 + w / 3 * np.cos(omega * t), h / 2 + h / 3 * np.sin(omega * t),
                           1.0 + 0.7 * np.sin(2 * np.pi * t / 40.0)])
    anchors = site.anchors_on(floor, role="primary")
    xyz = _anchor_xyz(anchors)
    segs, _ = site.walls[floor]
    obs = channel.simulate(pos, xyz, segs, rng=rng)
    lines = []
    for i in range(t.size):
        keep = np.arange(len(anchors))
        if short_every and i % int(short_every) == int(short_every) - 1:
            keep = np.argsort(np.linalg.norm(xyz[:, :2] - pos[i, :2], axis=1))[: int(short_ranges)]
        ranges = [{"anchor_id": anchors[j]["id"], "distance_m": _r(obs.ranges_m[i, j], 4)}
                  for j in sorted(keep.tolist()) if np.isfinite(obs.ranges_m[i, j])]
        if ranges:
            lines.append({"kind": "uwb", "tag_id": tag_id, "site_id": site.site_id, "timestamp": _r(t0_s + t[i], 3),
                          "ranges": ranges, "truth": {"x_m": _r(pos[i, 0], 4), "y_m": _r(pos[i, 1], 4),
                                                      "z_m": _r(pos[i, 2], 3), "floor": floor}})
    return lines


def nlos_lobby() -> dict:
    """Seed 001, 2nd case: a 21 x 15 m lobby, large central stairs (ATM and goods under
    them), two 0.8 x 0.8 m concrete pillars, 8 anchors, 50 RPs at 1.2 m.

    Invented: stairs as a 7 x 4 m box (x 7-14, y 7.5-11.5, 10 dB), pillars centred at
    (6.0, 3.0) and (12.0, 4.2) (12 dB) inside the RP area, the 50 RPs a 10 x 5 grid
    (x 4.2-15.0, y 1.2-6.0), anchors on the perimeter, 6 WiFi APs, zones west / east /
    north, without LOS-sets (no three anchors see any of them whole).
    """
    W, H = 21.0, 15.0
    walls = (_outline(W, H) + _box_walls(10.5, 9.5, 7.0, 4.0, 10.0)
             + _box_walls(6.0, 3.0, 0.8, 0.8, 12.0) + _box_walls(12.0, 4.2, 0.8, 0.8, 12.0))
    pos = [(0.2, 0.2), (10.5, 0.2), (20.8, 0.2), (20.8, 7.5), (20.8, 14.8), (10.5, 14.8), (0.2, 14.8), (0.2, 7.5)]
    anchors = [_anchor(f"A{i + 1}", i, x, y) for i, (x, y) in enumerate(pos)]
    zones = [
        _zone("west", "West lobby", _rect(0.0, 0.0, 10.5, 7.5), None),
        _zone("east", "East lobby", _rect(10.5, 0.0, W, 7.5), None),
        _zone("north", "North lobby", [[0.0, 7.5], [7.0, 7.5], [7.0, 11.5], [14.0, 11.5], [14.0, 7.5],
                                       [W, 7.5], [W, H], [0.0, H]], None),
    ]
    aps = _aps([(0.5, 0.5, 2.5), (20.5, 0.5, 2.5), (20.5, 14.5, 2.5), (0.5, 14.5, 2.5),
                (10.5, 0.5, 2.5), (10.5, 14.5, 2.5)])
    rps = _rps([(4.2 + 1.2 * i, 1.2 + 1.2 * j) for j in range(5) for i in range(10)])
    return _deployment("nlos-lobby", "NLOS lobby (seed 001, 2nd case)", width=W, height=H,
                       floor_name="1st floor lobby", walls=walls, anchors=anchors, aps=aps,
                       zones=zones, rps=rps)


def open_area_100m(*, nlos: bool = False) -> dict:
    """Seed 003: a 100 x 100 m area with three anchors (LOS), or with four 10 x 10 m
    obstacles (``nlos=True``, 15 dB each wall) that put many paths in NLOS.

    Invented: anchors at (5, 5), (95, 5), (50, 95) at 2 m; one zone covering the area
    (with all three anchors as its LOS-set when there are no obstacles); reference points on a 10 m grid (outside obstacles);
    no WiFi. Ranges up to ~130 m: use ``CHANNELS["open_area_100m"]`` (max range 150 m).
    """
    W = H = 100.0
    walls = _outline(W, H, 0.0)
    obstacles = [(30.0, 35.0), (70.0, 35.0), (30.0, 70.0), (68.0, 70.0)] if nlos else []
    for cx, cy in obstacles:
        walls += _box_walls(cx, cy, 10.0, 10.0, 15.0)
    anchors = [_anchor("A1", 0, 5.0, 5.0), _anchor("A2", 1, 95.0, 5.0), _anchor("A3", 2, 50.0, 95.0)]
    zones = [_zone("field", "Open area", _rect(0.0, 0.0, W, H), None if nlos else ["A1", "A2", "A3"])]
    grid = [(5.0 + 10 * i, 5.0 + 10 * j) for j in range(10) for i in range(10)]
    grid = [(x, y) for x, y in grid if not any(abs(x - cx) <= 5.5 and abs(y - cy) <= 5.5 for cx, cy in obstacles)]
    site = ("open-100m-nlos", "Open area 100 m (NLOS)") if nlos else ("open-100m", "Open area 100 m (LOS)")
    return _deployment(site[0], site[1], width=W, height=H, floor_name="Area", walls=walls,
                       anchors=anchors, aps=[], zones=zones, rps=_rps(grid))


def open_area_100m_nlos() -> dict:
    """:func:`open_area_100m` with obstacles (``nlos=True``)."""
    return open_area_100m(nlos=True)


def demo_deployment() -> dict:
    """The server's demo site: :func:`five_room_flat` as site ``demo`` ("Demo flat") with
    tags ``sim-1``..``sim-3``."""
    d = five_room_flat()
    d["site"] = {"id": "demo", "name": "Demo flat"}
    d["tags"] = [{"id": f"sim-{i}", "name": f"Simulated tag {i}", "height_m": _TAG_Z_M} for i in (1, 2, 3)]
    return d


def demo_fingerprints(rng: np.random.Generator, *, scans_per_rp: int = 5) -> list[dict]:
    """``wifi_fingerprint`` lines (CONTRACT §5) of the demo site: ``scans_per_rp`` scans
    at each of its 80 reference points, so the WiFi fallback has a radio map."""
    d = demo_deployment()
    return _wifi_survey(d, rng=rng, scans_per_rp=scans_per_rp, wifi_channel=WifiChannel(),
                        t0_s=DEFAULT_T0_S, dt_s=0.5, tag_id="surveyor")


def demo_survey_lines(rng: np.random.Generator, *, density_per_m2: float = 10.0) -> list[dict]:
    """Full demo survey: FAUL ``uwb_fingerprint`` lines plus the WiFi radio map."""
    return survey_lines(demo_deployment(), density_per_m2=density_per_m2, rng=rng)


#: Scenario name -> deployment factory.
SCENARIOS: dict[str, Callable[[], dict]] = {
    "five_room_flat": five_room_flat,
    "los_hall": los_hall,
    "nlos_lobby": nlos_lobby,
    "open_area_100m": open_area_100m,
    "open_area_100m_nlos": open_area_100m_nlos,
    "demo": demo_deployment,
}

#: Scenario name -> the UWB channel to simulate it with (default ``UwbChannel()``).
CHANNELS: dict[str, UwbChannel] = {
    "open_area_100m": UwbChannel(max_range_m=150.0),
    "open_area_100m_nlos": UwbChannel(max_range_m=150.0),
    # Seed 001's sites: 5 cm of static multipath bias, and people passing (seed 001 §4: "a few"
    # in the hall, "a greater number" in the lobby) who block 5 % / 20 % of the ranges, each
    # adding an exponential excess of mean 0.6 m. The lobby, whose stairs hide an ATM and
    # goods, adds a static NLOS excess of 0.6 m per wall, chosen so that plain LSS on all 8
    # anchors scores the paper's (Table III: 1.00 / 0.19 / 1.86 m mean / variance / worst;
    # here 1.02 / 0.24 / 2.15). Nothing else was tuned: Filtered_LSS, WiFi and the
    # selection are what the model then gives (bench/accuracy.py --only seed001).
    "los_hall": UwbChannel(static_bias_sigma_m=0.05, body_block_prob=0.05, body_excess_m=0.6),
    "nlos_lobby": UwbChannel(static_bias_sigma_m=0.05, nlos_static_excess_m=0.6, body_block_prob=0.2,
                             body_excess_m=0.6),
}
#: Seed 001's protocol: a window of this many ranges per anchor per fix (the SVM's input),
#: and this many surveyed windows per reference point to train on.
SEED001_SITES = ("los_hall", "nlos_lobby")
#: Seed 000's protocol (§4.2): every fingerprint and every test vector is the mean of five
#: ranging rounds at its point.
SEED000_SITES = ("five_room_flat",)
SEED000_ROUNDS = 5


def seed000_grid(density_per_m2: float | None = None) -> np.ndarray:
    """Seed 000 §4.2's test grid in zone Z7 of :func:`five_room_flat`: 20 x 36 points 10 cm
    apart (2.0 x 3.6 m, 100 points/m2), as (720, 2) xy; with ``density_per_m2`` the subset a
    survey of that density keeps (50: a checkerboard, 25: every other row and column, 12.5:
    a checkerboard of those, 6.25: every fourth row and column)."""
    i, j = np.meshgrid(np.arange(20), np.arange(36), indexing="ij")
    i, j = i.ravel(), j.ravel()
    keep = {None: np.ones(i.size, bool), 100.0: np.ones(i.size, bool), 50.0: (i + j) % 2 == 0,
            25.0: (i % 2 == 0) & (j % 2 == 0),
            12.5: (i % 2 == 0) & (j % 2 == 0) & ((i // 2 + j // 2) % 2 == 0),
            6.25: (i % 4 == 0) & (j % 4 == 0)}
    if density_per_m2 not in keep:
        raise ValueError(f"Expected density_per_m2 in {sorted(k for k in keep if k)}, got {density_per_m2}")
    xy = np.column_stack([7.75 + 0.1 * i, 0.45 + 0.1 * j])
    return xy[keep[density_per_m2]]
SEED001_SAMPLES_PER_RANGE = 10
SEED001_WINDOWS_PER_RP = 5


# --------------------------------------------------------------------------- site geometry


class _Site:
    """Arrays for one deployment dict: anchors by index, walls per floor, zones."""

    def __init__(self, deployment: dict):
        self.d = deployment
        self.site_id = deployment["site"]["id"]
        self.floors = [f["id"] for f in deployment.get("floors", [])]
        self.walls = {f["id"]: walls_array(f.get("walls") or []) for f in deployment.get("floors", [])}
        anchors = sorted(deployment.get("anchors", []), key=lambda a: a["index"])
        self.anchors = anchors
        self.n_index = (max(a["index"] for a in anchors) + 1) if anchors else 0
        self.anchor_by_id = {a["id"]: a for a in anchors}
        self.zones = deployment.get("zones", [])
        self.aps = deployment.get("wifi_aps", [])
        tags = deployment.get("tags") or []
        self.tag_z_m = float(tags[0].get("height_m", _TAG_Z_M)) if tags else _TAG_Z_M

    def anchors_on(self, floor: str, *, role: str | None = None) -> list[dict]:
        return [a for a in self.anchors if a["floor"] == floor and (role is None or a.get("role", "primary") == role)]

    def zone_of(self, floor: str, xy: np.ndarray) -> list[str | None]:
        xy = np.atleast_2d(xy)
        out: list[str | None] = [None] * xy.shape[0]
        for z in reversed(self.zones):  # first listed zone wins where zones overlap
            if z["floor"] != floor:
                continue
            inside = points_in_polygon(xy, np.asarray(z["polygon"], float))
            for i in np.flatnonzero(inside):
                out[i] = z["id"]
        return out

    def aps_on(self, floor: str) -> list[dict]:
        return [a for a in self.aps if a.get("floor") == floor and "x_m" in a]


def _anchor_xyz(anchors: list[dict]) -> np.ndarray:
    return np.array([[a["x_m"], a["y_m"], a.get("z_m", _ANCHOR_Z_M)] for a in anchors], float).reshape(-1, 3)


def sample_in_polygon(polygon: list | np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` uniform random points (n, 2) inside a polygon (rejection sampling)."""
    poly = np.asarray(polygon, float)
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    out = np.zeros((0, 2))
    while out.shape[0] < n:
        cand = rng.uniform(lo, hi, size=(max(2 * (n - out.shape[0]), 16), 2))
        out = np.vstack([out, cand[points_in_polygon(cand, poly)]])
    return out[:n]


def _r(v: float, nd: int) -> float:
    return round(float(v), nd)


def _rss_dict(aps: list[dict], rss_row: np.ndarray) -> dict[str, float]:
    return {ap["bssid"]: _r(v, 1) for ap, v in zip(aps, rss_row) if np.isfinite(v)}


# --------------------------------------------------------------------------- generators


def _wifi_survey(d: dict, *, rng, scans_per_rp: int, wifi_channel: WifiChannel, t0_s: float,
                 dt_s: float, tag_id: str) -> list[dict]:
    site = _Site(d)
    lines: list[dict] = []
    t = t0_s
    for floor in site.floors:
        aps = site.aps_on(floor)
        rps = [rp for rp in d.get("reference_points", []) if rp["floor"] == floor]
        if not aps or not rps:
            continue
        ap_xyz = np.array([[a["x_m"], a["y_m"], a.get("z_m", 2.5)] for a in aps], float)
        xy = np.array([[rp["x_m"], rp["y_m"]] for rp in rps], float)
        pos = np.repeat(np.column_stack([xy, np.full(len(rps), site.tag_z_m)]), scans_per_rp, axis=0)
        rss = wifi_channel.simulate(pos, ap_xyz, _floor_walls(d, floor), rng=rng)
        for i in range(pos.shape[0]):
            rp = rps[i // scans_per_rp]
            scan = _rss_dict(aps, rss[i])
            if not scan:
                continue
            lines.append({"kind": "wifi_fingerprint", "tag_id": tag_id, "site_id": site.site_id,
                          "timestamp": _r(t, 3), "x_m": rp["x_m"], "y_m": rp["y_m"], "floor": floor,
                          "rp_id": rp["id"], "rss": scan})
            t += dt_s
    return lines


def _range_entry(anchor_id: str, samples_m: np.ndarray, rx_dbm: np.ndarray, fp_dbm: np.ndarray, *,
                 with_samples: bool) -> dict:
    """One CONTRACT §3 range of ``samples_m`` (some finite): their mean as the distance, the
    finite samples when asked, the mean powers."""
    finite = samples_m[np.isfinite(samples_m)]
    entry = {"anchor_id": anchor_id, "distance_m": _r(finite.mean(), 4)}
    if with_samples:
        entry["samples_m"] = [_r(v, 4) for v in finite]
    entry["rx_power_dbm"] = _r(np.nanmean(rx_dbm), 2)
    entry["fp_power_dbm"] = _r(np.nanmean(fp_dbm), 2)
    return entry


def _uwb_window_survey(d: dict, *, rng, channel: UwbChannel, windows_per_rp: int, samples_per_range: int,
                       t0_s: float, dt_s: float, tag_id: str) -> list[dict]:
    """Seed 001's UWB offline phase: at each reference point, ``windows_per_rp``
    ``uwb_fingerprint`` reports whose ranges carry ``samples_per_range`` samples (the SVMs'
    windows), with the point's coordinates and zone (primary anchors only)."""
    site = _Site(d)
    lines: list[dict] = []
    t = t0_s
    for floor in site.floors:
        anchors = site.anchors_on(floor, role="primary")
        rps = [rp for rp in d.get("reference_points", []) if rp["floor"] == floor]
        if len(anchors) < 3 or not rps:
            continue
        xy = np.array([[rp["x_m"], rp["y_m"]] for rp in rps], float)
        zone_ids = site.zone_of(floor, xy)
        segs, _ = site.walls[floor]
        k = samples_per_range
        for i, rp in enumerate(rps):
            if zone_ids[i] is None:
                continue
            tags = np.repeat([[xy[i, 0], xy[i, 1], site.tag_z_m]], windows_per_rp * k, axis=0)
            obs = channel.simulate(tags, _anchor_xyz(anchors), segs, rng=rng)
            for w in range(windows_per_rp):
                ranges = []
                for j, a in enumerate(anchors):
                    col = obs.ranges_m[w * k:(w + 1) * k, j]
                    ok = np.isfinite(col)
                    if ok.sum() < 2:
                        continue
                    rows = slice(w * k, (w + 1) * k)
                    ranges.append(_range_entry(a["id"], col, obs.rx_power_dbm[rows, j], obs.fp_power_dbm[rows, j],
                                               with_samples=True))
                if len(ranges) >= 3:
                    lines.append({"kind": "uwb_fingerprint", "tag_id": tag_id, "site_id": site.site_id,
                                  "timestamp": _r(t, 3), "ranges": ranges, "zone": zone_ids[i], "floor": floor,
                                  "x_m": rp["x_m"], "y_m": rp["y_m"]})
                    t += dt_s
    return lines


def _floor_walls(d: dict, floor: str) -> list[dict]:
    """The wall dicts of one floor of a deployment."""
    for f in d.get("floors", []):
        if f["id"] == floor:
            return f.get("walls") or []
    return []


def survey_lines(
    deployment: dict,
    *,
    density_per_m2: float,
    rng: np.random.Generator,
    auxiliary: bool = True,
    channel: UwbChannel | None = None,
    wifi_channel: WifiChannel | None = None,
    scans_per_rp: int = 5,
    rounds_per_point: int = 1,
    points: dict[str, np.ndarray] | None = None,
    windows_per_rp: int = 0,
    samples_per_range: int = 10,
    tag_id: str = "surveyor",
    t0_s: float = DEFAULT_T0_S,
    dt_s: float = 0.1,
) -> list[dict]:
    """The training file of a site (CONTRACT §5): a FAUL survey plus a WiFi radio map.

    FAUL survey (seed 000 §3.4): zone by zone, auxiliary anchors in the secondary
    placeholders of that zone's LOS-set (``auxiliary=True``), ``round(density_per_m2 *
    area)`` uniform random points in the zone, one ``uwb_fingerprint`` line per point
    holding the full distance vector ``distances_m`` (element i = anchor with index i;
    0 = not measured: out of range, dropped, or an empty placeholder) and the zone label,
    no coordinates. Vectors with fewer than 3 distances are not written. With
    ``rounds_per_point`` > 1 each vector is the mean of that many ranging rounds at its
    point (seed 000 §4.2 averages five), an anchor counted where any round measured it.
    ``points`` ({zone id: (n, 2) xy}) surveys those zones at the given points instead of
    random ones (seed 000 §4.2's grid in Z7).

    WiFi: ``scans_per_rp`` ``wifi_fingerprint`` scans at each reference point when the
    floor has APs with positions (survey device: no device offset).

    UWB windows (seed 001, ``windows_per_rp`` > 0): that many ``uwb_fingerprint`` reports at
    each reference point, each range with ``samples_per_range`` samples, coordinates and zone:
    the labelled windows seed 001's per-anchor LOS/NLOS SVMs train on.
    """
    if density_per_m2 <= 0:
        raise ValueError(f"Expected density_per_m2 > 0, got {density_per_m2}")
    channel = channel or UwbChannel()
    wifi_channel = wifi_channel or WifiChannel()
    site = _Site(deployment)
    lines: list[dict] = []
    t = t0_s
    if site.anchors:
        for zone in site.zones:
            floor = zone["floor"]
            poly = np.asarray(zone["polygon"], float)
            given = None if points is None else points.get(zone["id"])
            n = len(given) if given is not None else int(round(density_per_m2 * polygon_area_m2(poly)))
            if n == 0:
                continue
            present = site.anchors_on(floor, role="primary")
            if auxiliary:
                present += [site.anchor_by_id[a] for a in zone.get("los_set", [])
                            if site.anchor_by_id[a].get("role") == "secondary"]
            if not present:
                continue
            xy = np.asarray(given, float)[:, :2] if given is not None else sample_in_polygon(poly, n, rng)
            rounds = max(int(rounds_per_point), 1)
            tags = np.repeat(np.column_stack([xy, np.full(n, site.tag_z_m)]), rounds, axis=0)
            segs, _ = site.walls[floor]
            obs = channel.simulate(tags, _anchor_xyz(present), segs, rng=rng)
            ranges = obs.ranges_m.reshape(n, rounds, -1)
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all rounds lost: NaN
                mean_ranges = np.nanmean(ranges, axis=1)
            idx = np.array([a["index"] for a in present])
            for i in range(n):
                vec = np.zeros(site.n_index)
                r = mean_ranges[i]
                ok = np.isfinite(r)
                if ok.sum() < 3:
                    continue
                vec[idx[ok]] = np.round(r[ok], 4)
                # Where the survey point was: FAUL ignores it (its fingerprints need no ground
                # truth); the labelled baselines (seed 000's C-kNN, seed 003's FPE) use it.
                lines.append({"kind": "uwb_fingerprint", "tag_id": tag_id, "site_id": site.site_id,
                              "timestamp": _r(t, 3), "distances_m": vec.tolist(), "zone": zone["id"],
                              "floor": zone["floor"], "x_m": _r(xy[i, 0], 4), "y_m": _r(xy[i, 1], 4)})
                t += dt_s
    if windows_per_rp > 0:
        lines += _uwb_window_survey(deployment, rng=rng, channel=channel, windows_per_rp=windows_per_rp,
                                    samples_per_range=samples_per_range, t0_s=t + 1.0, dt_s=dt_s, tag_id=tag_id)
        t = lines[-1]["timestamp"] if lines else t
    lines += _wifi_survey(deployment, rng=rng, scans_per_rp=scans_per_rp, wifi_channel=wifi_channel,
                          t0_s=t + 1.0, dt_s=0.5, tag_id=tag_id)
    return lines


def _plos_members(site: _Site, zone: dict, plos: int) -> tuple[set[str], set[str]]:
    """LOS-set members to (keep, annul) for a p-PLOS case: keep p members, primaries first
    (seed 000 §4.2 annuls AP 15, then 16, then the primary 6)."""
    los = list(zone.get("los_set") or [])
    ordered = [a for a in los if site.anchor_by_id[a].get("role") == "primary"]
    ordered += [a for a in los if site.anchor_by_id[a].get("role") == "secondary"]
    keep = set(ordered[:plos])
    return keep, set(los) - keep


def test_lines(
    deployment: dict,
    *,
    rng: np.random.Generator,
    points: np.ndarray | None = None,
    n_per_rp: int | None = None,
    n_points: int = 200,
    plos: int | None = None,
    wifi: bool = True,
    tag_id: str = "t1",
    zones: list[str] | None = None,
    channel: UwbChannel | None = None,
    wifi_channel: WifiChannel | None = None,
    samples_per_range: int = 0,
    as_vector: bool = False,
    t0_s: float = DEFAULT_T0_S,
    dt_s: float = 0.2,
    floor: str | None = None,
) -> list[dict]:
    """Replay lines (CONTRACT §5) with ground truth: ``kind: "uwb"`` reports and, when the
    floor has APs and ``wifi`` is set, a ``kind: "wifi"`` scan at each test point.

    Test points, in order of precedence: ``points`` (n, 2) on ``floor``; ``n_per_rp`` fixes
    at every reference point (seed 001's metric: 30 per RP); ``n_points`` uniform random
    points over the zones (area-weighted; ``zones`` restricts them).

    Each test point is its own static experiment, as in the papers, so each gets its own tag
    (``{tag_id}-{rp_id}`` per reference point, ``{tag_id}-{i}`` per random point): a tracker
    then filters a tag standing still instead of one teleporting between points.
    ``walk_lines`` makes the moving-tag files.

    Online, only PRIMARY anchors range (secondary placeholders are empty). With
    ``plos=p`` the lines are seed 000's p-PLOS test cases: in the point's zone exactly p
    members of the LOS-set are measured, primaries first; LOS-set primaries beyond p are
    annulled, and where the zone has fewer than p primaries, auxiliary anchors stay in its
    secondary placeholders (as in seed 000 §4.2, where the 3-PLOS case of Z7 has anchors
    in APs 6, 15 and 16). Points outside a zone with a LOS-set are skipped, and there is
    no random dropout, so each line holds exactly p LOS-set distances.

    Each uwb line holds ``ranges`` (anchor_id, distance_m, rx_power_dbm, fp_power_dbm;
    ``samples_m`` too when ``samples_per_range`` > 1) or, with ``as_vector``, the FAUL
    vector ``distances_m``. Reports with no range are not written.
    """
    if plos is not None and not 0 <= plos <= 3:
        raise ValueError(f"Expected plos in 0..3 or None, got {plos}")
    channel = channel or UwbChannel()
    if plos is not None:
        channel = dataclasses.replace(channel, dropout_prob=0.0)
    wifi_channel = wifi_channel or WifiChannel()
    site = _Site(deployment)
    floor = floor or (site.floors[0] if site.floors else "f0")

    # --- test points: list of (floor, xy (n, 2))
    if points is not None:
        xy = np.atleast_2d(np.asarray(points, float))[:, :2]
        floors = [floor] * xy.shape[0]
        point_tags = [f"{tag_id}-{i}" for i in range(xy.shape[0])]
    elif n_per_rp is not None:
        rps = deployment.get("reference_points", [])
        if not rps:
            raise ValueError("Expected reference_points in the deployment for n_per_rp, got none")
        xy = np.repeat(np.array([[rp["x_m"], rp["y_m"]] for rp in rps], float), n_per_rp, axis=0)
        floors = [rp["floor"] for rp in rps for _ in range(n_per_rp)]
        point_tags = [f"{tag_id}-{rp['id']}" for rp in rps for _ in range(n_per_rp)]
    else:
        zl = [z for z in site.zones if zones is None or z["id"] in zones]
        if not zl:
            raise ValueError(f"Expected zones to draw test points from, got none (zones={zones})")
        areas = np.array([polygon_area_m2(np.asarray(z["polygon"], float)) for z in zl])
        counts = rng.multinomial(n_points, areas / areas.sum())
        parts = [sample_in_polygon(z["polygon"], c, rng) for z, c in zip(zl, counts)]
        xy = np.vstack(parts) if parts else np.zeros((0, 2))
        floors = [z["floor"] for z, c in zip(zl, counts) for _ in range(c)]
        order = rng.permutation(xy.shape[0])
        xy, floors = xy[order], [floors[i] for i in order]
        point_tags = [f"{tag_id}-{i}" for i in range(xy.shape[0])]

    n = xy.shape[0]
    zone_ids: list[str | None] = [None] * n
    for f in set(floors):
        sel = [i for i in range(n) if floors[i] == f]
        for i, z in zip(sel, site.zone_of(f, xy[sel])):
            zone_ids[i] = z
    zone_by_id = {z["id"]: z for z in site.zones}
    device_offset_db = wifi_channel.draw_device_offset(rng) if wifi else 0.0
    n_draws = max(samples_per_range, 1)

    lines: list[dict] = []
    seq = 0
    for i in range(n):
        f, zid = floors[i], zone_ids[i]
        present = site.anchors_on(f, role="primary")
        if plos is not None:
            zone = zone_by_id.get(zid) if zid else None
            if zone is None or not zone.get("los_set"):
                continue
            keep, annul = _plos_members(site, zone, plos)
            present = [a for a in present if a["id"] not in annul]
            present += [site.anchor_by_id[a] for a in sorted(keep) if site.anchor_by_id[a].get("role") == "secondary"]
        t = t0_s + i * dt_s
        truth = {"x_m": _r(xy[i, 0], 4), "y_m": _r(xy[i, 1], 4), "z_m": site.tag_z_m, "floor": f, "zone": zid}
        # The scan comes first: a UWB report then finds its epoch's scan (seed 001 pairs them).
        aps = site.aps_on(f)
        if wifi and aps:
            ap_xyz = np.array([[a["x_m"], a["y_m"], a.get("z_m", 2.5)] for a in aps], float)
            rss = wifi_channel.simulate([[xy[i, 0], xy[i, 1], site.tag_z_m]], ap_xyz, _floor_walls(deployment, f),
                                        rng=rng, device_offset_db=device_offset_db)[0]
            scan = _rss_dict(aps, rss)
            if scan:
                lines.append({"kind": "wifi", "tag_id": point_tags[i], "site_id": site.site_id,
                              "timestamp": _r(t, 3), "rss": scan, "truth": dict(truth)})
        if present:
            tag = np.repeat([[xy[i, 0], xy[i, 1], site.tag_z_m]], n_draws, axis=0)
            segs, _ = site.walls[f]
            obs = channel.simulate(tag, _anchor_xyz(present), segs, rng=rng)
            r_all = obs.ranges_m
            line = {"kind": "uwb", "tag_id": point_tags[i], "site_id": site.site_id, "timestamp": _r(t + dt_s / 2, 3),
                    "gateway_id": "sim-gw", "seq": seq}
            if as_vector:
                vec = np.zeros(site.n_index)
                for j, a in enumerate(present):
                    col = r_all[:, j]
                    if np.isfinite(col).any():
                        vec[a["index"]] = _r(np.nanmean(col), 4)
                has_data = bool(np.any(vec > 0))
                line["distances_m"] = vec.tolist()
            else:
                ranges = []
                for j, a in enumerate(present):
                    col = r_all[:, j]
                    okc = np.isfinite(col)
                    if not okc.any():
                        continue
                    ranges.append(_range_entry(a["id"], col, obs.rx_power_dbm[:, j], obs.fp_power_dbm[:, j],
                                               with_samples=samples_per_range > 1))
                has_data = bool(ranges)
                line["ranges"] = ranges
            if has_data:
                line["truth"] = truth
                lines.append(line)
                seq += 1
    return lines


test_lines.__test__ = False  # not a pytest test when imported into a test module


def walk_lines(
    deployment: dict,
    *,
    duration_s: float,
    rng: np.random.Generator,
    rate_hz: float = 5.0,
    n_tags: int = 1,
    wifi_every: int = 5,
    channel: UwbChannel | None = None,
    wifi_channel: WifiChannel | None = None,
    t0_s: float = DEFAULT_T0_S,
) -> list[dict]:
    """Replay lines of tags walking (:class:`~app.simulation.walker.Walker`) for tracking
    tests: a ``uwb`` report per tag per tick at ``rate_hz`` (primary anchors only) and a
    ``wifi`` scan every ``wifi_every`` ticks, each with the true position at that instant.
    Tag ids ``t1``, ``t2``, ...
    """
    from app.simulation.walker import Walker  # noqa: PLC0415 - keeps the import graph flat

    if rate_hz <= 0 or duration_s < 0:
        raise ValueError(f"Expected rate_hz > 0 and duration_s >= 0, got {rate_hz}, {duration_s}")
    channel = channel or UwbChannel()
    wifi_channel = wifi_channel or WifiChannel()
    tag_ids = [f"t{i + 1}" for i in range(n_tags)]
    walker = Walker(deployment, n_tags=n_tags, rng=rng, tag_ids=tag_ids)
    site = _Site(deployment)
    f = walker.floor
    anchors = site.anchors_on(f, role="primary")
    aps = site.aps_on(f)
    ap_xyz = np.array([[a["x_m"], a["y_m"], a.get("z_m", 2.5)] for a in aps], float).reshape(-1, 3)
    segs, _ = site.walls[f]
    offsets = [wifi_channel.draw_device_offset(rng) for _ in tag_ids]
    dt_s = 1.0 / rate_hz
    lines: list[dict] = []
    seq = 0
    for tick in range(int(round(duration_s * rate_hz))):
        pos = walker.step(dt_s if tick else 0.0)
        t = t0_s + tick * dt_s
        zids = site.zone_of(f, pos[:, :2])
        obs = channel.simulate(pos, _anchor_xyz(anchors), segs, rng=rng) if anchors else None
        scans: list[dict] = []  # after the tick's uwb lines, to keep time order
        for k, tag in enumerate(tag_ids):
            truth = {"x_m": _r(pos[k, 0], 4), "y_m": _r(pos[k, 1], 4), "z_m": _r(pos[k, 2], 3), "floor": f,
                     "zone": zids[k]}
            if obs is not None:
                ranges = [{"anchor_id": a["id"], "distance_m": _r(obs.ranges_m[k, j], 4),
                           "rx_power_dbm": _r(obs.rx_power_dbm[k, j], 2), "fp_power_dbm": _r(obs.fp_power_dbm[k, j], 2)}
                          for j, a in enumerate(anchors) if np.isfinite(obs.ranges_m[k, j])]
                if ranges:
                    lines.append({"kind": "uwb", "tag_id": tag, "site_id": site.site_id, "timestamp": _r(t, 3),
                                  "gateway_id": "sim-gw", "seq": seq, "ranges": ranges, "truth": truth})
                    seq += 1
            if aps and wifi_every and tick % wifi_every == 0:
                rss = wifi_channel.simulate(pos[k:k + 1], ap_xyz, _floor_walls(deployment, f), rng=rng,
                                            device_offset_db=offsets[k])[0]
                scan = _rss_dict(aps, rss)
                if scan:
                    scans.append({"kind": "wifi", "tag_id": tag, "site_id": site.site_id,
                                  "timestamp": _r(t + 0.001, 3), "rss": scan, "truth": dict(truth)})
        lines += scans
    return lines


# --------------------------------------------------------------------------- files


def write_jsonl(path: str | Path, lines: list[dict]) -> Path:
    """Write dicts as JSON Lines (one compact object per line)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", encoding="utf-8") as fh:
        for line in lines:
            fh.write(json.dumps(line, separators=(",", ":")) + "\n")
    return path


def write_scenario(
    name: str,
    out_dir: str | Path,
    *,
    seed: int = 0,
    density_per_m2: float = 25.0,
    n_per_rp: int | None = None,
    n_points: int = 500,
    wifi: bool = True,
    plos_files: bool | None = None,
) -> dict[str, Path]:
    """Write ``deployment.json``, ``train.jsonl`` and ``test.jsonl`` of a scenario to
    ``out_dir``, plus ``test_{p}plos.jsonl`` (p = 3..0) where the site has secondary
    placeholders (the FAUL cases; ``plos_files`` forces it on or off).

    ``test.jsonl`` holds 30 fixes per reference point for the seed 001 sites (``los_hall``,
    ``nlos_lobby``; ``n_per_rp`` overrides) and ``n_points`` random points otherwise.
    Returns the written paths by role.
    """
    if name not in SCENARIOS:
        raise ValueError(f"Expected a scenario in {sorted(SCENARIOS)}, got {name!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    d = SCENARIOS[name]()
    channel = CHANNELS.get(name, UwbChannel())
    rng = np.random.default_rng(seed)
    paths: dict[str, Path] = {}
    p = out / "deployment.json"
    p.write_text(json.dumps(d, indent=2) + "\n", encoding="utf-8")
    paths["deployment"] = p
    seed001 = name in SEED001_SITES
    rounds = SEED000_ROUNDS if name in SEED000_SITES else 1
    paths["train"] = write_jsonl(out / "train.jsonl", survey_lines(
        d, density_per_m2=density_per_m2, rng=rng, channel=channel, rounds_per_point=rounds,
        windows_per_rp=SEED001_WINDOWS_PER_RP if seed001 else 0, samples_per_range=SEED001_SAMPLES_PER_RANGE))
    if n_per_rp is None and seed001:
        n_per_rp = 30
    t0 = DEFAULT_T0_S + 86_400.0  # a day after the survey
    paths["test"] = write_jsonl(out / "test.jsonl",
                                test_lines(d, rng=rng, n_per_rp=n_per_rp, n_points=n_points, wifi=wifi,
                                           channel=channel, t0_s=t0,
                                           samples_per_range=SEED001_SAMPLES_PER_RANGE if seed001 else 0))
    has_secondaries = any(a.get("role") == "secondary" for a in d.get("anchors", []))
    if plos_files if plos_files is not None else has_secondaries:
        for plos in (3, 2, 1, 0):
            paths[f"test_{plos}plos"] = write_jsonl(
                out / f"test_{plos}plos.jsonl",
                test_lines(d, rng=rng, n_points=n_points, plos=plos, wifi=False, channel=channel, t0_s=t0,
                           samples_per_range=rounds if rounds > 1 else 0))
    return paths

