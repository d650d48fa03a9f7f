import sys
from pathlib import Path

import numpy as np
import pytest
from sklearn.neighbors import KNeighborsRegressor

from app.estimation import WifiKnn
from app.estimation import wifi as wifi_module
from app.estimation.wifi import select_wifi_knn

UJI_ZIP = Path("/work/shared/datasets/ujiindoorloc/UJIIndoorLoc.zip")


def make_survey(n_fp=400, n_aps=60, *, seed=0, heard_fraction=0.15, floors=("f0",)):
    """Sparse synthetic fingerprints: each scan hears a random subset of APs."""
    rng = np.random.default_rng(seed)
    rss = rng.uniform(-100.0, -40.0, (n_fp, n_aps))
    rss[rng.random((n_fp, n_aps)) > heard_fraction] = np.nan
    rss[np.arange(n_fp), rng.integers(0, n_aps, n_fp)] = -60.0 + rng.normal(0, 5, n_fp)
    positions = rng.uniform(0.0, 50.0, (n_fp, 2))
    labels = np.array([floors[i % len(floors)] for i in range(n_fp)], dtype=object)
    return rss, positions, labels


@pytest.mark.parametrize("metric", ["euclidean", "manhattan", "braycurtis"])
@pytest.mark.parametrize("representation", ["raw", "positive", "exponential", "powed"])
def test_positions_equal_scikit_learn_on_one_floor(metric, representation):
    rss, pos, floors = make_survey(seed=1)
    queries, _, _ = make_survey(n_fp=120, seed=2)
    knn = WifiKnn(n_neighbors=4, metric=metric, representation=representation, eps=0.0)
    est = knn.fit(rss, pos, floors).predict(queries)
    sk = KNeighborsRegressor(n_neighbors=4, weights="distance", metric=metric, algorithm="brute")
    sk.fit(knn.transform(rss), pos)
    ok = est.status == 0
    assert ok.mean() > 0.9
    np.testing.assert_allclose(est.position_m[ok], sk.predict(knn.transform(queries))[ok],
                               rtol=0, atol=1e-9)
    _, sk_idx = sk.kneighbors(knn.transform(queries))
    assert np.array_equal(np.sort(est.neighbor_indices, 1), np.sort(sk_idx, 1))


def brute_force_neighbors(features, queries, k, *, allowed=None):
    """(indices, distances) of the k nearest rows by the direct Euclidean distance, ties by
    the lower row; allowed (q, f) bool limits each query's rows."""
    f = features.shape[0]
    idx = np.empty((queries.shape[0], k), dtype=np.int64)
    dist = np.empty((queries.shape[0], k))
    for i, q in enumerate(queries):
        d = np.sqrt(np.sum((features - q) ** 2, axis=1))
        rows = np.arange(f) if allowed is None else np.flatnonzero(allowed[i])
        idx[i] = rows[np.lexsort((rows, d[rows]))][:k]
        dist[i] = d[idx[i]]
    return idx, dist


def survey_with_duplicates(*, seed=10):
    """Fingerprints with repeated scans (some before, some after their copy), scans that
    heard nothing, and queries that repeat survey scans (distance-0 ties)."""
    rng = np.random.default_rng(seed)
    rss, pos, floors = make_survey(n_fp=150, n_aps=40, seed=seed)
    rss = np.concatenate([rss, rss[rng.integers(0, 150, 60)], np.full((5, 40), np.nan)])
    perm = rng.permutation(rss.shape[0])
    rss = rss[perm]
    pos = rng.uniform(0.0, 50.0, (rss.shape[0], 2))
    floors = np.array(["f0"] * rss.shape[0], dtype=object)
    fresh, _, _ = make_survey(n_fp=40, n_aps=40, seed=seed + 1)
    repeats = rss[rng.integers(0, rss.shape[0], 20)]
    queries = np.concatenate([fresh, repeats, np.full((2, 40), np.nan)])
    return rss, pos, floors, queries


@pytest.mark.parametrize("k", [1, 4, 9])
def test_euclidean_neighbors_equal_brute_force_with_duplicates_and_ties(k):
    rss, pos, floors, queries = survey_with_duplicates()
    knn = WifiKnn(n_neighbors=k).fit(rss, pos, floors)
    expected_idx, expected_dist = brute_force_neighbors(
        knn.transform(rss), knn.transform(queries), k
    )
    batched = knn.kneighbors(queries)
    one_by_one = [knn.kneighbors(q[None, :]) for q in queries]
    for idx, dist in (batched, tuple(np.concatenate(parts) for parts in zip(*one_by_one))):
        np.testing.assert_array_equal(idx, expected_idx)
        np.testing.assert_allclose(dist, expected_dist, rtol=1e-12, atol=1e-12)


