"""Anchor self-calibration: exact recovery, the CRLB on LOS links, 3 sigma under 20 % NLOS,
the frame and the heights, statuses per anchor, and refusals that name what is wrong."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.estimation.anchor_calibration import (
    AnchorStatus,
    CalibrationError,
    LinkStatus,
    calibrate_anchors,
    calibration_crlb,
    links_needed,
)
from app.estimation.trilateration import crlb_rmse_2d
from app.simulation.anchor_ranging import flat_anchors, simulate_anchor_ranges
from app.simulation.channel import UwbChannel
from tests.estimation.calibration_factories import LAYOUTS, exact_pairs, flat_layout, run_trial, warehouse_layout

LOS_SIGMA_M = UwbChannel().los_sigma_m


@pytest.fixture(params=sorted(LAYOUTS), scope="module")
def layout(request):
    return LAYOUTS[request.param]()


def _calibrate(pairs, d, X, pinned, **kw):
    kw.setdefault("heights_m", X[:, 2])
    return calibrate_anchors(pairs, d, n_anchors=X.shape[0], pinned_m=pinned, **kw)


# --------------------------------------------------------------------------- accuracy


def test_exact_ranges_recover_every_anchor(layout):
    pairs, d = exact_pairs(layout.positions_m, max_range_m=30.0)
    res = _calibrate(pairs, d, layout.positions_m, layout.pinned_m)
    assert res.placed.all()
    np.testing.assert_allclose(res.position_m, layout.positions_m, atol=1e-6)
    assert (res.status[list(layout.pins)] == AnchorStatus.PINNED).all()
    assert (res.status[layout.free] == AnchorStatus.PLACED).all()
    np.testing.assert_array_equal(res.position_m[list(layout.pins)], layout.positions_m[list(layout.pins)])
    assert res.rmse_m < 1e-6 and res.links_rejected.size == 0
    assert (res.sigma_m[list(layout.pins)] == 0).all() and (res.sigma_m[layout.free] > 0).all()


def test_rmse_within_1_1_crlb_on_los_links(layout):
    """Seeded ranging, 20 rounds per pair (LOS sigma 3.5 cm): the horizontal RMSE of the
    free anchors over 12 draws is within 1.1x the Cramer-Rao bound (bench/anchor_calibration.py
    measures it over 200)."""
    sq_err, bound = [], []
    for seed in range(12):
        t = run_trial(layout, seed=seed)
        assert t.result.placed.all()
        sq_err.append(t.error_xy_m[layout.free] ** 2)
        bound.append(t.crlb_xy_m2(los_sigma_m=LOS_SIGMA_M)[layout.free])
    rmse, crlb = np.sqrt(np.mean(sq_err)), np.sqrt(np.mean(bound))
    assert rmse <= 1.1 * crlb, (rmse, crlb)
    assert rmse >= 0.9 * crlb  # no bound below the bound: the comparison itself is right


def test_sigma_follows_the_error_on_los_links(layout):
    """The covariance, scaled by the variance factor, neither hides the error on LOS links
    nor inflates it: horizontal squared error / the covariance's trace near 1 (z is the
    known height's, exact in the simulation)."""
    ratios = []
    for seed in range(6):
        t = run_trial(layout, seed=seed)
        f = layout.free
        cov = t.result.covariance_m2
        ratios.append(np.sum(t.error_xy_m[f] ** 2) / np.sum(cov[f, 0, 0] + cov[f, 1, 1]))
        assert 0.9 < t.result.variance_factor < 1.5
    assert 0.7 < np.mean(ratios) < 1.2


