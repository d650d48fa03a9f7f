"""Survey upload over real HTTP: both distance-report forms, all-or-nothing validation."""

from __future__ import annotations

import time

import json

import httpx
import pytest

from tests.factories import ranges_for, rss_for, square_room_deployment


def _setup(client, site_id):
    doc = square_room_deployment(site_id)
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    return doc


def _jsonl(lines):
    return "\n".join(json.dumps(line) for line in lines) + "\n"


def post_lines(client, site_id, lines):
    return client.post(f"/api/v1/sites/{site_id}/fingerprints", content=_jsonl(lines),
                       headers={"Content-Type": "application/x-ndjson"})


def test_both_uwb_forms_and_wifi_lines_are_stored(client, site_id):
    doc = _setup(client, site_id)
    ranges = [{**r, "samples_m": [r["distance_m"]] * 3, "rx_power_dbm": -80.0, "fp_power_dbm": -82.0}
              for r in ranges_for(doc, 2.0, 3.0)]
    lines = [
        {"kind": "wifi_fingerprint", "floor": "f0", "x_m": 2.0, "y_m": 3.0, "rss": rss_for(doc, 2.0, 3.0)},
        {"kind": "uwb_fingerprint", "zone": "west", "distances_m": [3.0, 4.0, 5.0, 6.0]},
        {"kind": "uwb_fingerprint", "zone": "west", "ranges": ranges, "x_m": 2.0, "y_m": 3.0},
    ]
    r = post_lines(client, site_id, lines)
    assert r.status_code == 200, r.text
    assert r.json()["uwb_fingerprints"] == 2 and r.json()["wifi_fingerprints"] == 1
    assert r.json()["uwb_by_zone"] == {"west": 2}


def test_a_bad_range_names_its_line_and_nothing_is_stored(client, site_id):
    doc = _setup(client, site_id)
    good = {"kind": "uwb_fingerprint", "zone": "west", "distances_m": [3.0, 4.0, 5.0, 6.0]}
    unknown = {"kind": "uwb_fingerprint", "zone": "west",
               "ranges": ranges_for(doc, 2.0, 3.0) + [{"anchor_id": "A99", "distance_m": 2.0}]}
    r = post_lines(client, site_id, [good, unknown])
    assert r.status_code == 422
    assert "line 2.ranges[4].anchor_id" in r.text and "A99" in r.text
    assert client.get(f"/api/v1/sites/{site_id}/fingerprints").json()["uwb_fingerprints"] == 0


def test_a_line_must_hold_exactly_one_distance_form(client, site_id):
    doc = _setup(client, site_id)
    both = {"kind": "uwb_fingerprint", "zone": "west", "distances_m": [3.0, 4.0, 5.0, 6.0],
            "ranges": ranges_for(doc, 2.0, 3.0)}
    neither = {"kind": "uwb_fingerprint", "zone": "west"}
    for line in (both, neither):
        r = post_lines(client, site_id, [line])
        assert r.status_code == 422 and "exactly one of 'distances_m' and 'ranges'" in r.text, r.text
    twice = {"kind": "uwb_fingerprint", "zone": "west", "ranges": ranges_for(doc, 2.0, 3.0) * 2}
    r = post_lines(client, site_id, [twice])
    assert r.status_code == 422 and "appears twice" in r.text


def test_a_server_with_window_svms_locates_as_locus_eval_does(database_url, site_id):
    """Seed 001 end to end: survey windows uploaded over HTTP train the site's SVMs, and
    reports carrying windows get the same fixes and NLOS flags as `locus eval` gives."""
    import numpy as np

    from app.config import Settings
    from app.evaluation.runner import evaluate
    from app.simulation import scenarios
    from tests.conftest import drain, start_server

    doc = scenarios.nlos_lobby()
    doc["site"]["id"] = site_id
    channel = scenarios.CHANNELS["nlos_lobby"]
    rng = np.random.default_rng(3)
    train = [{**line, "site_id": site_id} for line in scenarios.survey_lines(
        doc, density_per_m2=0.2, rng=rng, channel=channel, windows_per_rp=2, samples_per_range=10)]
    test = [{**line, "site_id": site_id} for line in scenarios.test_lines(
        doc, rng=rng, n_per_rp=1, channel=channel, samples_per_range=10, wifi=False)][:20]
    settings = {"method": "filtered_lss", "nlos_classifier": "window_svm"}
    server, thread, live = start_server(database_url, **settings)
    try:
        with httpx.Client(base_url=live.base_url, timeout=30, headers=live.headers) as c:
            assert c.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
            r = post_lines(c, site_id, train)
            assert r.status_code == 200, r.text
            # The survey's SVMs are trained in the background: report when they serve.
            deadline = time.monotonic() + 60
            while (status := c.get(f"/api/v1/sites/{site_id}/models").json())["status"] != "ready":
                assert status["status"] != "failed" and time.monotonic() < deadline, status
                time.sleep(0.05)
            reports = [{k: v for k, v in line.items() if k not in ("kind", "truth")} for line in test]
            assert c.post("/api/v1/measurements/uwb", json=reports).status_code == 202
            drain(live)
            served = {f["tag_id"]: f for f in c.get(f"/api/v1/sites/{site_id}/positions/latest").json()["positions"]}
    finally:
        server.should_exit = True
        thread.join(timeout=10)
    result = evaluate(doc, train, test, method="filtered_lss",
                      settings=Settings(database_url="sqlite://", **settings))
    expected = {f.tag_id: f for f in result.fixes if f is not None}
    assert set(served) == set(expected) and len(served) == 20
    assert any(f.nlos_anchors for f in expected.values())
    for tag, fix in expected.items():
        assert served[tag]["nlos_anchors"] == fix.nlos_anchors
        assert (served[tag]["x_m"], served[tag]["y_m"]) == pytest.approx((fix.x_m, fix.y_m), abs=1e-3)