def test_euclidean_neighbors_are_not_reordered_by_ranking_rounding():
    # Row 2i is query i moved by 1e-9 dBm, row 2i + 1 equals it: their rankings differ by
    # far less than float32 or even float64 resolves (a tie would go to the lower row), yet
    # 2i + 1 is the nearest.
    rss, _, _ = make_survey(n_fp=300, seed=12)
    queries = rss[:40]
    moved = queries + np.where(np.isnan(queries), 0.0, 1e-9)
    survey = np.concatenate([np.stack([moved, queries], axis=1).reshape(80, -1), rss[40:]])
    knn = WifiKnn(n_neighbors=1, representation="positive").fit(
        survey, np.zeros((survey.shape[0], 2)), ["f0"] * survey.shape[0]
    )
    for batch in (queries, queries[:3]):
        idx, dist = knn.kneighbors(batch)
        np.testing.assert_array_equal(idx[:, 0], 2 * np.arange(batch.shape[0]) + 1)
        np.testing.assert_array_equal(dist[:, 0], 0.0)


def test_out_of_fold_neighbors_equal_brute_force():
    rss, pos, floors, queries = survey_with_duplicates(seed=13)
    knn = WifiKnn(n_neighbors=3).fit(rss, pos, floors)
    f = rss.shape[0]
    # fold 1: 4 fingerprints (0, 64, 128, 192), which share one of the ranking's strided
    # blocks, so fold-0 queries have fewer candidate blocks than k
    fit_folds = (np.arange(f) % wifi_module._RANK_BLOCKS == 0).astype(int)
    query_folds = np.arange(queries.shape[0]) % 2
    Q = knn.transform(queries) - knn._base()
    idx, dist = knn._neighbors_batched(Q, 3, query_folds=query_folds, fit_folds=fit_folds)
    allowed = query_folds[:, None] != fit_folds[None, :]
    expected_idx, expected_dist = brute_force_neighbors(knn.features_, Q, 3, allowed=allowed)
    np.testing.assert_array_equal(idx, expected_idx)
    np.testing.assert_allclose(dist, expected_dist, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("metric", ["euclidean", "braycurtis"])
def test_chunked_prediction_is_identical(monkeypatch, metric):
    rss, pos, floors = make_survey(seed=3, floors=("a", "b"))
    queries, _, _ = make_survey(n_fp=50, seed=4)
    knn = WifiKnn(metric=metric).fit(rss, pos, floors)
    whole = knn.predict(queries)
    monkeypatch.setattr(wifi_module, "_CHUNK_ELEMENTS", 7 * rss.shape[0])  # 7 queries a chunk
    chunked = knn.predict(queries)
    np.testing.assert_array_equal(whole.neighbor_indices, chunked.neighbor_indices)
    np.testing.assert_array_equal(whole.position_m, chunked.position_m)


def test_floor_vote_is_weighted_and_position_uses_the_chosen_floor_only():
    rss = np.array([[-50.0, -60.0], [-70.0, -60.0], [-72.0, -60.0], [-90.0, -90.0]])
    pos = np.array([[0.0, 0.0], [10.0, 0.0], [12.0, 0.0], [99.0, 99.0]])
    floors = np.array([1, 2, 2, 3], dtype=object)
    knn = WifiKnn(n_neighbors=3, representation="raw", min_accuracy_m=0.0)
    knn.fit(rss, pos, floors)
    near_first = knn.predict(np.array([[-51.0, -60.0]]))  # 1 m from fp 0, ~20 from the others
    assert near_first.floor[0] == 1
    np.testing.assert_allclose(near_first.position_m[0], [0.0, 0.0])
    between = knn.predict(np.array([[-62.0, -60.0]]))  # 1 / 12 < 1 / 8 + 1 / 10: floor 2 wins
    assert between.floor[0] == 2
    w = np.array([1 / (8 + 1e-6), 1 / (10 + 1e-6)])
    np.testing.assert_allclose(between.position_m[0], [(w @ [10.0, 12.0]) / w.sum(), 0.0])
    assert between.accuracy_m[0] == pytest.approx(
        np.sqrt(w @ ([10.0, 12.0] - between.position_m[0, 0]) ** 2 / w.sum())
    )


def test_nothing_heard_and_nothing_in_common_are_status_one():
    rss = np.array([[-50.0, np.nan, np.nan], [-60.0, np.nan, np.nan], [-55.0, np.nan, np.nan]])
    pos = np.zeros((3, 2))
    knn = WifiKnn(n_neighbors=2).fit(rss, pos, ["f0"] * 3)
    est = knn.predict(np.array([[np.nan] * 3, [np.nan, -40.0, np.nan], [-52.0, np.nan, np.nan]]))
    assert est.status.tolist() == [1, 1, 0]
    assert np.isnan(est.position_m[:2]).all() and est.floor[0] is None
    assert est.accuracy_m[2] == pytest.approx(1.0)  # the floor of accuracy_m


def test_representations_follow_torres_sospedra_2015():
    knn = WifiKnn(not_heard_dbm=-105.0)
    rss = np.array([[-105.0, -40.0, np.nan, -120.0]])
    knn.representation = "positive"
    np.testing.assert_allclose(knn.transform(rss), [[0.0, 65.0, 0.0, 0.0]])
    knn.representation = "exponential"
    np.testing.assert_allclose(knn.transform(rss), np.exp(np.array([[0, 65, 0, 0]]) / 24) / np.exp(105 / 24))
    knn.representation = "powed"
    np.testing.assert_allclose(knn.transform(rss), [[0.0, (65 / 105) ** np.e, 0.0, 0.0]])


def test_bad_input_raises():
    rss, pos, floors = make_survey(n_fp=2, seed=5)
    with pytest.raises(ValueError, match="Expected n_neighbors <= n_samples_fit, but n_neighbors = 3"):
        WifiKnn().fit(rss, pos, floors)
    with pytest.raises(ValueError, match="Expected metric"):
        WifiKnn(metric="cosine").fit(rss, pos, floors)
    knn = WifiKnn(n_neighbors=1).fit(rss, pos, floors)
    with pytest.raises(ValueError, match="Expected rss_dbm of shape"):
        knn.predict(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="fitted"):
        WifiKnn().predict(rss)


def test_ujiindoorloc_matches_scikit_learn():
    if not UJI_ZIP.exists():
        pytest.skip(f"{UJI_ZIP} not available")
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from estimation import load_ujiindoorloc

    train, test = load_ujiindoorloc()
    knn = WifiKnn(n_neighbors=3, eps=0.0).fit(train["rss_dbm"], train["positions_m"], train["floors"])
    est = knn.predict(test["rss_dbm"])
    sk = KNeighborsRegressor(n_neighbors=3, weights="distance", algorithm="brute")
    sk.fit(knn.transform(train["rss_dbm"]), train["positions_m"])
    expected = sk.predict(knn.transform(test["rss_dbm"]))
    one_floor = np.array([len(set(train["floors"][r])) == 1 for r in est.neighbor_indices])
    compare = one_floor & (est.status == 0)
    assert compare.sum() > 1000
    # UJIIndoorLoc coordinates are ~4.9e6 m: 1e-8 m is a few ulps.
    np.testing.assert_allclose(est.position_m[compare], expected[compare], rtol=0, atol=1e-6)
    assert np.mean(est.floor == test["floors"]) > 0.85


def test_weight_power_and_kneighbors_equal_scikit_learn():
    rss, pos, floors = make_survey(seed=6)
    queries, _, _ = make_survey(n_fp=80, seed=7)
    knn = WifiKnn(n_neighbors=5, metric="braycurtis", eps=0.0, weight_power=2.0)
    est = knn.fit(rss, pos, floors).predict(queries)
    sk = KNeighborsRegressor(n_neighbors=5, weights=lambda d: 1.0 / d**2, metric="braycurtis",
                             algorithm="brute").fit(knn.transform(rss), pos)
    ok = est.status == 0
    np.testing.assert_allclose(est.position_m[ok], sk.predict(knn.transform(queries))[ok],
                               rtol=0, atol=1e-9)
    idx, dist = knn.kneighbors(queries)
    sk_dist, sk_idx = sk.kneighbors(knn.transform(queries))
    np.testing.assert_array_equal(np.sort(idx, 1), np.sort(sk_idx, 1))
    np.testing.assert_allclose(dist, sk_dist, rtol=1e-12, atol=1e-12)


def test_floor_neighbors_vote_the_floor_and_position_uses_that_floor():
    # 2 near fingerprints on floor "a", 3 a little further on "b": 2-NN says "a",
    # a 5-neighbour floor vote says "b"; the position is then the 2-NN among b's.
    rss = np.array([[-50.0, -60.0], [-50.5, -60.0], [-53.0, -60.0], [-53.5, -60.0],
                    [-54.0, -60.0]])
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [12.0, 0.0], [14.0, 0.0]])
    floors = np.array(["a", "a", "b", "b", "b"], dtype=object)
    q = np.array([[-51.0, -60.0]])
    plain = WifiKnn(n_neighbors=2, representation="raw").fit(rss, pos, floors).predict(q)
    assert plain.floor[0] == "a"
    hier = WifiKnn(n_neighbors=2, representation="raw", floor_neighbors=5, weighted=False)
    est = hier.fit(rss, pos, floors).predict(q)
    assert est.floor[0] == "b" and est.neighbor_indices.shape == (1, 5)
    np.testing.assert_allclose(est.position_m[0], [11.0, 0.0])
    # buildings first: "a" alone outweighs each of "b1", "b2" but building B holds both
    floors2 = np.array(["a", "a", "b1", "b2", "b2"], dtype=object)
    flat = WifiKnn(n_neighbors=5, representation="raw", weighted=False).fit(rss, pos, floors2)
    assert flat.predict(q).floor[0] == "a"
    grouped = WifiKnn(n_neighbors=5, representation="raw", weighted=False,
                      groups_of_floor={"a": "A", "b1": "B", "b2": "B"}).fit(rss, pos, floors2)
    assert grouped.predict(q).floor[0] == "b2"