@pytest.mark.parametrize("powers", [True, False], ids=["diagnostics", "no-diagnostics"])
def test_twenty_percent_nlos_no_anchor_beyond_3_sigma(layout, powers):
    """Obstacles on 20 % of the links (the channel's positive excess, first path weakened):
    every anchor placed, none more than 3 sigma off, the NLOS links found."""
    found, nlos = 0, 0
    for seed in range(8):
        t = run_trial(layout, seed=seed, nlos_share=0.2, powers=powers)
        res = t.result
        assert t.samples.nlos_link_share >= 0.2
        assert res.placed.all()
        f = layout.free
        assert (t.error_m[f] <= 3.0 * res.sigma_m[f]).all(), (seed, t.error_m[f] / res.sigma_m[f])
        true_nlos = t.samples.nlos[res.link_pairs[:, 0], res.link_pairs[:, 1]]
        rejected = np.isin(res.link_status, LinkStatus.rejected())
        found += (true_nlos & rejected).sum()
        nlos += true_nlos.sum()
        assert (rejected & ~true_nlos).sum() <= 2
        assert (res.link_residual_m[rejected & true_nlos] > 0).mean() > 0.9  # NLOS measures long
    assert found / nlos > 0.95


def test_links_that_disagree_without_diagnostics_are_rejected_by_residual():
    """No powers, and NLOS excess that does not vary between rounds (so no spread): the
    residual test alone finds them and names each with its residual."""
    layout = flat_layout()
    X = layout.positions_m
    rng = np.random.default_rng(4)
    s = simulate_anchor_ranges(X, None, rng=rng, rounds=20)
    biased = {(1, 8), (4, 13), (6, 10), (2, 14)}  # P2-S9, P5-S14, S7-S11, P3-S15
    d = s.distance_m.copy()
    for i, j in biased:
        d[(s.pairs[:, 0] == i) & (s.pairs[:, 1] == j)] += 0.3
    res = _calibrate(s.pairs, d, X, layout.pinned_m, height_sigma_m=0.01)
    rejected = {tuple(res.link_pairs[k]) for k in res.links_rejected}
    assert rejected == biased
    assert (res.link_status[res.links_rejected] == LinkStatus.RESIDUAL).all()
    np.testing.assert_allclose(res.link_residual_m[res.links_rejected], 0.3, atol=0.03)
    err = np.linalg.norm(res.position_m - X, axis=1)
    assert (err[layout.free] <= 3 * res.sigma_m[layout.free]).all()
    assert res.rmse_m < 0.02


def test_walled_flat_keeps_and_corrects_the_nlos_links_it_needs():
    """The demo flat behind its walls: 70 % of the links NLOS, and the anchors of the small
    bedroom see only each other in LOS. Their NLOS links stay, corrected by the excess the
    other NLOS links show; every anchor is placed within 3 sigma."""
    xyz, ids, walls = flat_anchors()
    layout = flat_layout()
    for seed in range(3):
        rng = np.random.default_rng(seed)
        s = simulate_anchor_ranges(xyz, walls, rng=rng, rounds=20)
        assert s.nlos_link_share > 0.5
        res = _calibrate(s.pairs, s.distance_m, xyz, layout.pinned_m, height_sigma_m=0.01,
                         rx_power_dbm=s.rx_power_dbm, fp_power_dbm=s.fp_power_dbm)
        assert res.placed.all()
        err = np.linalg.norm(res.position_m - xyz, axis=1)
        assert (err[layout.free] <= 3 * res.sigma_m[layout.free]).all()
        assert 0.1 < res.nlos_excess_m < 0.6 and res.nlos_excess_sigma_m > 0
        assert np.nanmax(err) < 0.3


# --------------------------------------------------------------------------- frame and heights


def _flat_samples(seed: int = 1):
    xyz, ids, _ = flat_anchors()
    s = simulate_anchor_ranges(xyz, None, rng=np.random.default_rng(seed), rounds=10)
    return xyz, ids, s


def _pins(xyz, full=(), **partial):
    p = np.full(xyz.shape, np.nan)
    for a in full:
        p[a] = xyz[a]
    for name, coords in partial.items():
        a = int(name[1:])
        for c in coords:
            p[a, "xyz".index(c)] = xyz[a, "xyz".index(c)]
    return p


