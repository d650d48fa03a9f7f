import numpy as np

from app.simulation.wifi_sites import office_walls, simulated_wifi_site


def test_one_scan_per_point_walks_the_rows_a_metre_apart():
    site = simulated_wifi_site(rng=0, scans_per_point=1, n_test=50)
    f = len(site["pos"])
    assert site["rss"].shape[0] == f and len(np.unique(site["rp"])) == f
    # Consecutive scans of a walk are step_m apart; the walks are rows 3 m apart.
    step = np.linalg.norm(np.diff(site["pos"], axis=0), axis=1)
    assert np.median(step) == 1.0
    assert sorted(set(np.round(site["pos"][:, 1], 6).tolist()))[:2] == [1.5, 4.5]
    assert site["test_rss"].shape == (len(site["test_pos"]), site["rss"].shape[1])


def test_many_scans_per_point_repeat_the_grid_and_differ_only_by_noise():
    site = simulated_wifi_site(rng=0, scans_per_point=5, n_test=50)
    _, counts = np.unique(site["rp"], return_counts=True)
    assert (counts == 5).all()
    first = site["rss"][site["rp"] == 0]
    assert np.allclose(site["pos"][site["rp"] == 0], site["pos"][site["rp"] == 0][0])
    heard = np.isfinite(first).all(axis=0)
    assert heard.any() and 0.5 < np.nanstd(first[:, heard], axis=0).mean() < 4.0


def test_office_walls_leave_doors_on_the_corridor():
    walls = office_walls(12.0, 10.0)
    assert walls.shape == (2 + 2, 2, 2)  # two corridor walls, one room wall on each side
    assert np.allclose(walls[2], [[6.0, 0.0], [6.0, 2.8]])
