"""WiFi model choice that generalises (issue 10 item 5): the selection's estimate and choice
against a held-out, test-like set, on simulated sites and on UJIIndoorLoc."""

from functools import lru_cache

import numpy as np
import pytest

from app.estimation.contract import Survey
from app.estimation.wifi import (
    WifiLocator,
    cv_groups,
    live_distances_m,
    score_wifi_grid,
    select_wifi_knn,
)
from app.simulation.wifi_sites import simulated_wifi_site


@lru_cache(maxsize=2)
def site(scans_per_point: int):
    return simulated_wifi_site(rng=scans_per_point, scans_per_point=scans_per_point)


def _test_score(data, params) -> float:
    rows = score_wifi_grid(data["rss"], data["pos"], data["floors"], data["test_rss"], data["test_pos"],
                           data["test_floors"], candidates={k: (v,) for k, v in params.items()})
    assert len(rows) == 1
    return rows[0]["score"]


def test_cv_groups_join_a_cell_a_reference_point_and_a_walk():
    pos = np.array([[0.5, 0.5], [3.5, 3.9], [4.1, 0.5], [9.0, 9.0], [20.0, 20.0], [30.0, 30.0]])
    floors = np.array(["f0", "f0", "f0", "f0", "f1", "f0"], dtype=object)
    # 0 and 1 share the 4 m cell (0, 0); 2 is in the next cell; 3 elsewhere.
    g = cv_groups(pos, floors, cell_m=4.0)
    assert g[0] == g[1] and len({g[0], g[2], g[3], g[4], g[5]}) == 5
    # A reference point joins 2 to them; a walk joins 3 and 5; None joins nothing.
    g = cv_groups(pos, floors, cell_m=4.0, rp_ids=[None, "a", "a", None, None, None],
                  walks=[None, None, None, "w", None, "w"])
    assert g[0] == g[1] == g[2] and g[3] == g[5] and len(set(g.tolist())) == 3
    assert g.tolist()[0] == 0  # codes in order of first appearance
    # The same place on another floor is another group.
    g = cv_groups(np.zeros((2, 2)), np.array(["f0", "f1"], dtype=object), cell_m=4.0)
    assert g[0] != g[1]
    with pytest.raises(ValueError, match="cell_m"):
        cv_groups(pos, floors, cell_m=0.0)


def test_live_distances_follow_the_survey_spacing():
    # A square grid of spacing s: a random point is 0.383 s from the nearest node on average.
    s = 3.0
    g = np.arange(0.0, 60.0 + 1e-9, s)
    pos = np.array([[x, y] for x in g for y in g])
    live = live_distances_m(pos, np.full(len(pos), "f0", dtype=object), rng=0)
    assert live.size > 3000
    assert live.mean() == pytest.approx(0.3826 * s, rel=0.05)
    assert live.max() <= s / np.sqrt(2) + 1e-9


def test_selection_estimate_holds_on_a_one_scan_per_point_survey():
    # One scan a metre apart along walks 3 m apart; live scans from other devices anywhere.
    data = site(1)
    _, old = select_wifi_knn(data["rss"], data["pos"], data["floors"], groups=data["rp"],
                             validation="folds", cell_m=1e-3, rng=0)
    old_test = _test_score(data, old["params"])
    # The old grouping met the walk's neighbours: overconfident by more than 15 %.
    assert old["score"] < 0.85 * old_test
    _, new = select_wifi_knn(data["rss"], data["pos"], data["floors"], groups=data["rp"], rng=0)
    new_test = _test_score(data, new["params"])
    assert abs(new["expected_score"] / new_test - 1.0) <= 0.10
    best = min(r["score"] for r in score_wifi_grid(data["rss"], data["pos"], data["floors"], data["test_rss"],
                                                   data["test_pos"], data["test_floors"]))
    assert new_test <= 1.05 * best
    assert new_test < old_test


def test_wifi_locator_votes_the_building_first_on_a_multi_building_survey():
    rng = np.random.default_rng(3)
    n = 80
    rss = np.full((n, 4), np.nan)
    rss[:40, :2] = rng.uniform(-80, -50, (40, 2))  # building A hears APs 0-1
    rss[40:, 2:] = rng.uniform(-80, -50, (40, 2))  # building B hears APs 2-3
    floors = np.array(["a0", "a1"] * 20 + ["b0", "b1"] * 20, dtype=object)
    survey = Survey(rss_dbm=rss, scan_positions_m=rng.uniform(0, 30, (n, 2)), scan_floors=floors,
                    scan_rp_ids=np.full(n, None, dtype=object),
                    floor_buildings={"a0": "A", "a1": "A", "b0": "B", "b1": "B"})
    locator = WifiLocator().fit(survey)
    assert locator.knn_.groups_of_floor == {"a0": "A", "a1": "A", "b0": "B", "b1": "B"}
    assert locator.selection_["validation"] == "buffer"
    one_building = Survey(rss_dbm=rss, scan_positions_m=survey.scan_positions_m, scan_floors=floors,
                          scan_rp_ids=survey.scan_rp_ids, floor_buildings={"a0": "A", "a1": "A"})
    assert WifiLocator().fit(one_building).knn_.groups_of_floor is None


def test_selection_rejects_a_bad_validation():
    data = site(1)
    with pytest.raises(ValueError, match="validation"):
        select_wifi_knn(data["rss"], data["pos"], data["floors"], validation="loo")


@pytest.mark.realdata
@pytest.mark.parametrize("building", [0, 1, 2])
def test_ujiindoorloc_building_selection_is_test_like(building):
    from tests.estimation.test_wifi_models import uji

    data = uji()  # skips when the zip is absent
    b = data["building"] == building
    tb = data["test_building"] == building
    # The whole default grid and 2000 validation scans, as a site fits (with 1000, building 1
    # chose Manhattan on "exponential", 41 % worse on the phones: the margin is thin).
    _, report = select_wifi_knn(data["rss"][b], data["pos"][b], data["floors"][b], groups=data["rp"][b], rng=0)
    rows = score_wifi_grid(data["rss"][b], data["pos"][b], data["floors"][b], data["test_rss"][tb],
                           data["test_pos"][tb], data["test_floors"][tb])
    chosen = next(r for r in rows if r["params"] == report["params"])
    best = min(r["score"] for r in rows)
    assert chosen["score"] <= 1.03 * best
    # Full grid, 2000 validation scans (bench/wifi_selection.py): -13.6 %, -0.3 %, -10.6 %.
    assert abs(report["expected_score"] / chosen["score"] - 1.0) <= 0.15