def test_fingerprints_export_in_every_format_and_import_back_as_csv(client, site_id, live_server):
    doc = _setup(client, site_id)
    lines = [
        {"kind": "wifi_fingerprint", "floor": "f0", "x_m": 2.0, "y_m": 3.0, "rp_id": "p1", "rss": rss_for(doc, 2.0, 3.0)},
        {"kind": "uwb_fingerprint", "zone": "west", "distances_m": [3.0, 4.0, 0.0, 6.0], "x_m": 2.0, "y_m": 3.0},
    ]
    assert post_lines(client, site_id, lines).status_code == 200
    base = f"/api/v1/sites/{site_id}/fingerprints"
    read = {"Authorization": f"Bearer {live_server.key('read')}"}
    exported = {}
    for fmt in ("jsonl", "csv", "uji"):
        r = httpx.get(f"{live_server.base_url}{base}/export", params={"format": fmt}, headers=read)
        assert r.status_code == 200, r.text
        assert f'filename="{site_id}-fingerprints' in r.headers["content-disposition"]
        exported[fmt] = r.content
    assert [json.loads(line) for line in exported["jsonl"].splitlines()] == lines
    assert exported["uji"].count(b"\n") == 2  # header and the one WiFi row: distances have no place there
    other = f"{site_id}-copy"
    copy = square_room_deployment(other)
    assert client.put(f"/api/v1/sites/{other}/deployment", json=copy).status_code == 200
    r = client.post(f"/api/v1/sites/{other}/fingerprints", content=exported["csv"],
                    headers={"Content-Type": "text/csv"})
    assert r.status_code == 200, r.text
    assert (r.json()["added"], r.json()["wifi_fingerprints"], r.json()["uwb_fingerprints"]) == (2, 1, 1)
    again = client.get(f"/api/v1/sites/{other}/fingerprints/export").content
    assert [json.loads(line) for line in again.splitlines()] == lines
    r = client.post(f"/api/v1/sites/{other}/fingerprints", content=exported["uji"], params={"format": "uji"},
                    headers={"Content-Type": "text/csv"})
    assert r.status_code == 200 and r.json()["wifi_fingerprints"] == 2


def test_a_bad_csv_row_is_named_and_nothing_is_stored(client, site_id):
    _setup(client, site_id)
    body = ("kind,floor,zone,x_m,y_m,range_m:A1,range_m:A2\n"
            "uwb_fingerprint,,west,,,3.0,4.0\n"
            "uwb_fingerprint,,north,,,3.0,4.0\n")
    r = client.post(f"/api/v1/sites/{site_id}/fingerprints", content=body, headers={"Content-Type": "text/csv"})
    assert r.status_code == 422
    assert r.json()["errors"] == [{"field": "row 3.zone", "message": "unknown zone 'north'"}]
    assert client.get(f"/api/v1/sites/{site_id}/fingerprints").json()["uwb_fingerprints"] == 0
    r = client.post(f"/api/v1/sites/{site_id}/fingerprints", content=b"just words\n",
                    headers={"Content-Type": "text/csv"})
    assert r.status_code == 400 and "cannot tell the format" in r.json()["detail"]


def test_export_of_an_unknown_site_or_format_is_a_4xx(client, site_id):
    _setup(client, site_id)
    assert client.get("/api/v1/sites/nowhere/fingerprints/export").status_code == 404
    r = client.get(f"/api/v1/sites/{site_id}/fingerprints/export", params={"format": "xlsx"})
    assert r.status_code == 422 and "format" in r.text