def test_origin_axis_and_side_fix_the_frame():
    """P4 the origin, P6's y (and height) the x axis: the layout fits those pins mirrored
    and turned half round as well, so a side is needed; a rough position of P2 (off the
    axis, away from the origin) picks the one meant. P1's, straight north of the origin,
    cannot tell a layout from its mirror image across the north line."""
    xyz, ids, s = _flat_samples()
    pinned = _pins(xyz, full=(3,), a5="yz")
    with pytest.raises(CalibrationError, match="mirror image open") as e:
        _calibrate(s.pairs, s.distance_m, xyz, pinned, anchor_ids=ids)
    assert e.value.problem == "pins" and "'P4', 'P6'" in str(e.value)
    hint = np.full((16, 2), np.nan)
    hint[1] = xyz[1, :2] + [0.8, -0.6]  # P2 roughly where it is
    res = _calibrate(s.pairs, s.distance_m, xyz, pinned, side_hint_m=hint)
    assert res.placed.all() and np.nanmax(np.linalg.norm(res.position_m - xyz, axis=1)) < 0.05
    assert res.status[3] == AnchorStatus.PINNED and res.status[5] == AnchorStatus.PLACED
    assert res.position_m[5, 1] == xyz[5, 1] and abs(res.position_m[5, 0] - xyz[5, 0]) < 0.05
    hint = np.full((16, 2), np.nan)
    hint[0] = xyz[0, :2]
    with pytest.raises(CalibrationError, match=r"side given \('P1'\) does not pick one"):
        _calibrate(s.pairs, s.distance_m, xyz, pinned, side_hint_m=hint, anchor_ids=ids)


@pytest.mark.parametrize(
    ("full", "partial", "words"),
    [
        ((3,), {}, "too few pins: 2 pinned coordinates"),
        ((), {"a0": "x", "a3": "x", "a5": "x"}, "do not fix the frame"),
        ((3, 5), {}, "mirror image open"),
        ((3, 11, 5), {}, "mirror image open"),  # P4, S12, P6 on the south wall: one line
        ((), {}, "too few pins: 0 pinned coordinates"),
    ],
    ids=["one-anchor", "x-only", "two-anchors", "collinear", "none"],
)
def test_pins_that_do_not_fix_the_frame_are_refused(full, partial, words):
    xyz, ids, s = _flat_samples()
    with pytest.raises(CalibrationError, match=words) as e:
        _calibrate(s.pairs, s.distance_m, xyz, _pins(xyz, full=full, **partial), anchor_ids=ids)
    assert e.value.problem == "pins"


def test_heights_the_geometry_cannot_observe_are_refused():
    xyz, ids, s = _flat_samples()
    pinned = _pins(xyz, full=(0, 3, 5))
    heights = xyz[:, 2].copy()
    heights[7] = np.nan  # S8, level with every other anchor
    with pytest.raises(CalibrationError, match="heights of 'S8' are not observable") as e:
        _calibrate(s.pairs, s.distance_m, xyz, pinned, heights_m=heights, anchor_ids=ids)
    assert e.value.problem == "heights" and e.value.anchors == (7,)
    with pytest.raises(CalibrationError, match="not observable"):
        _calibrate(s.pairs, s.distance_m, xyz, pinned, heights_m=np.full(16, np.nan), anchor_ids=ids)
    with pytest.raises(CalibrationError, match="nothing fixes the heights"):
        _calibrate(s.pairs, s.distance_m, xyz, _pins(xyz, a0="xy", a3="xy", a5="xy"), heights_m=np.full(16, np.nan))


def test_heights_are_solved_where_the_geometry_observes_them():
    """Anchors at two heights (ceiling 6 m, walls 3 m): three with unknown heights are
    solved in z from the ranges, the rest held by their known mount heights."""
    layout = warehouse_layout()
    X = layout.positions_m.copy()
    X[::2, 2] = 3.0
    s = simulate_anchor_ranges(X, None, rng=np.random.default_rng(2), rounds=20)
    heights = X[:, 2].copy()
    unknown = [7, 8, 14]
    heights[unknown] = np.nan
    res = _calibrate(s.pairs, s.distance_m, X, layout.pinned_m, heights_m=heights, height_sigma_m=0.01)
    assert res.placed.all()
    err_z = np.abs(res.position_m[:, 2] - X[:, 2])
    assert (err_z[unknown] < 0.1).all() and (err_z[unknown] <= 3 * np.sqrt(res.covariance_m2[unknown, 2, 2])).all()
    sigma_z = np.sqrt(res.covariance_m2[:, 2, 2])
    assert (sigma_z[unknown] > np.delete(sigma_z, unknown).max()).all() and (sigma_z[unknown] < 0.1).all()


