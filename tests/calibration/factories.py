"""Sites and anchor ranges for the calibration API and CLI tests."""

from __future__ import annotations

import copy

import numpy as np

from app.simulation.anchor_ranging import anchor_range_lines, misplace_anchors
from app.simulation.scenarios import five_room_flat

PINS = ["P1", "P4", "P6"]


def flat_site(site_id: str, *, walls: bool = False) -> dict:
    """The demo flat's 16 anchors as site ``site_id`` (no tags: tags are global), without
    its inner walls unless asked (every link LOS)."""
    d = five_room_flat()
    d["site"] = {"id": site_id, "name": f"Flat {site_id}"}
    d["tags"] = []
    if not walls:
        d["floors"][0]["walls"] = []
    return d


def rough(truth: dict, *, seed: int = 1, sigma_m: float = 0.5) -> dict:
    """``truth`` with every anchor but the pins moved (the positions typed by hand)."""
    return misplace_anchors(truth, keep=set(PINS), sigma_m=sigma_m, rng=np.random.default_rng(seed))


def range_lines(truth: dict, *, seed: int = 2, rounds: int = 5, t0_s: float = 1_765_704_000.0) -> list[dict]:
    return anchor_range_lines(truth, rng=np.random.default_rng(seed), rounds=rounds, t0_s=t0_s)


def positions(doc: dict) -> dict[str, tuple[float, float, float]]:
    return {a["id"]: (a["x_m"], a["y_m"], a["z_m"]) for a in doc["anchors"]}


def moved(doc: dict, anchor_id: str, dx_m: float) -> dict:
    d = copy.deepcopy(doc)
    for a in d["anchors"]:
        if a["id"] == anchor_id:
            a["x_m"] = round(a["x_m"] + dx_m, 3)
    return d
