"""Ingestion over real HTTP: both forms, arrays, dedup, and strict refusal with nothing stored."""

from __future__ import annotations

import json
import math
import time

import pytest

from tests.conftest import drain
from tests.factories import ranges_for, rss_for, square_room_deployment, uwb_report


@pytest.fixture
def doc(client, site_id):
    d = square_room_deployment(site_id)
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=d).status_code == 200
    return d


def history(client, site_id):
    return client.get("/api/v1/positions", params={"site_id": site_id}).json()["positions"]


def test_single_report_is_stored_then_located(client, live_server, doc):
    tag = doc["tags"][0]["id"]
    r = client.post("/api/v1/measurements/uwb", json=uwb_report(doc, tag, 3.0, 4.0, timestamp=1000.0))
    assert r.status_code == 202 and r.json()["accepted"] == 1
    drain(live_server)
    fix = client.get(f"/api/v1/tags/{tag}/position").json()
    assert fix["method"] == "uwb" and fix["floor"] == "f0" and fix["zone_id"] == "west"
    assert math.hypot(fix["x_m"] - 3.0, fix["y_m"] - 4.0) < 1e-3
    assert sorted(fix["anchors_used"]) == ["A1", "A2", "A3", "A4"] and fix["nlos_anchors"] == []
    assert 0 < fix["accuracy_m"] < 0.2
    assert set(fix) == {"tag_id", "site_id", "floor", "x_m", "y_m", "z_m", "accuracy_m", "method",
                        "anchors_used", "nlos_anchors", "zone_id", "timestamp", "computed_at"}


def test_array_and_distance_vector_form(client, live_server, doc, site_id):
    tag = f"{site_id}-v"
    vector = [r["distance_m"] for r in ranges_for(doc, 7.0, 2.0)]
    body = [
        {"tag_id": tag, "site_id": site_id, "timestamp": 10.0, "distances_m": vector},
        {"tag_id": tag, "timestamp": "1970-01-01T00:00:11Z", "distances_m": vector[:3] + [0.0]},
    ]
    r = client.post("/api/v1/measurements/uwb", json=body)
    assert r.status_code == 202 and r.json()["accepted"] == 2
    drain(live_server)
    fixes = client.get("/api/v1/positions", params={"tag_id": tag}).json()["positions"]
    assert [f["timestamp"] for f in fixes] == [10.0, 11.0]
    assert all(math.hypot(f["x_m"] - 7.0, f["y_m"] - 2.0) < 1e-3 for f in fixes)
    assert fixes[1]["anchors_used"] == ["A1", "A2", "A3"] and fixes[0]["zone_id"] == "east"


def test_repeated_gateway_seq_is_accepted_once(client, live_server, doc, site_id):
    tag = f"{site_id}-d"
    report = uwb_report(doc, tag, 2.0, 2.0, timestamp=5.0, gateway_id=f"gw-{site_id}", seq=7)
    first = client.post("/api/v1/measurements/uwb", json=[report, report])
    assert first.json() == {"accepted": 1, "duplicates": 1, "ignored_aps": 0}
    again = client.post("/api/v1/measurements/uwb", json=report)
    assert again.status_code == 202 and again.json()["accepted"] == 0 and again.json()["duplicates"] == 1
    drain(live_server)
    assert len(client.get("/api/v1/positions", params={"tag_id": tag}).json()["positions"]) == 1


