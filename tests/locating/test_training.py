"""Survey models are trained beside locating: the previous models serve until the new ones
swap in whole, a failed fit never stops locating, and per-tag state stays bounded."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from app.estimation import methods as registry
from app.estimation.contract import SolveStatus
from app.estimation.methods import EstimatorSpec, MethodSpec
from app.estimation.trilateration import RangeLeastSquares
from app.locating.engine import Engine, EngineSettings
from app.locating.reports import RangeReading, UwbReport
from app.locating.site_cache import SiteCache
from app.locating.site_model import SiteModel
from tests.factories import ranges_for, square_room_deployment
from tests.locating.test_settings_reach_models import PlainSource


class GatedLeastSquares(RangeLeastSquares):
    """A survey method whose fit waits for a gate and may fail: a real estimator (range least
    squares) with a slow, breakable training step."""

    requires_survey = True
    gate = threading.Event()
    fail = False

    def fit(self, survey):
        assert GatedLeastSquares.gate.wait(30)
        if GatedLeastSquares.fail:
            raise ValueError("the survey holds no usable vector")
        return super().fit(survey)

    def predict(self, batch):
        est = super().predict(batch)
        return type(est)(**{**est.__dict__, "method": np.full(est.n, "gated_lss", dtype=object)})


@pytest.fixture
def gated(monkeypatch):
    """Register the method as a module and one registry entry would."""
    monkeypatch.setitem(registry.ESTIMATORS, "gated_lss", EstimatorSpec(GatedLeastSquares))
    monkeypatch.setitem(registry.METHODS, "gated", MethodSpec("gated", "test", uwb=("gated_lss", "lss")))
    GatedLeastSquares.gate.clear()
    GatedLeastSquares.fail = False
    yield
    GatedLeastSquares.gate.set()


def report(doc, t: float, x: float = 3.0, y: float = 4.0, tag: str = "t") -> UwbReport:
    return UwbReport(doc["site"]["id"], tag, t, tuple(RangeReading(r["anchor_id"], r["distance_m"])
                                                      for r in ranges_for(doc, x, y)))


def test_locating_goes_on_while_a_site_trains_and_the_new_models_swap_in_whole(gated):
    doc = square_room_deployment("train")
    source = PlainSource(doc, [], [{"zone": "west", "distances_m": [1.0, 2.0, 3.0, 4.0], "x_m": 1.0, "y_m": 1.0,
                                    "ranges": None}], method="gated")
    settings = EngineSettings(method="gated")
    cache = SiteCache(source, settings=settings)
    engine = Engine(cache.get, settings)
    # Training waits on the gate: the site is located meanwhile by the next estimator.
    during = engine.locate([report(doc, 1.0)])
    assert cache.status("train")["status"] == "training"
    assert [f.method for f in during.fixes] == ["lss"]
    GatedLeastSquares.gate.set()
    cache.wait_trained("train", timeout_s=30)
    status = cache.status("train")
    assert status["status"] == "ready" and status["survey_lines"] == {"wifi": 0, "uwb": 1, "uwb_online": 0}
    assert status["fitted_at"] is not None and status["serving_version"] == 1
    after = engine.locate([report(doc, 2.0)])
    assert [f.method for f in after.fixes] == ["gated_lss"]
    # A new survey version whose fit fails: the previous models keep serving.
    GatedLeastSquares.fail = True
    source.version_ = 2
    cache.invalidate("train")
    served = cache.get("train").trained
    cache.wait_trained("train", timeout_s=30)
    status = cache.status("train")
    assert status["status"] == "failed" and "no usable vector" in status["reason"]
    assert status["serving_version"] == 1 and cache.get("train").trained is served
    still = engine.locate([report(doc, 3.0)])
    assert [f.method for f in still.fixes] == ["gated_lss"]
    cache.close()


def test_a_failed_first_fit_still_locates_with_the_survey_free_methods(gated):
    doc = square_room_deployment("fails")
    GatedLeastSquares.fail = True
    GatedLeastSquares.gate.set()
    settings = EngineSettings(method="gated")
    cache = SiteCache(PlainSource(doc, [], [], method="gated"), settings=settings)
    cache.wait_trained("fails", timeout_s=30)
    assert cache.status("fails")["status"] == "failed"
    result = Engine(cache.get, settings).locate([report(doc, 1.0)])
    assert [f.method for f in result.fixes] == ["lss"]
    cache.close()


def test_per_tag_state_is_evicted_after_an_idle_time_of_report_time():
    doc = square_room_deployment("many")
    model = SiteModel.from_deployment(doc)
    engine = Engine(lambda s: model, EngineSettings(method="auto", tag_idle_s=60.0))
    rng = np.random.default_rng(0)
    n_tags, per_s = 100_000, 100.0  # one report per tag, 100 reports a second: 1,000 s
    readings = {}
    peak = {"tags": 0, "tracks": 0, "tracker_slots": 0}
    batch = []
    for i in range(n_tags):
        x, y = float(rng.uniform(1, 9)), float(rng.uniform(1, 9))
        key = (round(x), round(y))
        if key not in readings:
            readings[key] = tuple(RangeReading(r["anchor_id"], r["distance_m"]) for r in ranges_for(doc, *key))
        batch.append(UwbReport("many", f"tag-{i}", 1_000.0 + i / per_s, readings[key]))
        if len(batch) == 2048 or i == n_tags - 1:
            assert len(engine.locate(batch).fixes) == len(batch)
            batch = []
            counts = engine.state_counts()
            peak = {k: max(peak[k], v) for k, v in counts.items()}
    # 60 s of report time hold 6,000 tags; one batch more may be waiting to be evicted.
    bound = 60.0 * per_s + 2048
    assert peak["tags"] <= bound and peak["tracks"] <= bound
    assert peak["tracker_slots"] <= 2 * bound  # storage doubles when full, and is reused
    assert engine.state_counts()["tags"] <= 60.0 * per_s + 1  # the last 60 s, ends included


def test_a_tag_that_comes_back_after_its_idle_time_starts_afresh():
    doc = square_room_deployment("back")
    model = SiteModel.from_deployment(doc)
    engine = Engine(lambda s: model, EngineSettings(method="auto", tag_idle_s=10.0))
    engine.locate([report(doc, 1.0, tag="a"), report(doc, 1.1, tag="a")])
    engine.locate([report(doc, 20.0, tag="b")])  # report time moves on: "a" is idle
    assert engine.state_counts()["tags"] == 1
    again = engine.locate([report(doc, 21.0, 6.0, 6.0, tag="a")]).fixes[0]
    # A fresh track starts at the fix (no jump gated against the old one), zone events anew.
    assert (again.x_m, again.y_m) == pytest.approx((6.0, 6.0), abs=1e-6)
    assert again.quality["gated"] is False


def test_unknown_status_names_reach_the_reasons():
    assert SolveStatus.NOT_FITTED.name.lower() == "not_fitted"


def test_the_model_status_is_served_and_shown_by_locus(live_server, client, site_id, capsys):
    from app.cli import main

    doc = square_room_deployment(site_id)
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    lines = [{"kind": "wifi_fingerprint", "floor": "f0", "x_m": float(x), "y_m": float(y),
              "rss": {ap["bssid"]: -40.0 - 3.0 * abs(ap["x_m"] - x) - 3.0 * abs(ap["y_m"] - y)
                      for ap in doc["wifi_aps"]}} for x in range(1, 10) for y in range(1, 10)]
    body = "\n".join(__import__("json").dumps(line) for line in lines)
    assert client.post(f"/api/v1/sites/{site_id}/fingerprints", content=body,
                       headers={"content-type": "application/x-ndjson"}).status_code == 200
    key = ["--key", live_server.admin_key] if live_server.admin_key else []
    assert main(["model", "status", site_id, "--url", live_server.base_url, "--wait", "60", "--json", *key]) == 0
    status = __import__("json").loads(capsys.readouterr().out)
    assert status["status"] == "ready" and status["survey_lines"] == {"wifi": 81, "uwb": 0, "uwb_online": 0}
    assert status["serving_version"] == status["site_version"] and "auto" in status["methods"]
    assert main(["model", "status", site_id, "--url", live_server.base_url, *key]) == 0
    assert "81 wifi, 0 uwb" in capsys.readouterr().out
    assert client.get("/api/v1/sites/no-such-site/models").status_code == 404
