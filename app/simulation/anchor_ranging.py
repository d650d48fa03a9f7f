"""Simulated anchor-to-anchor ranging, the input of anchor self-calibration (CONTRACT §10).

Anchors range each other in rounds; every round is one draw of :class:`UwbChannel` with the
anchors on both sides (DW1000-like: LOS noise sigma 3.5 cm, a positive excess per wall
crossed plus a multipath tail, first-path power falling behind walls, dropouts beyond range
or behind more than ``max_walls`` walls). Two-way ranging between two anchors gives one
distance per round, so a pair's sample is the (i < j) entry.

NLOS on purpose: :func:`link_obstacles` puts short obstacles (a cabinet, a pillar, a shelf
end: 0.6 m segments) across randomly chosen links until a given share of the links in range
is NLOS, so a layout without walls can be tested with, say, 20 % NLOS links through the
same channel model.

Layouts: :func:`flat_anchors` (the demo flat's 16 anchors, seed 000's five-room apartment)
and :func:`warehouse_deployment` (a grid of ceiling anchors in a hall).
Everything random comes from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from app.estimation.geometry import count_wall_crossings
from app.simulation.channel import UwbChannel, walls_array
from app.simulation.scenarios import DEFAULT_T0_S, five_room_flat

__all__ = [
    "AnchorRangeSamples",
    "simulate_anchor_ranges",
    "link_obstacles",
    "flat_anchors",
    "warehouse_deployment",
    "anchor_range_lines",
    "misplace_anchors",
]


@dataclass(frozen=True)
class AnchorRangeSamples:
    """Range samples between anchors, one row per sample.

    pairs : (k, 2) int, the two anchors (i < j).
    distance_m, rx_power_dbm, fp_power_dbm, timestamp_s : (k,) float.
    nlos : (n, n) bool, symmetric: the pair's straight path crosses a wall or obstacle.
    in_range : (n, n) bool, symmetric: the pair can range at all (within ``max_range_m``
        and behind at most ``max_walls`` walls).
    """

    pairs: np.ndarray
    distance_m: np.ndarray
    rx_power_dbm: np.ndarray
    fp_power_dbm: np.ndarray
    timestamp_s: np.ndarray
    nlos: np.ndarray
    in_range: np.ndarray

    @property
    def nlos_link_share(self) -> float:
        """Share of the pairs in range that are NLOS."""
        iu = np.triu_indices(self.nlos.shape[0], 1)
        r = self.in_range[iu]
        return float(self.nlos[iu][r].mean()) if r.any() else 0.0


def _walls(walls) -> np.ndarray:
    if walls is None:
        return np.zeros((0, 2, 2))
    if isinstance(walls, list):
        return walls_array(walls)[0]
    return np.asarray(walls, float).reshape(-1, 2, 2)


def _reach(anchors_m: np.ndarray, walls_m: np.ndarray, channel: UwbChannel) -> tuple[np.ndarray, np.ndarray]:
    """(n, n) walls crossed and (n, n) in range for every pair."""
    n = anchors_m.shape[0]
    k = (count_wall_crossings(anchors_m[:, :2], anchors_m[:, :2], walls_m).sum(axis=2)
         if walls_m.shape[0] else np.zeros((n, n), dtype=int))
    dist = np.linalg.norm(anchors_m[:, None, :] - anchors_m[None, :, :], axis=2)
    in_range = (dist <= channel.max_range_m) & (k <= channel.max_walls) & ~np.eye(n, dtype=bool)
    return k, in_range


def simulate_anchor_ranges(
    anchors_m: np.ndarray,
    walls=None,
    *,
    rng: np.random.Generator,
    rounds: int = 20,
    channel: UwbChannel | None = None,
    t0_s: float = DEFAULT_T0_S,
    round_interval_s: float = 0.2,
) -> AnchorRangeSamples:
    """``rounds`` rounds of every anchor ranging every other one.

    Parameters
    ----------
    anchors_m : (n, 3) float, the anchors' true positions.
    walls : deployment wall dicts, (w, 2, 2) segments, or None.
    rng : numpy Generator.
    rounds : int >= 1, samples per pair (fewer where a round drops out).
    channel : UwbChannel (default: the DW1000-like defaults).
    t0_s, round_interval_s : timestamps of the rounds (epoch seconds).
    """
    anchors = np.asarray(anchors_m, float)
    if anchors.ndim != 2 or anchors.shape[1] != 3 or anchors.shape[0] < 2:
        raise ValueError(f"Expected anchors_m of shape (n >= 2, 3), got {anchors.shape}")
    if int(rounds) < 1:
        raise ValueError(f"Expected rounds >= 1, got {rounds}")
    channel = channel or UwbChannel()
    walls_m = _walls(walls)
    n = anchors.shape[0]
    iu, ju = np.triu_indices(n, 1)
    out = {"pairs": [], "d": [], "rx": [], "fp": [], "t": []}
    nlos = np.zeros((n, n), dtype=bool)
    for r in range(int(rounds)):
        obs = channel.simulate(anchors, anchors, walls_m, rng=rng)
        d = obs.ranges_m[iu, ju]
        ok = np.isfinite(d)
        out["pairs"].append(np.column_stack([iu[ok], ju[ok]]))
        out["d"].append(d[ok])
        out["rx"].append(obs.rx_power_dbm[iu, ju][ok])
        out["fp"].append(obs.fp_power_dbm[iu, ju][ok])
        out["t"].append(np.full(ok.sum(), t0_s + r * round_interval_s))
        nlos = obs.is_nlos
    _, in_range = _reach(anchors, walls_m, channel)
    return AnchorRangeSamples(
        pairs=np.concatenate(out["pairs"]).astype(np.int64),
        distance_m=np.concatenate(out["d"]),
        rx_power_dbm=np.concatenate(out["rx"]),
        fp_power_dbm=np.concatenate(out["fp"]),
        timestamp_s=np.concatenate(out["t"]),
        nlos=nlos | nlos.T,
        in_range=in_range,
    )


def link_obstacles(
    anchors_m: np.ndarray,
    walls=None,
    *,
    nlos_share: float,
    rng: np.random.Generator,
    channel: UwbChannel | None = None,
    length_m: float = 0.6,
) -> list[dict]:
    """Obstacles (wall dicts, 0.6 m segments) across randomly chosen LOS links, added one at
    a time until at least ``nlos_share`` of the pairs in range are NLOS (an obstacle may
    block other links too; they count). Returns the obstacles only: pass
    ``walls + obstacles`` to :func:`simulate_anchor_ranges`."""
    if not 0.0 <= nlos_share < 1.0:
        raise ValueError(f"Expected 0 <= nlos_share < 1, got {nlos_share}")
    channel = channel or UwbChannel()
    anchors = np.asarray(anchors_m, float)
    walls_m = _walls(walls)
    k, in_range = _reach(anchors, walls_m, channel)
    iu, ju = np.triu_indices(anchors.shape[0], 1)
    reach = in_range[iu, ju]
    blocked = (k[iu, ju] > 0) & reach
    obstacles: list[dict] = []
    while reach.any() and blocked[reach].mean() < nlos_share:
        choice = rng.choice(np.flatnonzero(reach & ~blocked))
        a, b = anchors[iu[choice], :2], anchors[ju[choice], :2]
        centre = a + rng.uniform(0.3, 0.7) * (b - a)
        along = (b - a) / np.linalg.norm(b - a)
        normal = np.array([-along[1], along[0]])
        seg = np.array([centre - 0.5 * length_m * normal, centre + 0.5 * length_m * normal])
        crossed = count_wall_crossings(anchors[:, :2], anchors[:, :2], seg[None])[:, :, 0]
        blocked |= crossed[iu, ju] & reach
        blocked[choice] = True  # the chosen link is blocked by construction
        obstacles.append({"from": [float(seg[0, 0]), float(seg[0, 1])], "to": [float(seg[1, 0]), float(seg[1, 1])],
                          "attenuation_db": 5.0})
    return obstacles


def flat_anchors() -> tuple[np.ndarray, list[str], list[dict]]:
    """The demo flat's anchors (seed 000's apartment: 6 primaries, 10 secondaries, all at
    2 m): positions (16, 3), ids, and the flat's walls."""
    d = five_room_flat()
    anchors = d["anchors"]
    xyz = np.array([[a["x_m"], a["y_m"], a["z_m"]] for a in anchors], float)
    return xyz, [a["id"] for a in anchors], d["floors"][0]["walls"]