def test_selection_folds_keep_a_reference_point_on_one_side():
    # Each RP's scans are identical and RP positions are random: if a scan could meet its
    # own RP's copies, 1-NN would score 0 m. Out-of-fold by RP it cannot.
    rss, pos, floors = make_survey(n_fp=60, seed=8)
    rss_rep, pos_rep = np.repeat(rss, 5, axis=0), np.repeat(pos, 5, axis=0)
    rp = np.repeat(np.arange(60), 5)
    _, report = select_wifi_knn(rss_rep, pos_rep, np.repeat(floors, 5), groups=rp, validation="folds",
                                cell_m=1e-3, candidates={"n_neighbors": (1, 3)}, rng=0)
    assert min(row["mde_m"] for row in report["candidates"]) > 5.0
    _, derived = select_wifi_knn(rss_rep, pos_rep, np.repeat(floors, 5), validation="folds", cell_m=1e-3,
                                 candidates={"n_neighbors": (1, 3)}, rng=0)
    assert derived["n_groups"] == 60  # same floor and position = one RP
    # The buffered validation never meets a scan's twins beyond its share without a buffer.
    _, buffered = select_wifi_knn(rss_rep, pos_rep, np.repeat(floors, 5), groups=rp,
                                  candidates={"n_neighbors": (1, 3)}, rng=0)
    assert min(row["mde_m"] for row in buffered["candidates"]) > 1.0


