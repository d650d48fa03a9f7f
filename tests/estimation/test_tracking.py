"""PositionTracker: CV Kalman filter on fixes, range-only EKF, gating, batching."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from app.estimation.tracking import PositionTracker, TrackerSettings, TrackUpdate
from app.estimation.trilateration import solve_ranges

REPO_ROOT = Path(__file__).resolve().parents[2]
GATE_2DOF = chi2.ppf(0.999, 2)


def datasets_dir() -> Path:
    env = os.environ.get("LOCUS_DATASETS_DIR")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "datasets"


# --------------------------------------------------------------------------- factories


def straight_walk(t_s: np.ndarray, *, speed_mps=(1.0, 0.5), start_m=(2.0, 3.0)) -> np.ndarray:
    """(n, 2) positions of a constant-velocity walk at the times t_s."""
    return np.asarray(start_m) + np.outer(t_s, speed_mps)


def noisy_fixes(truth_m: np.ndarray, sigma_m: float, seed: int):
    rng = np.random.default_rng(seed)
    z = truth_m + rng.normal(0.0, sigma_m, truth_m.shape)
    R = np.broadcast_to(np.eye(2) * sigma_m**2, (len(z), 2, 2)).copy()
    return z, R


def track_one(tracker: PositionTracker, t_s, z_m, R_m2, track_id: str = "tag") -> TrackUpdate:
    return tracker.update([track_id] * len(t_s), t_s, z_m, R_m2)


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


CORNERS_M = np.array([[0.0, 0.0, 2.5], [10.0, 0.0, 2.5], [10.0, 10.0, 2.5], [0.0, 10.0, 2.5]])


def round_robin_ranges(truth_fn, *, rate_hz=10.0, duration_s=30.0, sigma_m=0.1, bias_m=0.0,
                       tag_height_m=1.0, seed=0):
    """One range per timestamp to the CORNERS_M anchors in turn: t, anchors, ranges, truth."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    truth = truth_fn(t)
    anchors = CORNERS_M[np.arange(t.size) % len(CORNERS_M)]
    p3 = np.column_stack([truth, np.full(t.size, tag_height_m)])
    ranges = np.linalg.norm(p3 - anchors, axis=1) + bias_m + rng.normal(0, sigma_m, t.size)
    return t, anchors, ranges, truth


def circle_walk(t_s: np.ndarray) -> np.ndarray:
    """Radius 3 m round the middle of CORNERS_M at 0.6 m/s."""
    w = 0.6 / 3.0
    return np.column_stack([5.0 + 3.0 * np.cos(w * t_s), 5.0 + 3.0 * np.sin(w * t_s)])


def snapshot_fixes(anchors_m: np.ndarray, ranges_m: np.ndarray, *, tag_height_m: float,
                   sigma_m: float) -> np.ndarray:
    """Naive baseline: at each range, trilaterate the latest range to every anchor. (n, 2), NaN
    until every anchor was ranged once."""
    unique, which = np.unique(anchors_m, axis=0, return_inverse=True)
    which = which.reshape(-1)
    latest = np.full((len(ranges_m), len(unique)), np.nan)
    row = np.full(len(unique), np.nan)
    for i, (k, d) in enumerate(zip(which, ranges_m)):
        row[k] = d
        latest[i] = row
    sol = solve_ranges(unique, latest, tag_height_m=tag_height_m, dimension="2d",
                       range_sigma_m=sigma_m)
    return np.where(sol.ok[:, None], sol.position_m[:, :2], np.nan)


# --------------------------------------------------------------------------- CV filter on fixes


def test_straight_walk_filtered_rmse_well_below_raw():
    t = np.arange(0.0, 60.0, 0.2)
    truth = straight_walk(t)
    z, R = noisy_fixes(truth, 0.3, seed=1)
    out = track_one(PositionTracker(TrackerSettings(accel_sigma_mps2=0.3)), t, z, R)
    skip = 10  # the first two seconds, while the velocity is learned
    raw, filt = rmse(z[skip:], truth[skip:]), rmse(out.position_m[skip:], truth[skip:])
    assert filt < 0.7 * raw, (filt, raw)
    assert out.accepted.all()
    np.testing.assert_allclose(out.velocity_mps[-50:].mean(axis=0), [1.0, 0.5], atol=0.1)


