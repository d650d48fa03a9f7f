"""Every method runs through the eval pipeline (the server's engine) and is about as good as
it should be on a simulated site it suits."""

from __future__ import annotations

import numpy as np
import pytest

from app.evaluation.runner import build_site, evaluate
from app.estimation.methods import METHODS
from app.simulation import scenarios


@pytest.fixture(scope="module")
def flat():
    doc = scenarios.five_room_flat()
    train = scenarios.survey_lines(doc, density_per_m2=10.0, rng=np.random.default_rng(1))
    test = scenarios.test_lines(doc, rng=np.random.default_rng(2), n_points=80)
    return doc, train, test


# Upper bounds on the mean error (m) in the flat: generous, but each would catch a method
# that stopped working (a broken solver lands metres off).
BOUNDS_M = {"auto": 0.2, "fused": 0.2, "selection": 1.0, "uwb": 0.5, "filtered_lss": 0.6, "lss": 0.6,
            "llse": 1.0, "wce": 3.0, "faul": 0.2, "knn_distance": 0.3, "fpe": 0.4, "wifi": 2.5,
            "wifi_dnn": 2.5, "wifi_rp_knn": 2.5, "wifi_gauss": 2.5}


@pytest.mark.parametrize("method", sorted(METHODS))
def test_method_runs_and_lands_near_the_truth(flat, method):
    doc, train, test = flat
    summary = evaluate(doc, train, test, method=method).summary
    assert summary["n"] > 0 and summary["n_fixed"] >= 0.9 * summary["n"], summary
    assert summary["mde_m"] < BOUNDS_M[method], summary
    assert summary["floor_hit_rate"] == 1.0


def test_faul_beats_screened_uwb_where_primaries_see_through_walls(flat):
    doc, train, _ = flat
    test = scenarios.test_lines(doc, rng=np.random.default_rng(3), n_points=80, plos=1, wifi=False)
    faul = evaluate(doc, train, test, method="faul").summary
    uwb = evaluate(doc, train, test, method="uwb").summary
    assert faul["mde_m"] < 0.7 * uwb["mde_m"]
    assert faul["zone_hit_rate"] > 0.9


def test_tracking_helps_a_static_tag():
    doc = scenarios.los_hall()
    rng = np.random.default_rng(4)
    test = scenarios.test_lines(doc, rng=rng, n_per_rp=15, wifi=False)
    tracked = evaluate(doc, [], test, method="auto").summary
    raw = evaluate(doc, [], test, method="fused").summary
    assert tracked["rmse_m"] < raw["rmse_m"]


@pytest.fixture(scope="module")
def lobby():
    """Seed 001's NLOS lobby as the paper ran it: surveyed windows of 10 ranges at each
    reference point, test fixes carrying their windows."""
    doc = scenarios.nlos_lobby()
    channel = scenarios.CHANNELS["nlos_lobby"]
    rng = np.random.default_rng(5)
    train = scenarios.survey_lines(doc, density_per_m2=0.5, rng=rng, channel=channel, windows_per_rp=3,
                                   samples_per_range=10)
    test = scenarios.test_lines(doc, rng=rng, n_per_rp=4, channel=channel, samples_per_range=10, wifi=False)
    return doc, train, test


def _with(classifier: str, **settings):
    from app.config import Settings

    return Settings(database_url="sqlite://", nlos_classifier=classifier, **settings)


def test_window_svm_filtered_lss_beats_lss_in_the_lobby(lobby):
    doc, train, test = lobby
    lss = evaluate(doc, train, test, method="lss").summary
    result = evaluate(doc, train, test, method="filtered_lss", settings=_with("window_svm"))
    svm = result.summary
    assert svm["mde_m"] < 0.7 * lss["mde_m"], (svm["mde_m"], lss["mde_m"])
    fixes = [f for f in result.fixes if f is not None]
    assert sum(bool(f.nlos_anchors) for f in fixes) > 0.5 * len(fixes)


def test_window_svm_needs_windows_and_falls_back_to_the_rule_without_them(lobby):
    doc, train, test = lobby
    stripped = [{**line, "ranges": [{k: v for k, v in r.items() if k != "samples_m"} for r in line["ranges"]]}
                if line.get("kind") == "uwb" else line for line in test]
    rule = evaluate(doc, train, stripped, method="filtered_lss", settings=_with("rule")).summary
    svm = evaluate(doc, train, stripped, method="filtered_lss", settings=_with("window_svm")).summary
    assert svm["mde_m"] == pytest.approx(rule["mde_m"])
    # And the full lines decide differently from the rule: the SVM is in use.
    with_windows = evaluate(doc, train, test, method="filtered_lss", settings=_with("window_svm")).summary
    assert with_windows["mde_m"] != pytest.approx(rule["mde_m"])


