"""The anchor-to-anchor ranging simulator: the channel's LOS noise and NLOS excess, obstacles
that reach the NLOS share asked for, and files in CONTRACT §10's shape."""

from __future__ import annotations

import numpy as np
import pytest

from app.deployment.schemas import DeploymentDocument
from app.deployment.validation import validate_deployment
from app.simulation.anchor_ranging import (
    anchor_range_lines,
    flat_anchors,
    link_obstacles,
    misplace_anchors,
    simulate_anchor_ranges,
    warehouse_deployment,
)
from app.simulation.channel import UwbChannel
from app.simulation.scenarios import demo_deployment


def test_los_ranges_carry_the_channels_noise():
    xyz, _, _ = flat_anchors()
    s = simulate_anchor_ranges(xyz, None, rng=np.random.default_rng(0), rounds=40)
    assert (s.pairs[:, 0] < s.pairs[:, 1]).all() and not s.nlos.any()
    true = np.linalg.norm(xyz[s.pairs[:, 0]] - xyz[s.pairs[:, 1]], axis=1)
    err = s.distance_m - true
    assert abs(err.mean()) < 0.003 and err.std() == pytest.approx(UwbChannel().los_sigma_m, rel=0.05)
    _, counts = np.unique(s.pairs, axis=0, return_counts=True)
    assert counts.size == 120 and counts.min() >= 34 and counts.max() == 40  # 2 % dropouts
    assert np.all(np.diff(np.unique(s.timestamp_s)) > 0)
    assert (s.rx_power_dbm - s.fp_power_dbm < 4.0).mean() > 0.9


def test_obstacles_reach_the_nlos_share_and_measure_long():
    layout = warehouse_deployment()
    xyz = np.array([[a["x_m"], a["y_m"], a["z_m"]] for a in layout["anchors"]], float)
    rng = np.random.default_rng(1)
    obstacles = link_obstacles(xyz, None, nlos_share=0.2, rng=rng)
    assert obstacles and all(set(o) == {"from", "to", "attenuation_db"} for o in obstacles)
    s = simulate_anchor_ranges(xyz, obstacles, rng=rng, rounds=10)
    assert 0.2 <= s.nlos_link_share < 0.25
    nlos = s.nlos[s.pairs[:, 0], s.pairs[:, 1]]
    true = np.linalg.norm(xyz[s.pairs[:, 0]] - xyz[s.pairs[:, 1]], axis=1)
    assert (s.distance_m - true)[nlos].mean() > 0.15  # the wall bias plus its tail
    assert (s.rx_power_dbm - s.fp_power_dbm)[nlos].mean() > 6.0
    far = np.linalg.norm(xyz[:, None] - xyz[None], axis=2) > UwbChannel().max_range_m
    assert not (s.in_range & far).any()
    with pytest.raises(ValueError, match="nlos_share"):
        link_obstacles(xyz, None, nlos_share=1.0, rng=rng)


def test_walls_of_the_flat_make_most_links_nlos():
    xyz, _, walls = flat_anchors()
    s = simulate_anchor_ranges(xyz, walls, rng=np.random.default_rng(2), rounds=3)
    assert s.nlos_link_share > 0.5
    assert s.in_range.sum() // 2 == 119  # one pair is behind more than 3 walls


def test_range_lines_and_misplaced_deployments():
    truth = demo_deployment()
    lines = anchor_range_lines(truth, rng=np.random.default_rng(3), rounds=2)
    assert lines and set(lines[0]) == {"from", "to", "distance_m", "timestamp", "rx_power_dbm", "fp_power_dbm"}
    ids = {a["id"] for a in truth["anchors"]}
    assert all(line["from"] in ids and line["to"] in ids and line["from"] != line["to"] for line in lines)
    rough = misplace_anchors(truth, keep={"P1", "P4"}, sigma_m=0.5, rng=np.random.default_rng(4))
    before = {a["id"]: (a["x_m"], a["y_m"]) for a in truth["anchors"]}
    after = {a["id"]: (a["x_m"], a["y_m"]) for a in rough["anchors"]}
    assert after["P1"] == before["P1"] and after["P4"] == before["P4"] and after["P2"] != before["P2"]
    validate_deployment(DeploymentDocument.model_validate(rough))
    validate_deployment(DeploymentDocument.model_validate(warehouse_deployment()))
    with pytest.raises(ValueError, match="floor 'f9' has 0 anchors"):
        anchor_range_lines(truth, rng=np.random.default_rng(0), floor="f9")