def test_irregular_sampling_same_quality_as_regular():
    rng = np.random.default_rng(2)
    t_reg = np.arange(0.0, 60.0, 0.2)
    t_irr = np.cumsum(rng.uniform(0.02, 0.38, t_reg.size))  # same mean rate, jittered
    results = []
    for t in (t_reg, t_irr):
        truth = straight_walk(t)
        errs = []
        for seed in range(5):
            z, R = noisy_fixes(truth, 0.3, seed=seed)
            out = track_one(PositionTracker(TrackerSettings(accel_sigma_mps2=0.3)), t, z, R)
            errs.append(rmse(out.position_m[10:], truth[10:]) / rmse(z[10:], truth[10:]))
        results.append(np.mean(errs))
    regular, irregular = results
    assert irregular < 0.7 and abs(irregular - regular) < 0.1 * regular, results


def test_larger_dt_grows_P_and_the_prediction_uses_the_real_dt():
    t = np.arange(0.0, 20.0, 0.2)
    truth = straight_walk(t)
    z, R = noisy_fixes(truth, 0.05, seed=3)
    traces, d2 = [], []
    for dt in (0.2, 2.0):
        tracker = PositionTracker(TrackerSettings(accel_sigma_mps2=0.3))
        track_one(tracker, t, z, R)
        t_next = t[-1] + dt
        # The true position dt later (dt * 1.1 m/s further): consistent only if F uses dt.
        out = track_one(tracker, [t_next], straight_walk(np.array([t_next])), R[:1])
        assert out.accepted[0]
        traces.append(np.trace(out.covariance_m2[0]))
        d2.append(out.mahalanobis[0])
        assert tracker.state("tag")[2] == pytest.approx(t_next)
    assert traces[1] > 1.5 * traces[0], traces
    assert max(d2) < GATE_2DOF, d2


def test_state_and_forget():
    tracker = PositionTracker()
    assert tracker.state("tag") is None
    track_one(tracker, [1.0], np.array([[1.0, 2.0]]), np.eye(2)[None] * 0.1)
    x, P, t = tracker.state("tag")
    np.testing.assert_allclose(x, [1.0, 2.0, 0.0, 0.0])
    assert P.shape == (4, 4) and P[2, 2] == pytest.approx(1.5**2) and t == 1.0
    tracker.forget("tag")
    assert tracker.state("tag") is None and tracker.track_ids == []


def test_out_of_order_input_is_rejected_without_rewinding():
    tracker = PositionTracker()
    t = np.arange(0.0, 3.0, 0.2)
    z, R = noisy_fixes(straight_walk(t), 0.1, seed=4)
    track_one(tracker, t, z, R)
    before = tracker.state("tag")
    out = track_one(tracker, [1.0], np.array([[50.0, 50.0]]), R[:1])
    after = tracker.state("tag")
    assert not out.accepted[0] and np.isnan(out.mahalanobis[0])
    np.testing.assert_array_equal(before[0], after[0])
    assert after[2] == before[2]
    np.testing.assert_allclose(out.position_m[0], before[0][:2])


def test_a_gap_longer_than_max_gap_restarts_the_track():
    tracker = PositionTracker(TrackerSettings(max_gap_s=5.0))
    t = np.arange(0.0, 5.0, 0.2)
    z, R = noisy_fixes(straight_walk(t), 0.1, seed=5)
    track_one(tracker, t, z, R)
    far = np.array([[40.0, -20.0]])
    out = track_one(tracker, [t[-1] + 6.0], far, R[:1])
    assert out.accepted[0] and np.isnan(out.mahalanobis[0])
    np.testing.assert_allclose(out.position_m[0], far[0])
    np.testing.assert_allclose(out.velocity_mps[0], 0.0)


@pytest.mark.parametrize("bad", [
    dict(z_m=np.zeros((2, 3))),
    dict(R_m2=np.zeros((2, 2, 2))),
    dict(t_s=[0.0, np.nan]),
])
def test_bad_input_raises(bad):
    args = dict(track_ids=["a", "b"], t_s=[0.0, 1.0], z_m=np.zeros((2, 2)),
                R_m2=np.broadcast_to(np.eye(2), (2, 2, 2)))
    args.update(bad)
    with pytest.raises(ValueError, match="Expected"):
        PositionTracker().update(**args)


def test_bad_settings_raise():
    with pytest.raises(ValueError, match="gate_probability"):
        TrackerSettings(gate_probability=1.0)


# --------------------------------------------------------------------------- gating


def converged_tracker(seed=6):
    tracker = PositionTracker(TrackerSettings(accel_sigma_mps2=0.3))
    t = np.arange(0.0, 10.0, 0.2)
    truth = straight_walk(t)
    z, R = noisy_fixes(truth, 0.3, seed=seed)
    track_one(tracker, t, z, R)
    return tracker, t[-1], R[0]


