"""Survey upload over real HTTP: both distance-report forms, all-or-nothing validation."""

from __future__ import annotations

import json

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
    assert "[1].ranges[4].anchor_id" in r.text and "A99" in r.text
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