def warehouse_deployment(*, columns: int = 6, rows: int = 4, spacing_m: float = 12.0, height_m: float = 6.0,
                         margin_m: float = 2.0) -> dict:
    """A warehouse hall as a deployment: ``columns x rows`` anchors on a grid ``spacing_m``
    apart at ceiling height, ids ``W1``.. row by row from the south-west corner, no walls
    inside (the racks' NLOS comes from :func:`link_obstacles` where wanted)."""
    width = (columns - 1) * spacing_m + 2 * margin_m
    depth = (rows - 1) * spacing_m + 2 * margin_m
    anchors = []
    for r in range(rows):
        for c in range(columns):
            i = r * columns + c
            anchors.append({"id": f"W{i + 1}", "index": i, "floor": "f0", "x_m": margin_m + c * spacing_m,
                            "y_m": margin_m + r * spacing_m, "z_m": float(height_m), "role": "primary"})
    return {
        "version": 1,
        "site": {"id": "warehouse", "name": "Warehouse hall"},
        "floors": [{"id": "f0", "level": 0, "name": "Hall", "floorplan": {"width_m": width, "height_m": depth},
                    "walls": []}],
        "anchors": anchors,
        "tags": [{"id": "forklift-1", "name": "Forklift", "height_m": 2.0}],
    }


