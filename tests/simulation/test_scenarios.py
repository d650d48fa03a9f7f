"""Scenario deployments and their survey/test lines."""

import json

import numpy as np
import pytest

from app.estimation.geometry import count_wall_crossings, points_in_polygon, polygon_area_m2
from app.simulation import scenarios
from app.simulation.channel import walls_array
from app.simulation.scenarios import SCENARIOS, survey_lines, test_lines, write_scenario
from tests.simulation.factories import deployment_problems


@pytest.fixture(params=sorted(SCENARIOS))
def deployment(request):
    return SCENARIOS[request.param]()


def test_every_deployment_is_valid(deployment):
    assert deployment_problems(deployment) == []
    json.dumps(deployment)  # JSON-serialisable as is


def test_factories_return_fresh_dicts():
    a = scenarios.five_room_flat()
    a["zones"].clear()
    assert len(scenarios.five_room_flat()["zones"]) == 7


def _floor_walls(d):
    return walls_array(d["floors"][0]["walls"])[0]


def test_los_sets_see_their_whole_zone(deployment):
    by_id = {a["id"]: a for a in deployment["anchors"]}
    walls = _floor_walls(deployment)
    rng = np.random.default_rng(0)
    for z in deployment["zones"]:
        if not z.get("los_set"):
            continue
        assert len(z["los_set"]) == 3
        pts = scenarios.sample_in_polygon(z["polygon"], 300, rng)
        xy = np.array([[by_id[m]["x_m"], by_id[m]["y_m"]] for m in z["los_set"]])
        crossed = count_wall_crossings(pts, xy, walls).sum(axis=2)
        assert (crossed == 0).all(), f"zone {z['id']}: a LOS-set member is behind a wall"


def test_five_room_flat_layout():
    d = scenarios.five_room_flat()
    w, h = d["floors"][0]["floorplan"]["width_m"], d["floors"][0]["floorplan"]["height_m"]
    assert w * h == pytest.approx(80.0, rel=0.05)
    zones = {z["id"]: z for z in d["zones"]}
    assert sorted(zones) == [f"Z{i}" for i in range(1, 8)]
    assert sum(polygon_area_m2(np.array(z["polygon"])) for z in d["zones"]) == pytest.approx(80.0, rel=0.05)
    roles = {a["id"]: a["role"] for a in d["anchors"]}
    assert sum(r == "primary" for r in roles.values()) == 6
    assert zones["Z1"]["los_set"] == ["P1", "S7", "S8"]
    assert zones["Z2"]["los_set"] == ["P2", "S7", "S8"]
    assert zones["Z7"]["los_set"] == ["P6", "S15", "S16"]
    n_primary = {zid: sum(roles[m] == "primary" for m in z["los_set"]) for zid, z in zones.items()}
    assert n_primary == {"Z1": 1, "Z2": 1, "Z3": 2, "Z4": 1, "Z5": 0, "Z6": 1, "Z7": 1}
    assert all(a["z_m"] == 2.0 for a in d["anchors"])
    assert d["tags"][0]["height_m"] == 1.0
    assert 3 <= len(d["wifi_aps"]) <= 5
    # the 2.0 x 3.6 m test grid of seed 000 §4.2 fits in Z7
    z7 = np.array(zones["Z7"]["polygon"])
    assert np.ptp(z7[:, 0]) >= 2.0 and np.ptp(z7[:, 1]) >= 3.6


def test_zones_tile_without_overlap():
    d = scenarios.five_room_flat()
    pts = np.random.default_rng(1).uniform([0, 0], [10, 8], (5000, 2))
    hits = sum(points_in_polygon(pts, np.array(z["polygon"])).astype(int) for z in d["zones"])
    assert (hits == 1).mean() > 0.99


def test_seed_001_sites():
    hall, lobby = scenarios.los_hall(), scenarios.nlos_lobby()
    assert len(hall["reference_points"]) == 44 and len(lobby["reference_points"]) == 50
    assert len(hall["anchors"]) == 8 and len(lobby["anchors"]) == 8
    assert (hall["floors"][0]["floorplan"]["width_m"], hall["floors"][0]["floorplan"]["height_m"]) == (14.0, 9.0)
    assert (lobby["floors"][0]["floorplan"]["width_m"], lobby["floors"][0]["floorplan"]["height_m"]) == (21.0, 15.0)
    for d in (hall, lobby):
        xy = np.array([[rp["x_m"], rp["y_m"]] for rp in d["reference_points"]])
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=2) + np.eye(len(xy)) * 99
        np.testing.assert_allclose(gaps.min(axis=1), 1.2, atol=1e-6)