def test_single_outlier_after_convergence_is_rejected_and_the_track_stays_put():
    tracker, t_last, R = converged_tracker()
    t_next = t_last + 0.2
    expected = straight_walk(np.array([t_next]))[0]
    outlier = expected + [5.0, 0.0]
    out = track_one(tracker, [t_next], outlier[None], R[None])
    assert not out.accepted[0]
    assert out.mahalanobis[0] > GATE_2DOF
    assert np.linalg.norm(out.position_m[0] - expected) < 0.4  # the prediction, not the outlier
    # and the next good fix is accepted
    t2 = t_next + 0.2
    ok = track_one(tracker, [t2], straight_walk(np.array([t2])), R[None])
    assert ok.accepted[0]


def test_gate_is_open_before_convergence():
    tracker = PositionTracker(TrackerSettings(converged_updates=5))
    R = np.eye(2)[None] * 0.09
    out = track_one(tracker, [0.0, 0.2, 0.4], np.array([[0.0, 0.0], [0.0, 0.0], [5.0, 0.0]]),
                    np.repeat(R, 3, axis=0))
    assert out.accepted.all()
    assert out.mahalanobis[2] > GATE_2DOF  # would have been gated out after convergence
    assert out.position_m[2, 0] > 1.0


def test_persistent_jump_is_followed_after_a_few_updates():
    tracker, t_last, R = converged_tracker()
    t = t_last + 0.2 * np.arange(1, 16)
    jumped = straight_walk(t) + [8.0, -6.0]  # teleport, then the same walk
    z, Rs = noisy_fixes(jumped, 0.3, seed=7)
    out = track_one(tracker, t, z, Rs)
    runs = tracker.settings.restart_rejections
    assert not out.accepted[: runs - 1].any()  # gated as outliers at first ...
    assert out.accepted[runs - 1:].all()  # ... then the run restarts the track
    assert np.linalg.norm(out.position_m[-1] - jumped[-1]) < 0.5


# --------------------------------------------------------------------------- batching


def test_batch_of_tracks_equals_one_input_at_a_time():
    rng = np.random.default_rng(8)
    ids, ts, zs = [], [], []
    for k, name in enumerate(["a", "b", "c"]):
        t = np.sort(rng.uniform(0.0, 6.0, 25)) + 0.01 * k
        truth = straight_walk(t, start_m=(k * 3.0, 0.0))
        z = truth + rng.normal(0, 0.3, truth.shape)
        z[15] += [6.0, 0.0]  # an outlier, so the gate paths are compared too
        ids += [name] * t.size
        ts.append(t)
        zs.append(z)
    ids = np.array(ids)
    t = np.concatenate(ts)
    z = np.concatenate(zs)
    R = np.broadcast_to(np.eye(2) * 0.09, (t.size, 2, 2))
    fields = ("position_m", "covariance_m2", "velocity_mps", "accepted", "mahalanobis")

    one = PositionTracker()
    expected = {name: [None] * t.size for name in fields}
    for i in np.argsort(t, kind="stable"):
        u = one.update([ids[i]], t[i:i + 1], z[i:i + 1], R[i:i + 1])
        for name in fields:
            expected[name][i] = getattr(u, name)[0]

    batched = PositionTracker()
    # Four calls in time, each with the inputs scrambled across and within tracks.
    chunks = [rng.permutation(c) for c in np.array_split(np.argsort(t), 4)]
    got = {name: [None] * t.size for name in fields}
    for c in chunks:
        u = batched.update(list(ids[c]), t[c], z[c], R[c])
        for name in fields:
            for row, i in enumerate(c):
                got[name][i] = getattr(u, name)[row]
    assert len(set(ids[chunks[0]])) < len(chunks[0])  # several inputs for one track in a call
    for name in fields:
        np.testing.assert_allclose(np.array(got[name]), np.array(expected[name]), rtol=1e-12,
                                   atol=1e-12, err_msg=name, equal_nan=True)
    assert not np.array(expected["accepted"]).all()


def test_two_inputs_for_one_track_in_one_call_are_applied_in_time_order():
    R = np.broadcast_to(np.eye(2) * 0.01, (3, 2, 2))
    z = np.array([[0.0, 0.0], [0.2, 0.0], [0.1, 0.0]])
    t = np.array([0.0, 0.4, 0.2])  # given out of time order within the call
    batch = PositionTracker().update(["a", "a", "a"], t, z, R)
    seq = PositionTracker()
    ref = [seq.update(["a"], t[i:i + 1], z[i:i + 1], R[i:i + 1]) for i in (0, 2, 1)]
    np.testing.assert_allclose(batch.position_m[[0, 2, 1]], [r.position_m[0] for r in ref])
    assert batch.accepted.all()


