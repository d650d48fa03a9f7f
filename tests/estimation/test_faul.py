"""FAUL (seed 000) on the simulated five-room flat, and its C-kNN baseline.

The site is ``app.simulation.scenarios.five_room_flat`` (seed 000 Fig. 1 as a deployment:
6 primary anchors, 10 secondary placeholders, 7 zones, LOS-sets as in the paper); surveys
are ``survey_lines`` (auxiliary anchors in the zone's secondary placeholders), test
reports are ``test_lines`` with ``plos=p`` (seed 000 §4.2's p-PLOS cases).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import app.estimation.faul as faul_module
from app.estimation.faul import DistanceFingerprintKnn, Faul, FaulEstimate
from app.estimation.trilateration import SolveStatus, solve_ranges
from app.simulation.scenarios import survey_lines, test_lines
from tests.estimation.faul_factories import (
    faul_site,
    labelled_survey,
    plos_reports,
    report_arrays,
    simulated_survey,
    survey_arrays,
    test_points,
)

SEED = 7


@pytest.fixture(scope="module")
def site():
    return faul_site()


@pytest.fixture(scope="module")
def points(site):
    """600 test points, area-weighted over the zones, 5 cm inside the zone boxes."""
    return test_points(site, 600, SEED, margin_m=0.05)


@pytest.fixture(scope="module")
def fitted(site):
    """Faul fitted on a survey at each density (f/m2), cached per module."""
    cache: dict[float, Faul] = {}

    def get(density: float) -> Faul:
        if density not in cache:
            fp, zones = simulated_survey(site, density, SEED)
            cache[density] = Faul().fit(site.anchor_positions_m, site.is_primary, site.los_sets,
                                        fp, zones, tag_height_m=site.tag_height_m)
        return cache[density]

    return get


@pytest.fixture(scope="module")
def reports(site, points):
    """p-PLOS test reports at the shared points, cached per p."""
    cache: dict[int, tuple] = {}

    def get(plos: int):
        if plos not in cache:
            cache[plos] = plos_reports(site, points, plos, SEED + 100 + plos)
        return cache[plos]

    return get


def _errors_m(est: FaulEstimate, truth_xy: np.ndarray) -> np.ndarray:
    return np.linalg.norm(est.position_m[:, :2] - truth_xy, axis=1)


def _mde_m(est: FaulEstimate, truth_xy: np.ndarray) -> float:
    err = _errors_m(est, truth_xy)
    assert np.isfinite(err).mean() > 0.98, "almost every report must be located"
    return float(np.nanmean(err))


# --------------------------------------------------------------------------- zones


def test_zone_identification_is_right_95_percent_at_25_fingerprints_per_m2(site, fitted):
    # Ordinary online reports (primaries only, with random dropout); paper: 99.7 % at 20 f/m2.
    lines = test_lines(site.deployment, rng=np.random.default_rng(SEED), n_points=800, wifi=False)
    d, _, true_zone = report_arrays(site, lines)
    zone = fitted(25.0).identify_zones(d, tag_height_m=site.tag_height_m)
    assert zone.shape == (d.shape[0],)
    assert np.mean(zone == true_zone) >= 0.95


def test_zone_vote_is_the_majority_of_the_three_nearest_coarse_positions():
    # Three primaries round a 10 m square; the zone DB holds hand-placed coarse positions
    # (fingerprints at exactly those points, noiseless) so the vote can be checked.
    anchors = np.array([[0, 0, 1], [10, 0, 1], [0, 10, 1], [10, 10, 1]], float)
    is_primary = np.array([True, True, True, False])
    los = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3]])
    db_xy = np.array([[5.0, 5.0], [5.2, 5.0], [4.0, 5.0], [5.0, 5.3], [8.0, 8.0]])
    db_zone = np.array([0, 1, 2, 1, 2])
    fp = np.linalg.norm(np.column_stack([db_xy, np.ones(5)])[:, None] - anchors[None], axis=2)
    fp[:, 3] += 3.0  # a badly biased auxiliary: coarse positions use the primaries only
    faul = Faul().fit(anchors, is_primary, los, fp, db_zone, tag_height_m=1.0)
    np.testing.assert_allclose(faul.zone_db_positions_m_, db_xy, atol=1e-6)

    query_xy = np.array([[5.12, 5.1], [4.1, 5.0], [8.0, 7.9]])
    q = np.linalg.norm(np.column_stack([query_xy, np.ones(3)])[:, None] - anchors[None], axis=2)
    q[:, 3] = 0.0  # online: the secondary placeholder is empty
    zone = faul.identify_zones(q, tag_height_m=1.0)
    # (5.12, 5.1): nearest 5.2/5.0 (z1), 5.0/5.0 (z0), 5.0/5.3 (z1) -> z1 by majority.
    # (4.1, 5.0): nearest 4.0 (z2), 5.0 (z0), 5.0/5.3 (z1) -> a three-way tie, the nearest wins.
    # (8.0, 7.9): nearest 8/8 (z2), then 5.2/5.0 (z1), 5.0/5.3 (z1) -> z1 outvotes the nearest.
    np.testing.assert_array_equal(zone, [1, 2, 1])


# --------------------------------------------------------------------------- Table 2


def test_3plos_is_plain_trilateration_on_the_los_set(site, fitted, reports):
    d, truth, true_zone = reports(3)
    est = fitted(25.0).predict(d, tag_height_m=site.tag_height_m)
    right = est.zone_index == true_zone
    assert right.mean() > 0.95
    assert not est.virtual_mask[right].any()
    assert np.isnan(est.virtual_distances_m[right]).all()

    # The LOS-set distances alone, unweighted (equal weights do not move the solution).
    los = site.los_sets[true_zone[right]]
    plain = np.full((right.sum(), d.shape[1]), np.nan)
    rows = np.arange(right.sum())[:, None]
    plain[rows, los] = d[right][rows, los]
    ref = solve_ranges(site.anchor_positions_m, plain, tag_height_m=site.tag_height_m,
                       dimension="2d")
    ok = ref.status == SolveStatus.OK
    assert ok.mean() > 0.99
    np.testing.assert_array_equal(est.used_mask[right], np.isfinite(plain))
    np.testing.assert_allclose(est.position_m[right][ok], ref.position_m[ok], atol=1e-5)
    # Paper: 4.71 cm on real DW1000 ranges; the simulated LOS sigma is 3.5 cm.
    assert 0.02 < _mde_m(est, truth) < 0.08


def test_mde_grows_as_the_los_set_loses_primaries(site, fitted, reports):
    # Seed 000 Table 2, one column (25 f/m2): 4.71 <= 5.22 <= 9.04 <= 12.3 cm.
    faul = fitted(25.0)
    mde = {}
    for p in (3, 2, 1, 0):
        d, truth, _ = reports(p)
        est = faul.predict(d, tag_height_m=site.tag_height_m)
        n_virtual = est.virtual_mask.sum(axis=1)
        right = est.zone_index == reports(p)[2]
        assert np.mean(n_virtual[right] == 3 - p) > 0.97  # 3 - p distances are virtual
        mde[p] = _mde_m(est, truth)
    noise_m = 0.005
    assert mde[3] <= mde[2] + noise_m <= mde[1] + 2 * noise_m <= mde[0] + 3 * noise_m
    assert mde[0] > mde[3] + 0.03  # the trend is real, not within the noise
    assert mde[0] < 0.30  # and 0-PLOS still localises (paper: 12.3 cm)


def test_sparse_surveys_degrade_0plos_more_than_2plos(site, fitted, reports):
    # Seed 000 Table 2: 2-PLOS 5.00 -> 5.31 cm, 0-PLOS 6.31 -> 19.8 cm from 100 to 6.25 f/m2.
    growth = {}
    for p in (2, 0):
        d, truth, _ = reports(p)
        dense = _mde_m(fitted(50.0).predict(d, tag_height_m=site.tag_height_m), truth)
        sparse = _mde_m(fitted(6.25).predict(d, tag_height_m=site.tag_height_m), truth)
        growth[p] = sparse - dense
    assert growth[0] > 0.02
    assert growth[0] > 2.0 * growth[2]


@pytest.mark.parametrize("density", [25.0, 12.5])
def test_faul_beats_conventional_knn_with_exact_labels_in_2plos(site, reports, density):
    # Seed 000 Table 4: at 25 f/m2, FAUL 5.22 cm vs C-kNN-E 11.02 cm (2-PLOS). Both methods
    # get the same survey; C-kNN also gets its true positions.
    fp, zones, xy = labelled_survey(site, density, SEED + 1)
    faul = Faul().fit(site.anchor_positions_m, site.is_primary, site.los_sets, fp, zones,
                      tag_height_m=site.tag_height_m)
    knn = DistanceFingerprintKnn(n_neighbors=3).fit(fp, xy)
    d, truth, _ = reports(2)
    faul_mde = _mde_m(faul.predict(d, tag_height_m=site.tag_height_m), truth)
    knn_xy, knn_status = knn.predict(d)
    assert (knn_status == SolveStatus.OK).all()
    knn_mde = float(np.mean(np.linalg.norm(knn_xy - truth, axis=1)))
    assert faul_mde < 0.8 * knn_mde


# --------------------------------------------------------------------------- VDM


def test_vdm_follows_eq4_on_the_common_elements_with_inverse_distance_weights():
    anchors = np.array([[0, 0, 2], [10, 0, 2], [0, 10, 2], [10, 10, 2], [5, 12, 2]], float)
    is_primary = np.array([True, True, True, False, False])
    los = np.array([[0, 3, 4]])
    fp = np.array([
        [5.0, 6.0, 7.0, 8.0, 9.0],
        [5.1, 6.0, 0.0, 8.5, 9.5],  # misses element 2: delta over elements 0, 1 only
        [9.0, 9.0, 9.0, 3.0, 0.0],  # far; and it lacks 4, so it never estimates 4
        [5.0, 6.0, 7.2, 0.0, 9.9],  # lacks 3: no candidate for 3, but one for 4
    ])
    faul = Faul(vdm_neighbors=2, eps_m=1e-9).fit(anchors, is_primary, los, fp, np.zeros(4, int))
    q = np.array([[5.0, 6.2, 7.0, 0.0, np.nan]])
    out = faul.virtual_distances(q, np.array([0]))

    d0 = np.sqrt(0.0**2 + 0.2**2 + 0.0**2)  # fp 0 over elements 0, 1, 2
    d1 = np.sqrt(0.1**2 + 0.2**2)  # fp 1 over elements 0, 1
    d3 = np.sqrt(0.0**2 + 0.2**2 + 0.2**2)  # fp 3 over 0, 1, 2
    # Column 3: candidates 0, 1, 2; nearest two are 0 and 1 (fp 2 is far).
    w0, w1 = 1 / (d0 + 1e-9), 1 / (d1 + 1e-9)
    np.testing.assert_allclose(out[0, 3], (w0 * 8.0 + w1 * 8.5) / (w0 + w1), rtol=1e-9)
    # Column 4: candidates 0, 1, 3; nearest two are 0 (0.2) and 1 (0.224), not 3 (0.283).
    np.testing.assert_allclose(out[0, 4], (w0 * 9.0 + w1 * 9.5) / (w0 + w1), rtol=1e-9)
    # The primary member is estimated too (here it is also measured), elsewhere NaN.
    assert np.isfinite(out[0, 0])
    assert np.isnan(out[0, [1, 2]]).all()
    assert d3 > d1  # (the premise of the column-4 check)


def test_vdm_recovers_the_true_distances_with_a_dense_survey(site, fitted, reports):
    # Seed 000 Table 1: VDM MDE 5.20 cm (0-PLOS, 100 f/m2) to 14.0 cm (6.25 f/m2).
    d, truth, zone = reports(0)
    faul = fitted(50.0)
    vdm = faul.virtual_distances(d, zone)
    los = site.los_sets[zone]
    rows = np.arange(d.shape[0])[:, None]
    true3d = np.linalg.norm(
        np.column_stack([truth, np.full(len(truth), site.tag_height_m)])[:, None, :]
        - site.anchor_positions_m[los], axis=2)
    err = np.abs(vdm[rows, los] - true3d)
    assert np.isfinite(err).mean() > 0.99
    assert np.nanmean(err) < 0.15
    outside = np.ones_like(vdm, dtype=bool)
    outside[rows, los] = False
    assert np.isnan(vdm[outside]).all()


def test_a_real_auxiliary_distance_replaces_the_virtual_one(site, fitted, reports):
    # Hot reconfiguration (seed 000 §4.3): in the 1-PLOS zones, the 2-PLOS case has an
    # auxiliary anchor in one secondary placeholder.
    faul = fitted(25.0)
    d, truth, true_zone = reports(2)
    est = faul.predict(d, tag_height_m=site.tag_height_m)
    rows = np.flatnonzero((est.zone_index == true_zone) & (faul.plos_[true_zone] == 1))
    assert rows.size > 100
    for i in rows[:20]:
        los = site.los_sets[true_zone[i]]
        aux = [j for j in los if not site.is_primary[j] and np.isfinite(d[i, j])]
        virt = [j for j in los if not np.isfinite(d[i, j])]
        assert len(aux) == 1 and len(virt) == 1
        assert est.used_mask[i, los].all()
        assert not est.virtual_mask[i, aux[0]] and np.isnan(est.virtual_distances_m[i, aux[0]])
        assert est.virtual_mask[i, virt[0]] and np.isfinite(est.virtual_distances_m[i, virt[0]])
    # The same report solved by hand: measured w_p = 3, virtual w_s = 1 (eq. 2').
    i = rows[0]
    ranges = np.where(est.virtual_mask[i], est.virtual_distances_m[i], np.where(est.used_mask[i], d[i], np.nan))
    weights = np.where(est.virtual_mask[i], 1.0, 3.0)
    ref = solve_ranges(site.anchor_positions_m, ranges[None], weights=weights[None],
                       tag_height_m=site.tag_height_m, dimension="2d")
    np.testing.assert_allclose(est.position_m[i], ref.position_m[0], atol=1e-6)
    # And the real distance helps: 2-PLOS beats 1-PLOS in these zones.
    d1, truth1, _ = reports(1)
    est1 = faul.predict(d1, tag_height_m=site.tag_height_m)
    err2 = _errors_m(est, truth)[rows]
    err1 = _errors_m(est1, truth1)[rows]
    assert np.nanmean(err2) < np.nanmean(err1)


def test_a_dead_primary_anchor_is_replaced_by_its_virtual_distance(site, fitted, reports):
    # Fault tolerance (seed 000 §4.3): Z3's LOS-set is {P2, P3, S9}; P3 stops responding.
    faul = fitted(25.0)
    d, truth, true_zone = reports(2)
    z3 = site.zone_ids.index("Z3")
    rows = np.flatnonzero(true_zone == z3)
    p3 = site.anchor_ids.index("P3")
    assert p3 in site.los_sets[z3] and np.isfinite(d[rows, p3]).all()
    dead = d[rows].copy()
    dead[:, p3] = 0.0
    est = faul.predict(dead, tag_height_m=site.tag_height_m)
    right = est.zone_index == z3
    assert right.mean() > 0.9
    assert est.virtual_mask[right, p3].all()
    assert np.isfinite(est.virtual_distances_m[right, p3]).all()
    assert (est.status[right] == SolveStatus.OK).all()
    assert np.nanmean(_errors_m(est, truth[rows])[right]) < 0.25


@pytest.mark.parametrize("density", [25.0, 12.5, 6.25])
@pytest.mark.parametrize("plos", [1, 0])
def test_faul_beats_conventional_knn_with_exact_labels_in_1plos_and_0plos(site, reports, density, plos):
    # Seed 000 Table 4 at 25 f/m2: FAUL 9.04 vs C-kNN-E 12.73 cm (1-PLOS), 12.3 vs 15.33 cm
    # (0-PLOS). At 0-PLOS all three LOS-set distances are virtual and FAUL is itself a kNN
    # in distance space; it keeps its edge through the VDM k chosen on the survey (with
    # k = 3 it lost to C-kNN at 25 f/m2 on the bench: 16.6 vs 16.0 cm).
    fp, zones, xy = labelled_survey(site, density, SEED + 1)
    faul = Faul().fit(site.anchor_positions_m, site.is_primary, site.los_sets, fp, zones,
                      tag_height_m=site.tag_height_m)
    knn = DistanceFingerprintKnn(n_neighbors=3).fit(fp, xy)
    d, truth, _ = reports(plos)
    faul_mde = _mde_m(faul.predict(d, tag_height_m=site.tag_height_m), truth)
    knn_xy, _ = knn.predict(d)
    knn_mde = float(np.mean(np.linalg.norm(knn_xy - truth, axis=1)))
    assert faul_mde < knn_mde


def _loo_vdm_curve(site, fp, zones, k_max, eps):
    """Reference for the "auto" VDM k, one held-out fingerprint at a time: stripped to its
    primaries (and each subset of its LOS-set primaries failed), its LOS-set members it
    then lacks estimated from the rest of its zone by eq. 4 with weights 1 / delta."""
    total, count = np.zeros(k_max), 0
    for z in np.unique(zones):
        rows = fp[zones == z]
        los = site.los_sets[z]
        los_primaries = [j for j in los if site.is_primary[j]]
        subsets = [()] + [tuple(c) for r in range(1, len(los_primaries) + 1)
                          for c in itertools.combinations(los_primaries, r)]
        for i, held in enumerate(rows):
            for failed in subsets:
                q = np.where(site.is_primary, held, np.nan)
                q[list(failed)] = np.nan
                for j in los:
                    if np.isfinite(q[j]) or not np.isfinite(held[j]):
                        continue
                    deltas, values = [], []
                    for c, other in enumerate(rows):
                        common = np.isfinite(q) & np.isfinite(other)
                        if c == i or not np.isfinite(other[j]) or not common.any():
                            continue
                        deltas.append(np.sqrt(np.sum((q[common] - other[common]) ** 2)))
                        values.append(other[j])
                    if not deltas:
                        continue
                    order = np.argsort(deltas, kind="stable")
                    delta, value = np.asarray(deltas)[order], np.asarray(values)[order]
                    for k in range(1, k_max + 1):
                        w = 1.0 / (delta[:k] + eps)
                        total[k - 1] += abs(np.sum(w * value[:k]) / np.sum(w) - held[j])
                    count += 1
    return total / count


def test_auto_vdm_k_is_the_leave_one_out_minimum_on_the_survey(site):
    # Z3 (LOS-set {P2, P3, S9}: four primary-failure subsets) and Z5 (all secondary).
    fp, zones = simulated_survey(site, 6.25, SEED)
    keep = np.isin(zones, [site.zone_ids.index("Z3"), site.zone_ids.index("Z5")])
    fp, zones = np.where(fp[keep] > 0, fp[keep], np.nan), zones[keep]
    faul = Faul().fit(site.anchor_positions_m, site.is_primary, site.los_sets, fp, zones)
    k_max = faul.vdm_cv_mde_m_.size
    ref = _loo_vdm_curve(site, fp, zones, k_max, faul.eps_m)
    np.testing.assert_allclose(faul.vdm_cv_mde_m_, ref, rtol=1e-9)
    assert faul.vdm_neighbors_ == int(np.argmin(ref)) + 1
    assert 1 < faul.vdm_neighbors_ < k_max  # an interior minimum: the choice is not a clamp


def test_auto_vdm_k_grows_with_the_survey_density(fitted):
    # Denser surveys hold more fingerprints within the noise of eq. 4: averaging more of
    # them pays; sparse ones must stay local.
    k = {density: fitted(density).vdm_neighbors_ for density in (50.0, 25.0, 6.25)}
    assert k[50.0] >= k[25.0] > k[6.25] >= 2


def test_a_fixed_vdm_k_is_used_as_given_and_an_empty_database_chooses_later(site):
    fp, zones = simulated_survey(site, 12.5, SEED)
    fixed = Faul(vdm_neighbors=3).fit(site.anchor_positions_m, site.is_primary, site.los_sets, fp, zones)
    assert fixed.vdm_neighbors_ == 3 and np.isnan(fixed.vdm_cv_mde_m_).all()

    empty = Faul().fit(site.anchor_positions_m, site.is_primary, site.los_sets,
                       np.zeros((0, site.anchor_positions_m.shape[0])), np.zeros(0, int))
    assert empty.vdm_neighbors_ == 3 and np.isnan(empty.vdm_cv_mde_m_).all()
    empty.add_fingerprints(fp, zones)  # the vectors that hold their whole LOS-set
    chosen = Faul().fit(site.anchor_positions_m, site.is_primary, site.los_sets,
                        empty.distance_db_m_, empty.distance_db_zones_)
    assert np.isfinite(empty.vdm_cv_mde_m_).all()
    assert empty.vdm_neighbors_ == chosen.vdm_neighbors_


# --------------------------------------------------------------------------- DB update


def test_online_update_adds_only_vectors_with_the_whole_los_set(site):
    # Survey everything but Z4, then let vectors from Z4 with auxiliaries present arrive.
    fp, zones = simulated_survey(site, 12.5, SEED)
    z4 = site.zone_ids.index("Z4")
    keep = zones != z4
    faul = Faul().fit(site.anchor_positions_m, site.is_primary, site.los_sets, fp[keep], zones[keep],
                      tag_height_m=site.tag_height_m)
    pts = test_points(site, 300, SEED + 3, margin_m=0.1)
    zone_of = np.array([site.zone_index(z) for z in _zones_of(site, pts)])
    pts = pts[zone_of == z4]
    d, truth, _ = plos_reports(site, pts, 1, SEED + 4)
    before = faul.predict(d, tag_height_m=site.tag_height_m)
    assert not (before.zone_index == z4).any()  # no fingerprint knows Z4 yet

    full, _, _ = plos_reports(site, pts, 3, SEED + 5)  # auxiliaries in S10, S11
    partial = full.copy()
    partial[:, site.los_sets[z4][2]] = np.nan
    n_db = faul.distance_db_m_.shape[0]
    faul.add_fingerprints(np.vstack([full, partial]), np.full(2 * len(full), z4))
    assert faul.distance_db_m_.shape[0] == n_db + len(full)
    faul.add_fingerprints(full[:3], np.full(3, -1))  # "no zone": ignored
    assert faul.distance_db_m_.shape[0] == n_db + len(full)

    after = faul.predict(d, tag_height_m=site.tag_height_m)
    assert np.mean(after.zone_index == z4) > 0.9
    assert np.nanmean(_errors_m(after, truth)) < 0.3


def _zones_of(site, xy):
    from app.estimation.geometry import points_in_polygon

    out = [None] * len(xy)
    for z in reversed(range(len(site.zone_ids))):
        for i in np.flatnonzero(points_in_polygon(xy, site.polygon(z))):
            out[i] = site.zone_ids[z]
    return out


def test_an_empty_database_filled_online_gives_fault_tolerant_localisation(site):
    faul = Faul().fit(site.anchor_positions_m, site.is_primary, site.los_sets,
                      np.zeros((0, site.anchor_positions_m.shape[0])), np.zeros(0, int))
    d, truth, _ = plos_reports(site, test_points(site, 50, SEED, margin_m=0.1), 1, SEED)
    est = faul.predict(d)
    assert (est.zone_index == -1).all() and (est.status == SolveStatus.TOO_FEW_RANGES).all()
    assert np.isnan(est.position_m).all()
    fp, zones, _ = labelled_survey(site, 25.0, SEED)
    faul.add_fingerprints(fp, zones)
    assert faul.distance_db_m_.shape[0] == np.isfinite(fp[np.arange(len(fp))[:, None], site.los_sets[zones]]).all(axis=1).sum()
    est = faul.predict(d)
    assert (est.status == SolveStatus.OK).mean() > 0.95
    assert np.nanmean(_errors_m(est, truth)) < 0.3


# --------------------------------------------------------------------------- degenerate


def test_a_survey_without_auxiliary_anchors_gives_no_solution_but_no_crash(site, reports):
    # Nothing in the distance DB holds a secondary placeholder: 1- and 0-PLOS zones cannot
    # get virtual distances, so fewer than 3 LOS-set distances remain.
    lines = survey_lines(dict(site.deployment, wifi_aps=[]), density_per_m2=12.5,
                         rng=np.random.default_rng(SEED), auxiliary=False)
    fp, zones = survey_arrays(site, lines)
    faul = Faul().fit(site.anchor_positions_m, site.is_primary, site.los_sets, fp, zones)
    d, _, true_zone = reports(1)
    est = faul.predict(d)
    assert np.mean(est.zone_index == true_zone) > 0.9  # the zone DB still works
    assert (est.status == SolveStatus.TOO_FEW_RANGES).all()
    assert np.isnan(est.position_m).all()
    # Only primary distances can be virtual (Z3's annulled primary P3), never a secondary.
    assert not est.virtual_mask[:, ~site.is_primary].any()
    assert (est.used_mask.sum(axis=1) <= 2).all()


def test_a_zone_without_fingerprints_has_no_virtual_distances(site):
    fp, zones = simulated_survey(site, 6.25, SEED)
    z5 = site.zone_ids.index("Z5")
    faul = Faul().fit(site.anchor_positions_m, site.is_primary, site.los_sets, fp[zones != z5],
                      zones[zones != z5])
    d = np.where(np.isfinite(fp[zones == z5][:5]), fp[zones == z5][:5], 0.0)
    assert np.isnan(faul.virtual_distances(d, np.full(5, z5))).all()
    assert np.isnan(faul.virtual_distances(d, np.full(5, -1))).all()


def test_reports_with_fewer_than_three_distances_have_no_zone(site, fitted):
    d = np.zeros((2, site.anchor_positions_m.shape[0]))
    d[0, :2] = [3.0, 4.0]
    est = fitted(6.25).predict(d)
    np.testing.assert_array_equal(est.zone_index, [-1, -1])
    assert (est.status == SolveStatus.TOO_FEW_RANGES).all()


def test_batch_equals_one_report_at_a_time_and_chunking_changes_nothing(site, fitted, reports,
                                                                       monkeypatch):
    faul = fitted(12.5)
    d, _, _ = reports(0)
    d = d[:40]
    batch = faul.predict(d)
    single = np.vstack([faul.predict(row).position_m for row in d])
    np.testing.assert_allclose(batch.position_m, single, atol=1e-9)
    monkeypatch.setattr(faul_module, "_CHUNK_ELEMENTS", 64)
    chunked = faul.predict(d)
    np.testing.assert_allclose(chunked.position_m, batch.position_m, atol=1e-9)
    np.testing.assert_array_equal(chunked.zone_index, batch.zone_index)


def test_bad_inputs_raise(site):
    a, prim, los = site.anchor_positions_m, site.is_primary, site.los_sets
    m = a.shape[0]
    fp = np.full((4, m), 5.0)
    z = np.zeros(4, int)
    with pytest.raises(ValueError, match="anchor_positions_m"):
        Faul().fit(a[:, :2], prim, los, fp, z)
    with pytest.raises(ValueError, match="is_primary"):
        Faul().fit(a, prim[:-1], los, fp, z)
    with pytest.raises(ValueError, match="los_sets"):
        Faul().fit(a, prim, los[:, :2], fp, z)
    with pytest.raises(ValueError, match="los_sets columns"):
        Faul().fit(a, prim, los + m, fp, z)
    with pytest.raises(ValueError, match="distinct"):
        Faul().fit(a, prim, np.array([[0, 0, 1]]), fp, z)
    with pytest.raises(ValueError, match="fingerprint_distances_m"):
        Faul().fit(a, prim, los, fp[:, :-1], z)
    with pytest.raises(ValueError, match="non-negative"):
        Faul().fit(a, prim, los, -fp, z)
    with pytest.raises(ValueError, match="fingerprint_zones"):
        Faul().fit(a, prim, los, fp, np.full(4, len(los)))
    with pytest.raises(ValueError, match="fingerprint_zones"):
        Faul().fit(a, prim, los, fp, z[:3])
    with pytest.raises(ValueError, match="primary anchors"):
        Faul().fit(a, np.zeros(m, bool), los, fp, z)
    with pytest.raises(ValueError, match="vdm_neighbors"):
        Faul(vdm_neighbors=0).fit(a, prim, los, fp, z)
    with pytest.raises(ValueError, match="vdm_neighbors 'auto' or an integer"):
        Faul(vdm_neighbors="five").fit(a, prim, los, fp, z)
    with pytest.raises(ValueError, match="w_secondary"):
        Faul(w_secondary=-1.0).fit(a, prim, los, fp, z)
    with pytest.raises(ValueError, match="fitted"):
        Faul().predict(fp)
    faul = Faul().fit(a, prim, los, fp, z)
    with pytest.raises(ValueError, match=rf"\(n, {m}\)"):
        faul.predict(fp[:, :3])
    with pytest.raises(ValueError, match="inf"):
        faul.predict(np.full((1, m), np.inf))
    with pytest.raises(ValueError, match="tag_height_m"):
        faul.predict(fp, tag_height_m=np.ones(3))
    with pytest.raises(ValueError, match="zone_index"):
        faul.virtual_distances(fp, np.full(4, 99))
    with pytest.raises(ValueError, match="zones"):
        faul.add_fingerprints(fp, np.zeros(2, int))
    with pytest.raises(ValueError, match="n_neighbors <= n_samples_fit"):
        DistanceFingerprintKnn(n_neighbors=5).fit(fp, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="positions_m"):
        DistanceFingerprintKnn().fit(fp, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="fitted"):
        DistanceFingerprintKnn().predict(fp)


# --------------------------------------------------------------------------- C-kNN


def test_cknn_averages_the_k_nearest_positions_on_common_elements():
    fp = np.array([
        [1.0, 2.0, 3.0],
        [1.1, 2.0, 0.0],  # element 2 missing: compared on 0, 1 only
        [1.0, 2.0, 9.0],
        [5.0, 5.0, 5.0],
    ])
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 4.0], [9.0, 9.0]])
    knn = DistanceFingerprintKnn(n_neighbors=2).fit(fp, xy)
    pos, status = knn.predict(np.array([[1.0, 2.0, 3.1], [0.0, 0.0, 5.0], [0.0, 0.0, 0.0]]))
    # Row 0: fp 0 (0.1) and fp 1 (0.1 over two elements) -> unweighted mean.
    np.testing.assert_allclose(pos[0], [0.5, 0.0])
    # Row 1: only element 2 is measured; fp 1 shares nothing, fp 3 (0) and fp 0 (2).
    np.testing.assert_allclose(pos[1], [4.5, 4.5])
    # Row 2: nothing measured.
    assert np.isnan(pos[2]).all()
    np.testing.assert_array_equal(status, [SolveStatus.OK, SolveStatus.OK, SolveStatus.TOO_FEW_RANGES])
    one = DistanceFingerprintKnn(n_neighbors=1).fit(fp, xy)  # seed 003's FPE
    np.testing.assert_allclose(one.predict(fp)[0], xy)