def anchor_range_lines(
    deployment: dict,
    *,
    rng: np.random.Generator,
    rounds: int = 20,
    floor: str | None = None,
    nlos_share: float = 0.0,
    channel: UwbChannel | None = None,
    t0_s: float = DEFAULT_T0_S,
) -> list[dict]:
    """CONTRACT §10 range lines ``{"from", "to", "distance_m", "timestamp", "rx_power_dbm",
    "fp_power_dbm"}`` between the anchors of one floor (default: the first floor with
    anchors), through that floor's walls plus obstacles for ``nlos_share``."""
    anchors = deployment.get("anchors", [])
    if floor is None:
        floor = next((a["floor"] for a in anchors), None)
    on_floor = [a for a in anchors if a["floor"] == floor]
    if len(on_floor) < 2:
        raise ValueError(f"floor {floor!r} has {len(on_floor)} anchors; ranging needs at least 2")
    walls = next((f.get("walls", []) for f in deployment.get("floors", []) if f["id"] == floor), [])
    xyz = np.array([[a["x_m"], a["y_m"], a.get("z_m", 2.0)] for a in on_floor], float)
    if nlos_share > 0:
        walls = list(walls) + link_obstacles(xyz, walls, nlos_share=nlos_share, rng=rng, channel=channel)
    s = simulate_anchor_ranges(xyz, walls, rng=rng, rounds=rounds, channel=channel, t0_s=t0_s)
    ids = [a["id"] for a in on_floor]
    return [
        {"from": ids[i], "to": ids[j], "distance_m": round(float(d), 4), "timestamp": round(float(t), 3),
         "rx_power_dbm": round(float(rx), 2), "fp_power_dbm": round(float(fp), 2)}
        for (i, j), d, t, rx, fp in zip(s.pairs, s.distance_m, s.timestamp_s, s.rx_power_dbm, s.fp_power_dbm)
    ]


def misplace_anchors(deployment: dict, *, keep: set[str] | frozenset[str], sigma_m: float,
                     rng: np.random.Generator) -> dict:
    """A copy of ``deployment`` whose anchors, except ``keep``, are moved by Gaussian errors
    of ``sigma_m`` in x and y (kept on their floor's plan): the rough positions an
    integrator typed before calibrating."""
    d = copy.deepcopy(deployment)
    size = {f["id"]: f.get("floorplan") for f in d.get("floors", [])}
    for a in d.get("anchors", []):
        if a["id"] in keep:
            continue
        dx, dy = rng.normal(0.0, sigma_m, 2)
        x, y = a["x_m"] + dx, a["y_m"] + dy
        plan = size.get(a["floor"])
        if plan:
            x = min(max(x, 0.0), plan["width_m"])
            y = min(max(y, 0.0), plan["height_m"])
        a["x_m"], a["y_m"] = round(x, 3), round(y, 3)
    return d