@pytest.mark.parametrize(
    ("mutate", "field", "words"),
    [
        (lambda r: r["ranges"][1].update(distance_m=-1.0), "[1].ranges[1].distance_m", "greater than or equal"),
        (lambda r: r["ranges"][0].update(distance_m=1e6), "[1].ranges[0].distance_m", "limit"),
        (lambda r: r["ranges"][2].update(anchor_id="ZZ"), "[1].ranges[2].anchor_id", "unknown anchor"),
        (lambda r: r.update(ranges=[]), "[1]", "empty"),
        (lambda r: r.pop("ranges"), "[1]", "exactly one"),
        (lambda r: r["ranges"][0].update(rx_power_dbm="loud"), "[1].ranges[0].rx_power_dbm", "number"),
        (lambda r: r.update(timestamp="yesterday"), "[1].timestamp", "ISO 8601"),
        (lambda r: r.update(colour="red"), "[1].colour", "unknown field"),
        (lambda r: r.update(site_id="no-such-site", tag_id="fresh-tag"), "[1].site_id", "unknown site"),
        (lambda r: (r.pop("site_id"), r.update(tag_id="never-seen")), "[1].site_id", "unknown tag"),
    ],
)
def test_bad_report_refuses_the_whole_request(client, live_server, doc, site_id, mutate, field, words):
    tag = f"{site_id}-bad"
    good = uwb_report(doc, tag, 1.0, 1.0, timestamp=1.0)
    bad = uwb_report(doc, tag, 1.0, 1.0, timestamp=2.0)
    mutate(bad)
    r = client.post("/api/v1/measurements/uwb", json=[good, bad])
    assert r.status_code == 422, r.text
    fields = [e["field"] for e in r.json()["errors"]]
    assert any(f.startswith(field) for f in fields), fields
    assert words.lower() in r.json()["detail"].lower()
    drain(live_server)
    assert client.get(f"/api/v1/tags/{tag}/position").status_code == 404  # nothing of it stored


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_nan_and_infinity_are_refused(client, doc, value):
    report = uwb_report(doc, doc["tags"][0]["id"], 1.0, 1.0, timestamp=1.0)
    report["ranges"][0]["distance_m"] = value
    body = json.dumps(report)  # NaN / Infinity literals, as a sloppy gateway would send them
    r = client.post("/api/v1/measurements/uwb", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422 and "ranges[0].distance_m" in r.json()["detail"]


def test_malformed_json_and_empty_bodies(client):
    json_type = {"content-type": "application/json"}
    assert client.post("/api/v1/measurements/uwb", content=b"{not json", headers=json_type).status_code == 400
    assert client.post("/api/v1/measurements/uwb", content=b"", headers=json_type).status_code == 422
    assert client.post("/api/v1/measurements/uwb", content=b"{not json").status_code == 415
    r = client.post("/api/v1/measurements/uwb", json=[])
    assert r.status_code == 422 and "empty" in r.json()["detail"]


def test_wifi_scan_ignores_unknown_aps_and_checks_rss(client, live_server, doc, site_id):
    tag = f"{site_id}-w"
    rss = {**rss_for(doc, 2.0, 3.0), "de:ad:be:ef:00:00": -60.0}
    r = client.post("/api/v1/measurements/wifi", json={"tag_id": tag, "site_id": site_id, "timestamp": 3.0, "rss": rss})
    assert r.status_code == 202 and r.json()["accepted"] == 1 and r.json()["ignored_aps"] == 1
    bad = client.post("/api/v1/measurements/wifi",
                      json={"tag_id": tag, "timestamp": 4.0, "rss": {"aa:bb:cc:00:00:01": -130.0}})
    assert bad.status_code == 422 and "rss.aa:bb:cc:00:00:01" in bad.json()["detail"]
    empty = client.post("/api/v1/measurements/wifi", json={"tag_id": tag, "timestamp": 4.0, "rss": {}})
    assert empty.status_code == 422 and "rss" in empty.json()["detail"]


def test_tag_registered_on_first_sight_and_bound_to_its_site(client, doc, site_id):
    tag = f"{site_id}-new"
    assert client.post("/api/v1/measurements/uwb", json=uwb_report(doc, tag, 1.0, 1.0, timestamp=1.0)).status_code == 202
    tags = {t["id"] for t in client.get(f"/api/v1/sites/{site_id}/tags").json()}
    assert tag in tags
    no_site = uwb_report(doc, tag, 1.0, 1.0, timestamp=2.0)
    no_site.pop("site_id")
    assert client.post("/api/v1/measurements/uwb", json=no_site).status_code == 202  # implied by the tag
    other = square_room_deployment(f"{site_id}-b")
    client.put(f"/api/v1/sites/{site_id}-b/deployment", json=other)
    wrong = uwb_report(other, tag, 1.0, 1.0, timestamp=3.0)
    r = client.post("/api/v1/measurements/uwb", json=wrong)
    assert r.status_code == 422 and "belongs to site" in r.json()["detail"]


def test_too_many_reports_in_one_request(client, doc, live_server):
    limit = live_server.services.settings.max_reports_per_request
    report = uwb_report(doc, doc["tags"][0]["id"], 1.0, 1.0, timestamp=time.time())
    r = client.post("/api/v1/measurements/uwb", json=[report] * (limit + 1))
    assert r.status_code == 413


def test_sequence_numbers_are_64_bit(client, live_server, doc, site_id):
    """Gateways count past 2^31; a 32-bit column refused them on PostgreSQL."""
    tag = f"{site_id}-seq"
    for seq in (2**31, 2**40, 2**62):
        report = uwb_report(doc, tag, 2.0, 2.0, timestamp=float(seq % 1000), gateway_id=f"gw-{site_id}", seq=seq)
        assert client.post("/api/v1/measurements/uwb", json=report).json()["accepted"] == 1
    again = uwb_report(doc, tag, 2.0, 2.0, timestamp=1.0, gateway_id=f"gw-{site_id}", seq=2**62)
    assert client.post("/api/v1/measurements/uwb", json=again).json()["duplicates"] == 1


def test_ranges_may_carry_twr_intervals_instead_of_a_distance(client, live_server, doc, site_id):
    from app.estimation.ranging import SPEED_OF_LIGHT_M_S

    tag = f"{site_id}-twr"
    ranges = []
    for r in ranges_for(doc, 3.0, 4.0):
        tof_s = r["distance_m"] / SPEED_OF_LIGHT_M_S
        ranges.append({"anchor_id": r["anchor_id"], "twr": {"round1_s": 2 * tof_s + 3e-4, "reply1_s": 3e-4,
                                                             "round2_s": 2 * tof_s + 7e-4, "reply2_s": 7e-4}})
    report = {"tag_id": tag, "site_id": site_id, "timestamp": 20.0, "ranges": ranges}
    assert client.post("/api/v1/measurements/uwb", json=report).status_code == 202
    drain(live_server)
    fix = client.get(f"/api/v1/tags/{tag}/position").json()
    assert math.hypot(fix["x_m"] - 3.0, fix["y_m"] - 4.0) < 1e-3
    bad = json.loads(json.dumps(report))
    bad["ranges"][0]["twr"]["reply1_s"] = 1.0  # a reply longer than its round
    r = client.post("/api/v1/measurements/uwb", json=bad)
    assert r.status_code == 422 and "ranges[0].twr" in r.json()["detail"] and "shorter" in r.json()["detail"]
    both = json.loads(json.dumps(report))
    both["ranges"][0]["distance_m"] = 3.0
    assert client.post("/api/v1/measurements/uwb", json=both).status_code == 422


def test_a_reports_own_height_is_stored_and_located_with(client, live_server, doc):
    """CONTRACT §3 (v2): a UWB report may carry the tag's height (an altimeter's); it is used
    instead of the deployment's tag height, kept with the stored report, and checked."""
    tag = doc["tags"][0]["id"]
    # Exact ranges from a tag flying at 2.6 m; the deployment says the tag is at 1.0 m.
    ranges = ranges_for(doc, 3.0, 4.0, z_m=2.6)
    assert client.post("/api/v1/measurements/uwb", json={"tag_id": tag, "timestamp": 1000.0, "ranges": ranges,
                                                         "height_m": 2.6}).status_code == 202
    drain(live_server)
    fix = client.get(f"/api/v1/tags/{tag}/position").json()
    assert math.hypot(fix["x_m"] - 3.0, fix["y_m"] - 4.0) < 1e-3 and fix["z_m"] == pytest.approx(2.6)
    # Without height_m the deployment's 1.0 m serves again.
    assert client.post("/api/v1/measurements/uwb", json={"tag_id": tag, "timestamp": 1001.0,
                                                         "ranges": ranges}).status_code == 202
    drain(live_server)
    assert client.get(f"/api/v1/tags/{tag}/position").json()["z_m"] == pytest.approx(1.0)
    for bad in (True, "high", 1e9, float("nan")):
        body = json.dumps({"tag_id": tag, "timestamp": 1002.0, "ranges": ranges, "height_m": bad}, allow_nan=True)
        r = client.post("/api/v1/measurements/uwb", content=body, headers={"content-type": "application/json"})
        assert r.status_code == 422 and "height_m" in r.text, (bad, r.text)