def test_pinned_z_and_loose_heights_constrain_z():
    """Mount heights given 0.5 m too high within 1 m: level ranges barely see z (a
    distance depends on dz^2), so each z is known little better than its prior, and its
    sigma says so; pinned z stay as pinned and x, y are unaffected."""
    xyz, ids, s = _flat_samples()
    heights = xyz[:, 2] + 0.5
    res = _calibrate(s.pairs, s.distance_m, xyz, _pins(xyz, full=(0, 3, 5)), heights_m=heights, height_sigma_m=1.0)
    free = np.ones(16, bool)
    free[[0, 3, 5]] = False
    z = res.position_m[free, 2]
    assert (np.abs(z - xyz[free, 2]) <= 3 * np.sqrt(res.covariance_m2[free, 2, 2])).all()
    assert (np.sqrt(res.covariance_m2[free, 2, 2]) > 0.1).all()
    np.testing.assert_array_equal(res.position_m[[0, 3, 5], 2], xyz[[0, 3, 5], 2])
    assert np.nanmax(np.linalg.norm(res.position_m[:, :2] - xyz[:, :2], axis=1)) < 0.05


# --------------------------------------------------------------------------- statuses and refusals


def test_an_anchor_with_too_few_links_is_refused_by_name():
    xyz, ids, s = _flat_samples()
    keep = ~((s.pairs == 9).any(axis=1) & ~np.isin(s.pairs, [0, 1]).any(axis=1))  # S10 ranges only P1, P2
    with pytest.raises(CalibrationError, match=r"anchor 'S10' has 2 links \(to 'P1', 'P2'\), needs at least 3") as e:
        _calibrate(s.pairs[keep], s.distance_m[keep], xyz, _pins(xyz, full=(0, 3, 5)), anchor_ids=ids)
    assert e.value.problem == "links" and e.value.anchors == (9,)
    np.testing.assert_array_equal(links_needed(np.array([0, 1, 2, 3])), [0, 2, 3, 4])


def test_cannot_place_is_a_status_per_anchor():
    """S9 keeps three links and one of them is 2 m off: the rest place the others; S9 is
    TOO_FEW_LINKS. Four extra anchors ranging only each other are NOT_RIGID (nothing ties
    them to the pins); an anchor with no ranges is NO_RANGES."""
    xyz, ids, s = _flat_samples()
    X = np.vstack([xyz, [[20, 0, 2], [23, 0, 2], [23, 3, 2], [20, 3, 2]], [[30, 30, 2]]])
    keep = ~((s.pairs == 8).any(axis=1) & ~np.isin(s.pairs, [1, 2, 14]).any(axis=1))
    pairs, d = s.pairs[keep], s.distance_m[keep].copy()
    d[(pairs == [2, 8]).all(axis=1)] += 2.0
    extra, de = exact_pairs(X[16:20])
    pairs = np.vstack([pairs, extra + 16])
    d = np.concatenate([d, de])
    res = _calibrate(pairs, d, X, _pins(X, full=(0, 3, 5)))
    assert res.status[8] == AnchorStatus.TOO_FEW_LINKS and np.isnan(res.position_m[8]).all()
    assert (res.status[16:20] == AnchorStatus.NOT_RIGID).all()
    assert res.status[20] == AnchorStatus.NO_RANGES
    others = np.setdiff1d(np.arange(16), [0, 3, 5, 8])
    assert (res.status[others] == AnchorStatus.PLACED).all()
    assert np.nanmax(np.linalg.norm(res.position_m[others] - X[others], axis=1)) < 0.05
    bad = np.flatnonzero((res.link_pairs == [2, 8]).all(axis=1))
    assert res.link_status[bad] in (LinkStatus.RESIDUAL, LinkStatus.UNUSED)