# --------------------------------------------------------------------------- range-only EKF


def test_range_only_ekf_on_a_simulated_walk_beats_snapshot_trilateration():
    t, anchors, ranges, truth = round_robin_ranges(circle_walk, sigma_m=0.1, seed=9)
    tracker = PositionTracker(TrackerSettings(accel_sigma_mps2=0.2))
    out = tracker.update_range(["tag"] * t.size, t, anchors, ranges, 0.1, tag_height_m=1.0)
    # Not initialised until three distinct anchors were ranged.
    assert not out.accepted[:2].any() and np.isnan(out.position_m[:2]).all()
    assert out.accepted[2] and np.isfinite(out.position_m[2:]).all()
    snap = snapshot_fixes(anchors, ranges, tag_height_m=1.0, sigma_m=0.1)
    rows = slice(20, None)
    ekf_rmse, snap_rmse = rmse(out.position_m[rows], truth[rows]), rmse(snap[rows], truth[rows])
    assert ekf_rmse < 0.75 * snap_rmse, (ekf_rmse, snap_rmse)  # measured 0.093 vs 0.141
    assert ekf_rmse < 0.12
    assert out.accepted[2:].mean() > 0.98


def test_range_only_ekf_learns_a_common_range_offset():
    t, anchors, ranges, truth = round_robin_ranges(circle_walk, sigma_m=0.1, bias_m=0.25, seed=10)
    errors = {}
    for sigma_b in (0.0, 0.3):
        tracker = PositionTracker(TrackerSettings(accel_sigma_mps2=0.5, range_bias_sigma_m=sigma_b))
        out = tracker.update_range(["tag"] * t.size, t, anchors, ranges, 0.1, tag_height_m=1.0)
        errors[sigma_b] = rmse(out.position_m[100:], truth[100:])
    b, var = tracker.range_bias("tag")
    assert b == pytest.approx(0.25, abs=0.05) and var < 0.05**2
    assert errors[0.3] < 0.6 * errors[0.0], errors
    assert errors[0.3] < 0.15


def test_range_only_wrong_start_is_recovered():
    # The tag sits 6 m away for 3 s, then is at the circle: the converged track must be
    # gated, then restarted from a new batch of ranges.
    def path(t_s):
        p = circle_walk(t_s)
        p[t_s < 3.0] = [1.5, 1.5]
        return p

    t, anchors, ranges, truth = round_robin_ranges(path, sigma_m=0.1, seed=11)
    tracker = PositionTracker(TrackerSettings(accel_sigma_mps2=0.5))
    out = tracker.update_range(["tag"] * t.size, t, anchors, ranges, 0.1, tag_height_m=1.0)
    after = t >= 3.0
    assert not out.accepted[after][:3].all()  # the jump was gated at first
    assert np.linalg.norm(out.position_m[after][20:] - truth[after][20:], axis=1).max() < 0.5


def test_range_batch_of_tracks_equals_one_input_at_a_time():
    streams = [round_robin_ranges(circle_walk, duration_s=8.0, seed=s) for s in (12, 13)]
    ids = np.array(["a"] * streams[0][0].size + ["b"] * streams[1][0].size)
    t = np.concatenate([s[0] + 0.003 * k for k, s in enumerate(streams)])
    anchors = np.concatenate([s[1] for s in streams])
    ranges = np.concatenate([s[2] for s in streams])
    ranges[40] += 3.0  # an NLOS-like outlier
    order = np.argsort(t, kind="stable")
    ids, t, anchors, ranges = ids[order], t[order], anchors[order], ranges[order]

    one = PositionTracker()
    ref = [one.update_range([ids[i]], t[i:i + 1], anchors[i:i + 1], ranges[i:i + 1], 0.1)
           for i in range(t.size)]
    batched = PositionTracker()
    parts = [batched.update_range(list(ids[c]), t[c], anchors[c], ranges[c], 0.1)
             for c in np.array_split(np.arange(t.size), 5)]
    for name in ("position_m", "covariance_m2", "velocity_mps", "accepted", "mahalanobis"):
        got = np.concatenate([getattr(p, name) for p in parts])
        want = np.concatenate([getattr(r, name) for r in ref])
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12, equal_nan=True,
                                   err_msg=name)
    assert not np.concatenate([r.accepted for r in ref])[10:].all()  # the outlier was gated


