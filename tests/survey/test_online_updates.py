"""FAUL online updates (issue 12 item 5, seed 000 §4.3): off by default per site; a located
vector holding its zone's whole LOS-set joins the zone's distance database, persisted,
bounded per zone with even coverage, and counted in the next model version."""

from __future__ import annotations

import math

import numpy as np
from sqlalchemy import create_engine, func, select

from app.locating.engine import Engine, EngineSettings
from app.locating.reports import RangeReading, UwbReport
from app.locating.site_model import SiteModel
from app.locating.training import train_site
from app.storage.models import UwbFingerprint
from app.survey.repository import make_room
from tests.conftest import drain, wait_models_ready
from tests.factories import ranges_for, square_room_deployment


def _zone_vectors(doc: dict, rng: np.random.Generator, per_zone: int) -> list[dict]:
    """Zone fingerprints (distance vectors by anchor index, tag at 1 m) at random points of each half."""
    rows = []
    for zone, (x0, x1) in (("west", (0.2, 4.8)), ("east", (5.2, 9.8))):
        for x, y in zip(rng.uniform(x0, x1, per_zone), rng.uniform(0.2, 9.8, per_zone)):
            vector = [0.0] * 4
            for a in doc["anchors"]:
                vector[a["index"]] = round(math.dist((x, y, 1.0), (a["x_m"], a["y_m"], a["z_m"])), 3)
            rows.append({"zone": zone, "distances_m": vector, "x_m": None, "y_m": None, "ranges": None})
    return rows


def test_make_room_keeps_coverage_even_and_drops_the_oldest_of_the_crowded_cell():
    existing = np.array([[0.1, 0.1], [0.2, 0.2], [0.3, 0.1], [2.1, 2.1]])  # three in one cell, one elsewhere
    new = np.array([[4.1, 4.1], [0.15, 0.3]])
    drop, keep = make_room(existing, new, capacity=4)
    # Two must go: both from the crowded cell, oldest first; the lone cell and the new cell stay.
    assert drop.tolist() == [True, True, False, False] and keep.tolist() == [True, True]
    drop, keep = make_room(existing, new, capacity=10)
    assert not drop.any() and keep.all()
    drop, keep = make_room(existing[:0], np.array([[1.1, 1.1]] * 5), capacity=2)
    assert keep.tolist() == [False, False, False, True, True]


def _reports(doc: dict, site_id: str, points, t0_s: float = 1_000.0) -> list[UwbReport]:
    return [UwbReport(site_id=site_id, tag_id=f"walker-{i}", timestamp_s=t0_s + i,
                      ranges=tuple(RangeReading(r["anchor_id"], r["distance_m"]) for r in ranges_for(doc, x, y)))
            for i, (x, y) in enumerate(points)]


def test_the_engine_offers_vectors_with_the_whole_los_set_only_where_the_site_asks():
    doc = square_room_deployment("online")
    settings = EngineSettings(method="auto")
    survey = _zone_vectors(doc, np.random.default_rng(0), per_zone=200)
    points = [(2.0, 3.0), (7.5, 6.0), (1.0, 9.0), (8.0, 1.5)]
    for on, expected in ((None, 0), (False, 0), (True, len(points))):
        model = SiteModel.from_deployment(doc, faul_online_updates=on, faul_online_max_per_zone=50)
        model.trained = train_site(model, [], survey, settings=settings, methods={"auto"})
        result = Engine(lambda _s, m=model: m, settings).locate(_reports(doc, "online", points))
        assert len(result.fixes) == len(points)
        assert len(result.online_fingerprints) == expected
    zones = [f.zone_id for f in result.online_fingerprints]
    assert zones == ["west", "east", "west", "east"]
    first = result.online_fingerprints[0]
    assert first.max_per_zone == 50 and first.distances_m[0] == round(math.dist((2.0, 3.0, 1.0), (0, 0, 2.0)), 4)
    # A vector missing one of its zone's LOS-set anchors (A4 for the west) is not offered.
    model = SiteModel.from_deployment(doc, faul_online_updates=True)
    model.trained = train_site(model, [], survey, settings=settings, methods={"auto"})
    partial = [UwbReport(site_id="online", tag_id="w", timestamp_s=1.0, ranges=tuple(
        RangeReading(r["anchor_id"], r["distance_m"]) for r in ranges_for(doc, 2.0, 3.0) if r["anchor_id"] != "A4"))]
    assert Engine(lambda _s: model, settings).locate(partial).online_fingerprints == []


def test_online_updates_are_stored_bounded_and_counted_in_the_next_model_version(client, site_id, live_server):
    doc = square_room_deployment(site_id)
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    survey = _zone_vectors(doc, np.random.default_rng(1), per_zone=150)
    body = "\n".join(__import__("json").dumps({"kind": "uwb_fingerprint", "zone": r["zone"],
                                               "distances_m": r["distances_m"]}) for r in survey)
    assert client.post(f"/api/v1/sites/{site_id}/fingerprints", content=body,
                       headers={"content-type": "application/x-ndjson"}).status_code == 200
    settings_url = f"/api/v1/sites/{site_id}/settings"
    assert client.get(settings_url).json()["effective_faul_online_updates"] is False  # off by default
    refused = client.put(settings_url, json={"faul_online_updates": True, "faul_online_max_per_zone": 0})
    assert refused.status_code == 422 and "faul_online_max_per_zone" in refused.text
    r = client.put(settings_url, json={"faul_online_updates": True, "faul_online_max_per_zone": 40})
    assert r.status_code == 200, r.text
    assert r.json()["effective_faul_online_updates"] is True and r.json()["effective_faul_online_max_per_zone"] == 40
    before = wait_models_ready(client, site_id)["model_version"]

    rng = np.random.default_rng(2)
    points = list(zip(rng.uniform(0.3, 9.7, 160), rng.uniform(0.3, 9.7, 160)))
    tag = f"{site_id}-t1"
    reports = [{"tag_id": tag, "site_id": site_id, "timestamp": 1_700_000_000.0 + i, "ranges": ranges_for(doc, x, y)}
               for i, (x, y) in enumerate(points)]
    for start in range(0, len(reports), 40):
        assert client.post("/api/v1/measurements/uwb", json=reports[start:start + 40]).status_code == 202
    drain(live_server)
    engine = create_engine(live_server.database_url)
    try:
        with engine.connect() as c:
            counts = dict(c.execute(select(UwbFingerprint.zone_id, func.count()).where(
                UwbFingerprint.site_id == site_id, UwbFingerprint.source == "online").group_by(UwbFingerprint.zone_id)).all())
            surveyed = c.scalar(select(func.count()).select_from(UwbFingerprint).where(
                UwbFingerprint.site_id == site_id, UwbFingerprint.source == "survey"))
    finally:
        engine.dispose()
    assert counts == {"west": 40, "east": 40}  # 160 offered, 40 kept per zone
    assert surveyed == 300  # the survey is never replaced
    # 100 additions refit the site: the next version counts the online fingerprints.
    status = wait_models_ready(client, site_id, until=lambda s: s["model_version"] != before
                               and s["survey_lines"]["uwb_online"])
    assert status["survey_lines"]["uwb"] == 300 + status["survey_lines"]["uwb_online"]
    versions = client.get(f"/api/v1/sites/{site_id}/models/versions").json()
    assert versions[0]["survey_lines"]["uwb_online"] > 0 and versions[-1]["survey_lines"]["uwb_online"] == 0