def test_an_anchor_whose_links_all_run_to_one_line_is_not_placed():
    """Warehouse corner W24 ranges only W11, W17, W23 (on the line x = 50): it fits as
    well mirrored to x = 38, so it is NOT_RIGID rather than placed on a guess."""
    layout = warehouse_layout()
    X = layout.positions_m
    pairs, d = exact_pairs(X, max_range_m=30.0)
    keep = ~((pairs == 23).any(axis=1) & ~np.isin(pairs, [10, 16, 22]).any(axis=1))
    res = _calibrate(pairs[keep], d[keep], X, layout.pinned_m)
    assert res.status[23] == AnchorStatus.NOT_RIGID
    assert (res.status[:23][layout.free[:23]] == AnchorStatus.PLACED).all()


@pytest.mark.parametrize(
    ("mutate", "words"),
    [
        (lambda p, d: (np.vstack([p, [[0, 16]]]), np.append(d, 3.0)), "anchor index 16, but n_anchors = 16"),
        (lambda p, d: (np.vstack([p, [[4, 4]]]), np.append(d, 3.0)), "ranges anchor #4 to itself"),
        (lambda p, d: (p, np.where(np.arange(d.size) == 3, -1.0, d)), "distance_m >= 0"),
        (lambda p, d: (p, np.where(np.arange(d.size) == 3, np.nan, d)), "finite distance_m"),
        (lambda p, d: (p[:, :1], d), "pairs of shape"),
        (lambda p, d: (p.astype(float), d), "integer anchor indices"),
    ],
)
def test_malformed_input_is_refused(mutate, words):
    xyz, ids, s = _flat_samples()
    pairs, d = mutate(s.pairs, s.distance_m)
    with pytest.raises(CalibrationError, match=words) as e:
        _calibrate(pairs, d, xyz, _pins(xyz, full=(0, 3, 5)))
    assert e.value.problem == "input" and isinstance(e.value, ValueError)


def test_result_shapes_and_link_table():
    layout = flat_layout()
    t = run_trial(layout, seed=0, nlos_share=0.2)
    r = t.result
    n, L = 16, r.link_pairs.shape[0]
    assert r.position_m.shape == (n, 3) and r.covariance_m2.shape == (n, 3, 3) and r.sigma_m.shape == (n,)
    assert L == 120 and (r.link_pairs[:, 0] < r.link_pairs[:, 1]).all()
    for a in (r.link_distance_m, r.link_samples, r.link_sigma_m, r.link_residual_m, r.link_status):
        assert a.shape == (L,)
    assert r.links_used.sum() == 2 * (r.link_status == LinkStatus.USED).sum()
    assert r.dof > 0 and r.converged and r.range_sigma_m == pytest.approx(LOS_SIGMA_M, rel=0.15)
    np.testing.assert_allclose(r.covariance_m2, np.swapaxes(r.covariance_m2, 1, 2))


# --------------------------------------------------------------------------- the bound, purity


def test_crlb_of_one_free_anchor_is_the_trilateration_bound():
    """With every other anchor known and heights equal, the bound of one anchor is the
    2D position bound of a tag among those anchors (trilateration.crlb_rmse_2d)."""
    xyz, _, _ = flat_anchors()
    pairs = np.array([[a, 7] for a in range(16) if a != 7])
    pinned = np.ones((16, 3), bool)
    pinned[7, :2] = False
    cov = calibration_crlb(xyz, pairs, np.full(15, 0.02), pinned=pinned)
    expected = crlb_rmse_2d(np.delete(xyz, 7, axis=0), xyz[7:8], range_sigma_m=0.02)[0]
    assert np.sqrt(cov[7, 0, 0] + cov[7, 1, 1]) == pytest.approx(expected, rel=1e-9)
    assert (cov[np.arange(16) != 7] == 0).all()


def test_module_imports_no_service_modules():
    root = Path(__file__).resolve().parents[2]
    code = ("import json, sys; import app.estimation.anchor_calibration; "
            "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True)
    loaded = set(json.loads(out.stdout))
    assert "scipy" in loaded
    assert not loaded & {"fastapi", "starlette", "pydantic", "sqlalchemy", "uvicorn", "alembic"}
