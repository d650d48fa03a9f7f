"""The engine behind the server and `locus eval`: the method ladder, NLOS flags, zones, floors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.locating.engine import Engine, EngineSettings
from app.locating.reports import RangeReading, UwbReport, WifiScanReport
from app.locating.site_model import SiteModel
from app.locating.training import train_site
from tests.factories import ranges_for, rss_for, square_room_deployment


def engine_for(doc: dict, *, method: str = "auto", fingerprints: bool = True, **settings_) -> Engine:
    prints = []
    if fingerprints:
        for x in range(1, 10):
            for y in range(1, 10):
                prints.append({"floor": "f0", "x_m": float(x), "y_m": float(y), "rss": rss_for(doc, x, y)})
    settings = EngineSettings(method=method, **settings_)
    model = site_of(doc)
    model.trained = train_site(model, prints, [], settings=settings, methods={method})
    return Engine(lambda site_id: model, settings)


def site_of(doc: dict) -> SiteModel:
    return SiteModel.from_deployment(doc)


def uwb(doc, tag, x, y, t, **kw) -> UwbReport:
    readings = tuple(RangeReading(r["anchor_id"], r["distance_m"], r.get("rx_power_dbm"), r.get("fp_power_dbm"))
                     for r in ranges_for(doc, x, y, **kw))
    return UwbReport(doc["site"]["id"], tag, t, readings)


def wifi(doc, tag, x, y, t) -> WifiScanReport:
    return WifiScanReport(doc["site"]["id"], tag, t, rss_for(doc, x, y))


@pytest.fixture
def doc():
    return square_room_deployment("eng")


def test_wifi_is_the_fallback_only_when_uwb_has_not_fixed_lately(doc):
    engine = engine_for(doc)
    result = engine.locate([uwb(doc, "t", 3, 3, 10.0), wifi(doc, "t", 3, 3, 10.5),
                            wifi(doc, "t", 6, 6, 13.0)])
    assert [f.method for f in result.fixes] == ["uwb", "wifi"]
    assert result.reasons == [None, "uwb_preferred", None]
    assert math.hypot(result.fixes[1].x_m - 6, result.fixes[1].y_m - 6) < 1.0


def test_too_few_ranges_gives_no_fix_and_a_reason(doc):
    engine = engine_for(doc)
    report = uwb(doc, "t", 3, 3, 1.0, anchors={"A1", "A2"})
    result = engine.locate([report])
    assert result.fixes == [] and result.reasons == ["too_few_ranges"]


def test_power_difference_marks_nlos_and_los_only_solution_is_used(doc):
    engine = engine_for(doc)
    ranges = ranges_for(doc, 4.0, 6.0, bias_m={"A3": 0.8})
    readings = tuple(
        RangeReading(r["anchor_id"], r["distance_m"], -80.0, -92.0 if r["anchor_id"] == "A3" else -81.0) for r in ranges
    )
    result = engine.locate([UwbReport("eng", "t", 1.0, readings)])
    fix = result.fixes[0]
    assert fix.nlos_anchors == ["A3"] and sorted(fix.anchors_used) == ["A1", "A2", "A4"]
    assert fix.method == "uwb"
    assert math.hypot(fix.x_m - 4.0, fix.y_m - 6.0) < 1e-3  # the biased range did not pull it


def test_lss_uses_every_range_and_is_pulled_by_the_bias(doc):
    biased = uwb(doc, "t", 4.0, 6.0, 1.0, bias_m={"A3": 0.8})
    fix = engine_for(doc, method="lss").locate([biased]).fixes[0]
    assert fix.method == "lss" and len(fix.anchors_used) == 4
    assert math.hypot(fix.x_m - 4.0, fix.y_m - 6.0) > 0.1


def test_zone_events_follow_the_tag(doc):
    engine = engine_for(doc, zone_dwell_s=0.0)
    result = engine.locate([uwb(doc, "t", 2, 5, 1.0), uwb(doc, "t", 3, 5, 2.0), uwb(doc, "t", 8, 5, 3.0)])
    assert [(e.event, e.zone_id) for e in result.events] == [("enter", "west"), ("exit", "west"), ("enter", "east")]
    assert result.events[0].zone_name == "West half"
    # Each fix says where it lies; occupancy follows the events.
    assert [(f.zone_id, f.occupied_zone_id) for f in result.fixes] == [("west", "west"), ("west", "west"),
                                                                        ("east", "east")]


def walk_through_the_doorway(doc, *, seed: int = 4):
    """A tag walking west -> east -> west through the doorway between the two halves at 1 m/s,
    10 fixes a second with 8 cm of position noise, pausing 3 s on the line itself (x = 5):
    two real zone changes, and dozens of flicks across the line."""
    rng = np.random.default_rng(seed)
    path = [(2.0 + 0.1 * k, 5.0) for k in range(30)]  # to the doorway
    path += [(5.0, 5.0)] * 30  # standing in it
    path += [(5.0 + 0.1 * k, 5.0) for k in range(1, 31)]  # into the east half
    path += [(8.0 - 0.1 * k, 5.0) for k in range(1, 51)]  # back west
    reports = []
    for k, (x, y) in enumerate(path):
        dx, dy = rng.normal(0.0, 0.08, 2)
        reports.append(uwb(doc, "walker", x + dx, y + dy, 100.0 + 0.1 * k))
    return reports


def test_zone_events_have_hysteresis_and_a_minimum_dwell(doc):
    """Exactly one exit and one enter per real change, whatever the doorway does."""
    reports = walk_through_the_doorway(doc)
    events = engine_for(doc, method="uwb", fingerprints=False).locate(reports).events
    assert [(e.event, e.zone_id) for e in events] == [
        ("enter", "west"), ("exit", "west"), ("enter", "east"), ("exit", "east"), ("enter", "west")]
    # The change is dated when it began, not when it was confirmed.
    crossing = next(e for e in events if e.event == "enter" and e.zone_id == "east")
    assert 102.9 <= crossing.timestamp <= 106.5
    # Without them the same walk chatters: the test would catch a regression.
    raw = engine_for(doc, method="uwb", fingerprints=False, zone_margin_m=0.0, zone_dwell_s=0.0).locate(reports)
    assert len(raw.events) > 15


def test_a_short_excursion_makes_no_events(doc):
    engine = engine_for(doc, method="uwb", fingerprints=False, zone_dwell_s=1.0, zone_margin_m=0.0)
    reports = [uwb(doc, "t", 2, 5, t) for t in (1.0, 1.5, 2.0, 2.5)]
    reports += [uwb(doc, "t", 8, 5, t) for t in (3.0, 3.4)]  # 0.4 s in the east half
    reports += [uwb(doc, "t", 2, 5, t) for t in (3.8, 4.5, 5.5)]
    events = engine.locate(reports).events
    assert [(e.event, e.zone_id) for e in events] == [("enter", "west")]


def test_a_site_may_set_its_own_margin_and_dwell(doc):
    model = site_of(doc)
    model.zone_dwell_s, model.zone_margin_m = 0.0, 0.0
    model.trained = train_site(model, [], [], settings=EngineSettings(method="uwb"), methods={"uwb"})
    engine = Engine(lambda site_id: model, EngineSettings(method="uwb", zone_dwell_s=5.0))
    result = engine.locate([uwb(doc, "t", 2, 5, 1.0), uwb(doc, "t", 8, 5, 1.1)])
    assert [(e.event, e.zone_id) for e in result.events] == [("enter", "west"), ("exit", "west"), ("enter", "east")]


def test_reports_are_solved_on_the_floor_of_their_anchors():
    doc = square_room_deployment("two-floors")
    upper = [{**a, "id": a["id"] + "u", "index": a["index"] + 10, "floor": "f1"} for a in doc["anchors"]]
    doc["floors"].append({**doc["floors"][0], "id": "f1", "level": 1})
    doc["anchors"] += upper
    engine = engine_for(doc, fingerprints=False)
    report = UwbReport("two-floors", "t", 1.0, tuple(
        RangeReading(r["anchor_id"], r["distance_m"]) for r in ranges_for(doc, 6.0, 3.0) if r["anchor_id"].endswith("u")))
    fix = engine.locate([report]).fixes[0]
    assert fix.floor == "f1" and all(a.endswith("u") for a in fix.anchors_used)


def test_unknown_method_is_refused():
    with pytest.raises(ValueError, match="method"):
        EngineSettings(method="telepathy")


def test_a_retrained_nlos_model_is_loaded_from_its_file(tmp_path, doc):
    import json

    from app.config import Settings
    from app.estimation.los_classifiers import load_shipped_parameters

    shipped = load_shipped_parameters()
    changed = json.loads(json.dumps(shipped))
    changed["classifier"]["intercept"] = 50.0  # a model that calls every range NLOS
    path = tmp_path / "site_nlos.json"
    path.write_text(json.dumps(changed))
    settings = EngineSettings.from_settings(Settings(database_url="sqlite://", nlos_classifier="diagnostics",
                                                     nlos_model_path=str(path)), method="uwb")
    model = site_of(doc)
    readings = tuple(RangeReading(r["anchor_id"], r["distance_m"], -80.0, -81.0) for r in ranges_for(doc, 4.0, 6.0))
    fix = Engine(lambda s: model, settings).locate([UwbReport("eng", "t", 1.0, readings)]).fixes[0]
    assert sorted(fix.nlos_anchors) == ["A1", "A2", "A3", "A4"] and fix.method == "uwb_nlos"
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="lacks"):
        EngineSettings.from_settings(Settings(database_url="sqlite://", nlos_model_path=str(tmp_path / "bad.json")))


def test_a_tracked_fix_never_claims_more_than_the_fix_it_was_given(doc):
    """A static tag with a repeating range bias: the filter averages the fixes, but the bias
    does not average out, so ``accuracy_m`` must not shrink below a single fix's."""
    reports = [uwb(doc, "t", 4.0, 6.0, 10.0 + 0.1 * i, bias_m={"A3": 0.3}) for i in range(40)]
    tracked = engine_for(doc, method="auto", fingerprints=False).locate(reports).fixes
    single = engine_for(doc, method="fused", fingerprints=False).locate(reports).fixes
    assert len(tracked) == len(single) == 40
    assert all(t.quality.get("tracked") for t in tracked[5:])
    assert tracked[-1].accuracy_m >= single[-1].accuracy_m > 0