def test_survey_windows_are_labelled_by_their_excess_over_the_true_distance(lobby):
    from app.estimation.los_classifiers import NLOS_LABEL_EXCESS_M, SVM_WINDOW, survey_windows

    doc, train, _ = lobby
    _doc, model = build_site(doc, train, settings=_with("window_svm"), method="filtered_lss")
    prints = [line for line in train if line["kind"] == "uwb_fingerprint" and "ranges" in line]
    row = prints[0]
    reading = row["ranges"][0]
    floor_id, col = model.anchor_floor[reading["anchor_id"]]
    true_m = float(np.linalg.norm(model.floors[floor_id].anchor_positions_m[col] - [row["x_m"], row["y_m"], 1.0]))
    windows, labels, links = survey_windows([np.array(reading["samples_m"])], np.array([true_m]))
    assert windows.shape == (len(reading["samples_m"]) // SVM_WINDOW, SVM_WINDOW) and (links == 0).all()
    assert labels[0] == (np.mean(reading["samples_m"][:SVM_WINDOW]) - true_m > NLOS_LABEL_EXCESS_M)
    info = model.trained.info["window_svm"]
    assert model.trained.window_svm is not None and 0.1 < info["nlos_share"] < 0.9
    n_links = sum(len(r["samples_m"]) // SVM_WINDOW for line in prints for r in line["ranges"])
    assert info["windows"] == n_links


def test_selection_tau_is_chosen_on_the_survey_unless_set(lobby):
    from app.config import Settings

    doc, train, _ = lobby
    _doc, model = build_site(doc, train, settings=_with("window_svm"), method="selection")
    tau = model.trained.selection_tau
    assert tau["source"] == "survey" and tau["pairs"] >= 100
    errors = [e for _, e in tau["curve"]]
    # The chosen tau is the curve's minimum: no worse than always-WiFi (tau = -inf, the
    # first point) or trusting WiFi least (the largest tau).
    assert tau["mean_error_m"] == min(errors) <= min(errors[0], errors[-1])
    _doc, fixed = build_site(doc, train, settings=Settings(database_url="sqlite://", selection_tau=0.8),
                             method="selection")
    assert fixed.trained.selection_tau == {"tau": 0.8, "source": "setting"}


def _as_single_ranges(line: dict, *, dt_s: float) -> list[dict]:
    """One window-carrying report as the k single-range rounds a plain gateway would send."""
    k = len(line["ranges"][0]["samples_m"])
    return [{**line, "timestamp": line["timestamp"] + j * dt_s,
             "ranges": [{"anchor_id": r["anchor_id"], "distance_m": r["samples_m"][j],
                         "rx_power_dbm": r["rx_power_dbm"], "fp_power_dbm": r["fp_power_dbm"]}
                        for r in line["ranges"] if len(r["samples_m"]) == k]}
            for j in range(k)]


def test_window_svm_assembles_windows_from_a_tags_successive_ranges(lobby):
    doc, train, test = lobby
    # Heights known (the simulated tags stand at the default): with a height prior a fix's
    # 2D/3D choice and MAP weight depend on the floor's ranging sigma, which the rounds'
    # history estimates and one whole report does not (issue 10 (4)).
    known = {"default_tag_height_sigma_m": 0.0}
    settings = _with("window_svm", **known)
    lines = [line for line in test if line["kind"] == "uwb"
             and len({len(r["samples_m"]) for r in line["ranges"]}) == 1][:12]
    whole = evaluate(doc, train, lines, method="filtered_lss", settings=settings).fixes
    rule = evaluate(doc, train, lines, method="filtered_lss", settings=_with("rule", **known)).fixes
    assert any(w.nlos_anchors != r.nlos_anchors for w, r in zip(whole, rule))  # the SVM decides
    for line, expected in zip(lines, whole):
        fast = evaluate(doc, train, _as_single_ranges(line, dt_s=0.05), method="filtered_lss",
                        settings=settings).fixes[-1]
        assert fast.nlos_anchors == expected.nlos_anchors
        assert (fast.x_m, fast.y_m) == pytest.approx((expected.x_m, expected.y_m), abs=1e-6)
        # Rounds spread over 4.5 s are too old to be one window: the rule judges them.
        slow = evaluate(doc, train, _as_single_ranges(line, dt_s=0.5), method="filtered_lss",
                        settings=settings).fixes[-1]
        last = _as_single_ranges(line, dt_s=0.5)[-1]
        alone = evaluate(doc, train, [last], method="filtered_lss", settings=_with("rule", **known)).fixes[-1]
        assert (slow.x_m, slow.y_m) == pytest.approx((alone.x_m, alone.y_m), abs=1e-9)