def test_librsf_labyrinth_range_only_ekf():
    """Real robot run (libRSF "Labyrinth", T. Pfeifer, TU Chemnitz, CC BY-SA 4.0).

    Measured (233 ranges, 30 s, 4 anchors, sigma 0.1 m from the file; accel 0.5 m/s^2,
    other settings default): EKF RMSE 0.149 m over the 231 initialised rows; naive
    snapshot trilateration of the latest range to each anchor 0.211 m; the EKF without
    the range-offset state (range_bias_sigma_m=0) 0.223 m; the learned offset ~0.09 m
    (the ranges are ~0.12 m long against the ground truth on every anchor).
    """
    src = datasets_dir() / "uwb-librsf-indoor"
    if not src.is_dir():
        pytest.skip(f"real data set not found: {src} (set LOCUS_DATASETS_DIR)")
    from app.datasets.librsf import load

    d = load(src)
    order = np.argsort(d["t_s"], kind="stable")
    t = d["t_s"][order]
    ranges = d["distance_m"][order]
    sigma = np.sqrt(d["variance_m2"][order])
    anchors = np.column_stack([d["anchor_xy_m"][order], np.zeros(t.size)])  # 2D: z = 0
    inside = (t >= d["gt_t_s"][0]) & (t <= d["gt_t_s"][-1])
    truth = np.column_stack([np.interp(t, d["gt_t_s"], d["gt_xy_m"][:, k]) for k in (0, 1)])

    tracker = PositionTracker(TrackerSettings(accel_sigma_mps2=0.5))
    out = tracker.update_range(["robot"] * t.size, t, anchors, ranges, sigma, tag_height_m=0.0)
    snap = snapshot_fixes(anchors, ranges, tag_height_m=0.0, sigma_m=0.1)
    rows = inside & np.isfinite(out.position_m[:, 0]) & np.isfinite(snap[:, 0])
    assert rows.sum() > 200
    ekf_rmse, snap_rmse = rmse(out.position_m[rows], truth[rows]), rmse(snap[rows], truth[rows])
    assert ekf_rmse < 0.2, ekf_rmse
    assert ekf_rmse < 0.8 * snap_rmse, (ekf_rmse, snap_rmse)


def test_tracking_module_stays_pure():
    code = (
        "import sys, app.estimation.tracking\n"
        "bad = [m for m in ('fastapi', 'pydantic', 'sqlalchemy', 'starlette', 'logging.config')"
        " if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, check=True)


def test_a_mixed_stream_equals_its_inputs_one_at_a_time_in_time_order():
    """Fixes and single ranges of several tracks in one call are applied per track in time
    order, whatever their kind: a fix at t=1 before a range at t=2 is not out of order."""
    anchors = np.array([[0.0, 0.0, 2.0], [10.0, 0.0, 2.0], [10.0, 8.0, 2.0], [0.0, 8.0, 2.0]])
    rng = np.random.default_rng(3)
    ids, t, is_range, z, anchor, d = [], [], [], [], [], []
    for k in range(60):
        track = f"t{k % 3}"
        time_s = 1.0 + 0.1 * k
        truth = np.array([2.0 + 0.05 * k, 3.0 + 0.02 * k])
        ranged = k % 4 == 3
        a = anchors[k % 4]
        ids.append(track)
        t.append(time_s)
        is_range.append(ranged)
        z.append(truth + rng.normal(0, 0.05, 2))
        anchor.append(a)
        d.append(float(np.linalg.norm(np.r_[truth, 1.0] - a)))
    R = np.broadcast_to(0.01 * np.eye(2), (60, 2, 2))
    mixed = PositionTracker().update_mixed(ids, t, is_range, z_m=np.array(z), R_m2=R, anchor_positions_m=np.array(anchor),
                                           ranges_m=np.array(d), range_sigma_m=0.05, tag_height_m=1.0)
    single = PositionTracker()
    for i in range(60):
        if is_range[i]:
            out = single.update_range([ids[i]], [t[i]], anchor[i][None], [d[i]], 0.05, tag_height_m=1.0)
        else:
            out = single.update([ids[i]], [t[i]], z[i][None], R[i][None])
        np.testing.assert_allclose(mixed.position_m[i], out.position_m[0], rtol=0, atol=1e-12)
        assert mixed.accepted[i] == out.accepted[0]
    assert mixed.accepted.all()  # nothing was taken as out of order