def test_each_site_is_located_with_its_own_nlos_classifier():
    docs = [square_room_deployment(name) for name in ("plain", "svm")]
    models = {d["site"]["id"]: site_of(d) for d in docs}
    models["svm"].nlos_classifier = "window_svm"
    engine = Engine(models.get, EngineSettings(method="filtered_lss"))
    result = engine.locate([uwb(docs[0], "a", 3, 3, 1.0), uwb(docs[1], "b", 3, 3, 1.0)])
    assert [f.site_id for f in result.fixes] == ["plain", "svm"]
    assert set(engine._engines) == {("filtered_lss", "rule"), ("filtered_lss", "window_svm")}


def test_tau_counts_each_scans_rp_accuracy_without_the_scan():
    from app.estimation.wifi_models import leave_one_out_rp_accuracy as _leave_one_out_accuracy

    predicted = np.array(["a", "a", "a", "b"], dtype=object)
    accuracy = _leave_one_out_accuracy(predicted, np.array([True, True, False, True]))
    np.testing.assert_array_equal(accuracy[:3], [0.5, 0.5, 1.0])
    assert np.isnan(accuracy[3])  # no other scan was predicted as "b"


@pytest.mark.parametrize("method", ["auto", "uwb", "lss", "llse"])
def test_a_wild_range_is_left_out_and_two_give_no_fix_with_a_reason(doc, method):
    """Issue 10 item 1: one range 300 m off among three good ones is solved on the three;
    two wild ranges of four admit no consistent subset."""
    engine = engine_for(doc, method=method)
    one = uwb(doc, "t", 3.0, 6.0, 1.0, bias_m={"A3": 300.0})
    two = uwb(doc, "u", 3.0, 6.0, 1.0, bias_m={"A3": 300.0, "A1": 120.0})
    result = engine.locate([one, two])
    assert result.reasons == [None, "inconsistent_ranges"]
    fix = result.fixes[0]
    assert math.hypot(fix.x_m - 3.0, fix.y_m - 6.0) < 0.05
    assert "A3" not in fix.anchors_used