def test_rps_are_not_inside_obstacles():
    lobby = scenarios.nlos_lobby()
    xy = np.array([[rp["x_m"], rp["y_m"]] for rp in lobby["reference_points"]])
    walls = _floor_walls(lobby)[4:]  # skip the outline
    for k in range(0, len(walls), 4):  # each obstacle is 4 walls around a box
        box = walls[k:k + 4, 0, :]
        assert not points_in_polygon(xy, box).any()


def test_open_area_has_three_anchors_and_nlos_obstacles():
    los, nlos = scenarios.open_area_100m(), scenarios.open_area_100m_nlos()
    assert len(los["anchors"]) == 3 and los["floors"][0]["floorplan"]["width_m"] == 100.0
    assert len(nlos["floors"][0]["walls"]) > len(los["floors"][0]["walls"])


def test_demo_deployment():
    d = scenarios.demo_deployment()
    assert d["site"] == {"id": "demo", "name": "Demo flat"}
    assert [t["id"] for t in d["tags"]] == ["sim-1", "sim-2", "sim-3"]
    assert deployment_problems(d) == []
    fps = scenarios.demo_fingerprints(np.random.default_rng(0))
    assert fps and all(f["kind"] == "wifi_fingerprint" and f["site_id"] == "demo" for f in fps)
    assert {f["rp_id"] for f in fps} == {rp["id"] for rp in d["reference_points"]}


@pytest.mark.parametrize("density", [5.0, 25.0])
def test_survey_density_matches_the_request(density):
    d = scenarios.five_room_flat()
    lines = survey_lines(d, density_per_m2=density, rng=np.random.default_rng(0))
    uwb = [ln for ln in lines if ln["kind"] == "uwb_fingerprint"]
    for z in d["zones"]:
        n = sum(ln["zone"] == z["id"] for ln in uwb)
        area = polygon_area_m2(np.array(z["polygon"]))
        assert n / area == pytest.approx(density, rel=0.10), z["id"]


def test_survey_vectors_hold_primaries_and_the_zones_secondaries_only():
    d = scenarios.five_room_flat()
    index = {a["id"]: a["index"] for a in d["anchors"]}
    secondaries = {a["index"] for a in d["anchors"] if a["role"] == "secondary"}
    zones = {z["id"]: z for z in d["zones"]}
    lines = survey_lines(d, density_per_m2=10.0, rng=np.random.default_rng(1))
    uwb = [ln for ln in lines if ln["kind"] == "uwb_fingerprint"]
    measured_los_secondaries = 0
    for ln in uwb:
        vec = np.array(ln["distances_m"])
        assert len(vec) == len(d["anchors"]) and (vec >= 0).all() and np.count_nonzero(vec) >= 3
        assert set(ln) == {"kind", "tag_id", "site_id", "timestamp", "distances_m", "zone", "floor", "x_m", "y_m"}
        zone_secs = {index[m] for m in zones[ln["zone"]]["los_set"]} & secondaries
        assert {int(i) for i in np.flatnonzero(vec)} & secondaries <= zone_secs
        measured_los_secondaries += len({int(i) for i in np.flatnonzero(vec)} & zone_secs)
    assert measured_los_secondaries > 0.9 * sum(len({index[m] for m in zones[ln["zone"]]["los_set"]} & secondaries)
                                                for ln in uwb)
    wifi = [ln for ln in lines if ln["kind"] == "wifi_fingerprint"]
    assert len(wifi) == 5 * len(d["reference_points"])
    assert all({"x_m", "y_m", "floor", "rp_id", "rss"} <= set(ln) for ln in wifi)
    ts = [ln["timestamp"] for ln in lines]
    assert all(b > a for a, b in zip(ts, ts[1:]))


def test_survey_without_auxiliaries_has_primaries_only():
    d = scenarios.five_room_flat()
    secondaries = [a["index"] for a in d["anchors"] if a["role"] == "secondary"]
    lines = survey_lines(d, density_per_m2=5.0, rng=np.random.default_rng(2), auxiliary=False)
    vecs = np.array([ln["distances_m"] for ln in lines if ln["kind"] == "uwb_fingerprint"])
    assert (vecs[:, secondaries] == 0).all()