def test_selection_picks_a_sensible_model_on_the_simulated_los_hall():
    from tests.estimation.test_wifi_models import seed001_site

    site = seed001_site()
    model, report = select_wifi_knn(site["rss"], site["pos"], site["floors"],
                                    groups=site["rp"], rng=0)
    assert report["n_queries"] == site["rss"].shape[0] and report["validation"] == "buffer"
    scores = [row["score"] for row in report["candidates"]]
    assert report["score"] == min(scores) and scores == sorted(scores)
    assert model.get_params()["n_neighbors"] == report["params"]["n_neighbors"]
    # 4 APs and 1.2 m RP spacing: averaging several RPs beats the nearest one
    assert report["params"]["n_neighbors"] >= 3
    err = np.linalg.norm(model.predict(site["test_rss"]).position_m - site["test_pos"], axis=1)
    default = WifiKnn().fit(site["rss"], site["pos"], site["floors"]).predict(site["test_rss"])
    err_default = np.linalg.norm(default.position_m - site["test_pos"], axis=1)
    assert err.mean() <= err_default.mean() + 0.05
    assert err.mean() < 1.2


def test_selection_rejects_bad_candidates():
    rss, pos, floors = make_survey(n_fp=30, seed=9)
    with pytest.raises(ValueError, match="Expected candidate keys"):
        select_wifi_knn(rss, pos, floors, candidates={"k": (1,)})
    with pytest.raises(ValueError, match="Expected 2 <= folds"):
        select_wifi_knn(rss, pos, floors, validation="folds", folds=1)
    with pytest.raises(ValueError, match="Expected every candidate k"):
        select_wifi_knn(rss, pos, floors, validation="folds", candidates={"n_neighbors": (29,)})
    with pytest.raises(ValueError, match="Expected every candidate k"):
        select_wifi_knn(rss, pos, floors, candidates={"n_neighbors": (30,)})


def test_selected_model_meets_the_ujiindoorloc_targets():
    from tests.estimation.test_wifi_models import uji

    data = uji()  # skips when the zip is absent
    groups_of_floor = {f: b for f, b in zip(data["floors"], data["building"])}
    model, report = select_wifi_knn(data["rss"], data["pos"], data["floors"], groups=data["rp"],
                                    groups_of_floor=groups_of_floor, rng=0)
    assert report["n_scans"] == 19861 and report["n_queries"] == 2000
    est = model.predict(data["test_rss"])
    err = np.linalg.norm(est.position_m - data["test_pos"], axis=1)
    assert (est.status == 0).all()
    assert err.mean() <= 6.5
    assert np.mean(est.floor == data["test_floors"]) >= 0.95
    building = np.array([groups_of_floor[f] for f in est.floor])
    assert np.mean(building == data["test_building"]) == 1.0
