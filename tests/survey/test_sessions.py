"""Surveys as sessions over REST: a tag's live reports become fingerprints until the session
has its count or its time, with pause, resume and stop; checked against the deployment."""

from __future__ import annotations

import time

import pytest

from tests.conftest import drain
from tests.factories import ranges_for, rss_for, square_room_deployment


@pytest.fixture
def site(client, site_id):
    doc = square_room_deployment(site_id)
    doc["anchors"].append({"id": "S1", "index": 4, "floor": "f0", "x_m": 5.0, "y_m": 9.5, "z_m": 2.0,
                           "role": "secondary"})
    doc["reference_points"] = [{"id": "RP1", "floor": "f0", "x_m": 3.0, "y_m": 3.0}]
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    return doc


def post_uwb(client, doc, tag, n, *, start_seq=0, x=2.0, y=5.0):
    body = [{"tag_id": tag, "site_id": doc["site"]["id"], "timestamp": time.time(), "gateway_id": f"gw-{tag}",
             "seq": start_seq + i, "ranges": ranges_for(doc, x, y)} for i in range(n)]
    assert client.post("/api/v1/measurements/uwb", json=body).status_code == 202


def test_a_zone_survey_collects_distance_vectors_until_its_count(client, live_server, site, site_id):
    base = f"/api/v1/sites/{site_id}/surveys"
    tag = f"{site_id}-surveyor"
    started = client.post(base, json={"kind": "zone", "tag_id": tag, "zone_id": "west", "count": 20,
                                      "auxiliary_anchors": ["S1"]})
    assert started.status_code == 201, started.text
    session = started.json()
    assert session["state"] == "active" and session["count"] == 0 and session["remaining_count"] == 20
    again = client.post(base, json={"kind": "zone", "tag_id": tag, "zone_id": "east"})
    assert again.status_code == 409 and again.json()["errors"][0]["field"] == "tag_id"
    post_uwb(client, site, tag, 15)
    post_uwb(client, site, tag, 5, start_seq=10)  # 5 repeats of (gateway_id, seq): no new fingerprints
    progress = client.get(f"{base}/{session['id']}").json()
    assert progress["count"] == 15 and progress["state"] == "active"
    assert progress["density_per_m2"] == pytest.approx(15 / 50.0)  # the west half is 5 x 10 m
    post_uwb(client, site, tag, 10, start_seq=100)
    done = client.get(f"{base}/{session['id']}").json()
    assert done["count"] == 20 and done["state"] == "stopped" and done["stop_reason"] == "count reached"
    summary = client.get(f"/api/v1/sites/{site_id}/fingerprints").json()
    assert summary["uwb_by_zone"] == {"west": 20}
    drain(live_server)  # the surveying tag was located all along
    assert len(client.get("/api/v1/positions", params={"tag_id": tag}).json()["positions"]) == 25
    assert [s["id"] for s in client.get(base).json()] == [session["id"]]


def test_a_wifi_survey_at_a_reference_point_stops_after_its_time(client, site, site_id):
    base = f"/api/v1/sites/{site_id}/surveys"
    tag = f"{site_id}-phone"
    session = client.post(base, json={"kind": "wifi", "tag_id": tag, "rp_id": "RP1", "duration_s": 1.0}).json()
    assert (session["floor"], session["x_m"], session["y_m"]) == ("f0", 3.0, 3.0)
    started = time.monotonic()
    while time.monotonic() - started < 1.6:
        scan = {"tag_id": tag, "site_id": site_id, "timestamp": time.time(), "rss": rss_for(site, 3.0, 3.0)}
        assert client.post("/api/v1/measurements/wifi", json=scan).status_code == 202
        time.sleep(0.1)
    done = client.get(f"{base}/{session['id']}").json()
    assert done["state"] == "stopped" and done["stop_reason"] == "duration reached"
    assert 5 <= done["count"] <= 12 and done["active_s"] >= 1.0
    assert client.get(f"/api/v1/sites/{site_id}/fingerprints").json()["wifi_fingerprints"] == done["count"]


def test_pause_resume_and_stop(client, site, site_id):
    base = f"/api/v1/sites/{site_id}/surveys"
    tag = f"{site_id}-labelled"
    session = client.post(base, json={"kind": "uwb_labelled", "tag_id": tag, "floor": "f0", "x_m": 7.0,
                                      "y_m": 5.0}).json()
    assert session["zone_id"] == "east"  # the zone the point lies in
    url = f"{base}/{session['id']}"
    post_uwb(client, site, tag, 5, x=7.0)
    assert client.post(f"{url}/pause").json()["state"] == "paused"
    post_uwb(client, site, tag, 5, start_seq=5, x=7.0)
    assert client.post(f"{url}/resume").json()["state"] == "active"
    post_uwb(client, site, tag, 5, start_seq=10, x=7.0)
    stopped = client.post(f"{url}/stop").json()
    assert stopped["count"] == 10 and stopped["state"] == "stopped" and stopped["stop_reason"] == "stopped"
    assert client.post(f"{url}/stop").status_code == 409
    assert client.post(f"{base}/999999/stop").status_code == 404
    # The tag may survey again once its session stopped.
    assert client.post(base, json={"kind": "zone", "tag_id": tag, "zone_id": "west"}).status_code == 201


@pytest.mark.parametrize(("body", "field"), [
    ({"kind": "zone", "tag_id": "x", "zone_id": "nowhere"}, "zone_id"),
    ({"kind": "zone", "tag_id": "x"}, "zone_id"),
    ({"kind": "zone", "tag_id": "x", "zone_id": "west", "auxiliary_anchors": ["A1"]}, "auxiliary_anchors[0]"),
    ({"kind": "wifi", "tag_id": "x"}, "x_m"),
    ({"kind": "wifi", "tag_id": "x", "rp_id": "RP9"}, "rp_id"),
    ({"kind": "wifi", "tag_id": "x", "floor": "f9", "x_m": 1.0, "y_m": 1.0}, "floor"),
    ({"kind": "uwb_labelled", "tag_id": "x", "floor": "f0", "x_m": 50.0, "y_m": 50.0}, "zone_id"),
    ({"kind": "radar", "tag_id": "x"}, "kind"),
    ({"kind": "zone", "tag_id": "x", "zone_id": "west", "count": 0}, "count"),
])
def test_a_session_that_does_not_fit_the_deployment_is_refused(client, site, site_id, body, field):
    r = client.post(f"/api/v1/sites/{site_id}/surveys", json=body)
    assert r.status_code == 422 and field in [e["field"] for e in r.json()["errors"]], r.text
    assert client.get(f"/api/v1/sites/{site_id}/surveys").json() == []