def test_test_lines_use_primaries_only_and_carry_truth():
    d = scenarios.five_room_flat()
    roles = {a["id"]: a["role"] for a in d["anchors"]}
    lines = test_lines(d, rng=np.random.default_rng(3), n_points=100)
    uwb = [ln for ln in lines if ln["kind"] == "uwb"]
    wifi = [ln for ln in lines if ln["kind"] == "wifi"]
    assert len(uwb) >= 95 and len(wifi) >= 95
    zones = {z["id"]: np.array(z["polygon"]) for z in d["zones"]}
    for ln in uwb:
        assert all(roles[r["anchor_id"]] == "primary" for r in ln["ranges"])
        assert all(set(r) == {"anchor_id", "distance_m", "rx_power_dbm", "fp_power_dbm"} for r in ln["ranges"])
        assert all(r["distance_m"] > 0 for r in ln["ranges"])
        t = ln["truth"]
        assert set(t) == {"x_m", "y_m", "z_m", "floor", "zone"}
        assert points_in_polygon([[t["x_m"], t["y_m"]]], zones[t["zone"]])[0]
    assert all(ln["rss"] and ln["truth"] for ln in wifi)
    ts = [ln["timestamp"] for ln in lines]
    assert all(b > a for a, b in zip(ts, ts[1:]))


@pytest.mark.parametrize("plos", [3, 2, 1, 0])
def test_plos_cases_measure_exactly_p_los_set_members(plos):
    d = scenarios.five_room_flat()
    zones = {z["id"]: z for z in d["zones"]}
    roles = {a["id"]: a["role"] for a in d["anchors"]}
    lines = test_lines(d, rng=np.random.default_rng(plos), n_points=200, plos=plos, wifi=False)
    assert len(lines) >= 190 and {ln["kind"] for ln in lines} == {"uwb"}
    for ln in lines:
        los = zones[ln["truth"]["zone"]]["los_set"]
        measured = {r["anchor_id"] for r in ln["ranges"]}
        kept = measured & set(los)
        assert len(kept) == plos
        n_prim = sum(roles[m] == "primary" for m in los)
        assert sum(roles[m] == "primary" for m in kept) == min(plos, n_prim)  # primaries kept first
        assert {m for m in measured if roles[m] == "secondary"} <= set(los)


def test_plos_in_z7_follows_seed_000():
    d = scenarios.five_room_flat()
    got = {}
    for p in (3, 2, 1, 0):
        lines = test_lines(d, rng=np.random.default_rng(0), n_points=20, plos=p, zones=["Z7"], wifi=False)
        got[p] = {r["anchor_id"] for r in lines[0]["ranges"]} & {"P6", "S15", "S16"}
    assert got == {3: {"P6", "S15", "S16"}, 2: {"P6", "S15"}, 1: {"P6"}, 0: set()}


def test_thirty_fixes_per_reference_point():
    d = scenarios.los_hall()
    lines = test_lines(d, rng=np.random.default_rng(0), n_per_rp=30, wifi=False)
    uwb = [ln for ln in lines if ln["kind"] == "uwb"]
    assert len(uwb) == 30 * 44
    pts = {(ln["truth"]["x_m"], ln["truth"]["y_m"]) for ln in uwb}
    assert len(pts) == 44


def test_samples_and_vector_forms():
    d = scenarios.five_room_flat()
    lines = test_lines(d, rng=np.random.default_rng(0), n_points=5, samples_per_range=10, wifi=False)
    r = lines[0]["ranges"][0]
    assert 1 <= len(r["samples_m"]) <= 10
    assert r["distance_m"] == pytest.approx(np.mean(r["samples_m"]), abs=1e-3)
    vec_lines = test_lines(d, rng=np.random.default_rng(0), n_points=5, as_vector=True, wifi=False)
    assert all(len(ln["distances_m"]) == 16 and "ranges" not in ln for ln in vec_lines)


def test_generators_are_deterministic():
    d = scenarios.nlos_lobby()
    a = survey_lines(d, density_per_m2=2.0, rng=np.random.default_rng(7))
    b = survey_lines(d, density_per_m2=2.0, rng=np.random.default_rng(7))
    assert a == b
    assert test_lines(d, rng=np.random.default_rng(7), n_per_rp=2) == test_lines(d, rng=np.random.default_rng(7), n_per_rp=2)


def test_bad_arguments_raise():
    d = scenarios.five_room_flat()
    with pytest.raises(ValueError, match="plos"):
        test_lines(d, rng=np.random.default_rng(0), plos=4)
    with pytest.raises(ValueError, match="density_per_m2"):
        survey_lines(d, density_per_m2=0, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="scenario"):
        write_scenario("nope", "/tmp/x")