def offset_radio_reports(doc, n: int, *, seed: int, t0: float = 0.0):
    """Reports from a radio whose LOS rx - fp reads ~5 dB (a +3 dB offset on the DW1000's
    ~2 dB): in each, one random anchor is NLOS (0.8 m long, gap ~13 dB)."""
    rng = np.random.default_rng(seed)
    out, blocked = [], []
    for i in range(n):
        x, y = rng.uniform(1, 9, 2)
        bad = f"A{rng.integers(1, 5)}"
        readings = []
        for r in ranges_for(doc, x, y, bias_m={bad: 0.8}):
            g = rng.normal(13.0, 2.0) if r["anchor_id"] == bad else rng.normal(5.0, 0.7)
            rx = -80.0 + rng.normal(0, 0.5)
            readings.append(RangeReading(r["anchor_id"], r["distance_m"] + rng.normal(0, 0.03), rx, rx - g))
        out.append(UwbReport(doc["site"]["id"], "t", t0 + 0.1 * i, tuple(readings)))
        blocked.append(bad)
    return out, blocked


@pytest.mark.parametrize("learned", ["adaptive", "diagnostics_site"])
def test_the_site_fitted_classifiers_learn_an_offset_radio_that_the_fixed_rule_misreads(doc, learned):
    warm, _ = offset_radio_reports(doc, 300, seed=11)
    test, blocked = offset_radio_reports(doc, 100, seed=12, t0=100.0)
    found = {}
    for classifier in ("rule", learned):
        engine = engine_for(doc, method="uwb", fingerprints=False, nlos_classifier=classifier)
        engine.locate(warm)
        fixes = engine.locate(test).fixes
        found[classifier] = np.mean([f.nlos_anchors == [b] for f, b in zip(fixes, blocked)])
    assert found["rule"] < 0.1  # every range reads NLOS to the 4 dB rule
    assert found[learned] > 0.95, found


@pytest.mark.parametrize("learned", ["adaptive", "diagnostics_site"])
def test_the_site_fitted_classifiers_judge_alike_in_any_batch_size_and_show_their_fit(doc, learned):
    reports, _ = offset_radio_reports(doc, 260, seed=13)
    settings = EngineSettings(method="uwb", nlos_classifier=learned)
    masks = []
    for size in (260, 37):
        model = site_of(doc)
        model.trained = train_site(model, [], [], settings=settings, methods={"uwb"})
        engine = Engine(lambda site_id, model=model: model, settings)
        fixes = [f for i in range(0, len(reports), size) for f in engine.locate(reports[i:i + size]).fixes]
        masks.append([tuple(f.nlos_anchors) for f in fixes])
        if learned == "adaptive":
            status = model.nlos_threshold_status()["f0"]
            assert status["adapted"] and status["threshold_db"] > 6.0, status
    assert masks[0] == masks[1]