def test_write_scenario_flat(tmp_path):
    paths = write_scenario("five_room_flat", tmp_path, seed=1, density_per_m2=5.0, n_points=50)
    assert set(paths) == {"deployment", "train", "test", "test_3plos", "test_2plos", "test_1plos", "test_0plos"}
    d = json.loads((tmp_path / "deployment.json").read_text())
    assert d == scenarios.five_room_flat()
    for name in ("train", "test", "test_0plos"):
        rows = [json.loads(s) for s in paths[name].read_text().splitlines()]
        assert rows and all("kind" in r for r in rows)


def test_write_scenario_hall_has_no_plos_files(tmp_path):
    paths = write_scenario("los_hall", tmp_path, density_per_m2=1.0, n_per_rp=2)
    assert set(paths) == {"deployment", "train", "test"}
    rows = [json.loads(s) for s in paths["test"].read_text().splitlines()]
    assert sum(r["kind"] == "uwb" for r in rows) == 2 * 44


def test_open_area_uses_its_long_range_channel(tmp_path):
    paths = write_scenario("open_area_100m", tmp_path, density_per_m2=0.01, n_points=50, wifi=False)
    rows = [json.loads(s) for s in paths["test"].read_text().splitlines()]
    assert np.mean([len(r["ranges"]) for r in rows]) > 2.8


def test_walk_lines_follow_a_smooth_track():
    d = scenarios.five_room_flat()
    lines = scenarios.walk_lines(d, duration_s=20.0, rate_hz=5.0, rng=np.random.default_rng(0), n_tags=2)
    uwb = [ln for ln in lines if ln["kind"] == "uwb"]
    assert {ln["tag_id"] for ln in uwb} == {"t1", "t2"}
    assert len(uwb) >= 0.95 * 2 * 100 and any(ln["kind"] == "wifi" for ln in lines)
    ts = [ln["timestamp"] for ln in lines]
    assert ts == sorted(ts)
    t1 = np.array([[ln["truth"]["x_m"], ln["truth"]["y_m"]] for ln in uwb if ln["tag_id"] == "t1"])
    assert np.linalg.norm(np.diff(t1, axis=0), axis=1).max() <= 1.2 * 0.2 * 2 + 1e-6
    assert all(ln["truth"]["zone"] is not None for ln in lines)


@pytest.mark.parametrize(("density", "count"), [(100.0, 720), (50.0, 360), (25.0, 180), (12.5, 90), (6.25, 45)])
def test_seed000_grid_thins_to_the_density(density, count):
    grid = scenarios.seed000_grid(density)
    assert grid.shape == (count, 2)
    full = scenarios.seed000_grid()
    assert full[:, 0].min() == pytest.approx(7.75) and full[:, 0].max() == pytest.approx(9.65)
    assert full[:, 1].max() - full[:, 1].min() == pytest.approx(3.5)
    # Evenly thinned: the nearest neighbour of every kept point is at the density's spacing.
    d = np.linalg.norm(grid[:, None] - grid[None], axis=2) + np.eye(count) * 1e9
    spacing = {100.0: 0.1, 50.0: 0.1 * np.sqrt(2), 25.0: 0.2, 12.5: 0.2 * np.sqrt(2), 6.25: 0.4}[density]
    np.testing.assert_allclose(d.min(axis=1), spacing, atol=1e-9)
    with pytest.raises(ValueError, match="density_per_m2"):
        scenarios.seed000_grid(30.0)


def test_survey_at_given_points_and_rounds():
    doc = scenarios.five_room_flat()
    grid = scenarios.seed000_grid(6.25)
    lines = scenarios.survey_lines(doc, density_per_m2=1.0, rng=np.random.default_rng(0), rounds_per_point=5,
                                   points={"Z7": grid}, wifi_channel=None)
    z7 = [line for line in lines if line.get("zone") == "Z7"]
    np.testing.assert_allclose(sorted((line["x_m"], line["y_m"]) for line in z7),
                               sorted(map(tuple, np.round(grid, 4))))
    # Five rounds average the LOS noise: P6's ranges scatter about sigma / sqrt(5).
    p6 = next(a for a in doc["anchors"] if a["id"] == "P6")
    err = [line["distances_m"][p6["index"]] - np.linalg.norm([line["x_m"] - p6["x_m"], line["y_m"] - p6["y_m"], 1.0])
           for line in z7]
    assert np.std(err) == pytest.approx(0.035 / np.sqrt(5), rel=0.35)
