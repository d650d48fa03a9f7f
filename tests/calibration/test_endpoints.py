"""Anchor self-calibration over real HTTP (CONTRACT §10): ranges in with strict validation,
a proposal out, apply it as a new deployment version, refuse stale proposals."""

from __future__ import annotations

import math

import pytest

from tests.calibration.factories import PINS, flat_site, moved, positions, range_lines, rough


def put(client, doc):
    r = client.put(f"/api/v1/sites/{doc['site']['id']}/deployment", json=doc)
    assert r.status_code == 200, r.text
    return r.json()


def post_ranges(client, site_id, ranges):
    return client.post(f"/api/v1/sites/{site_id}/anchor-ranges", json={"ranges": ranges})


def samples(client, site_id) -> int:
    return client.get(f"/api/v1/sites/{site_id}/anchor-ranges").json()["samples"]


@pytest.fixture
def site(client, site_id):
    """A flat deployed with rough anchor positions, and ranges measured between the true ones."""
    truth = flat_site(site_id)
    put(client, rough(truth))
    lines = range_lines(truth)
    r = post_ranges(client, site_id, lines)
    assert r.status_code == 202, r.text
    assert r.json() == {"accepted": len(lines)}
    return truth


def calibrate(client, site_id, **body):
    return client.post(f"/api/v1/sites/{site_id}/anchors/calibrate", json={"pinned": PINS, **body})


def test_ranges_are_stored_and_summarised(client, site, site_id):
    summary = client.get(f"/api/v1/sites/{site_id}/anchor-ranges").json()
    assert summary["site_id"] == site_id and summary["samples"] == len(range_lines(site))
    assert len(summary["pairs"]) == 120 and all(p["samples"] >= 3 for p in summary["pairs"])
    p1p2 = next(p for p in summary["pairs"] if (p["from"], p["to"]) == ("P1", "P2"))
    truth = positions(site)
    assert p1p2["median_m"] == pytest.approx(math.dist(truth["P1"], truth["P2"]), abs=0.05)
    assert client.delete(f"/api/v1/sites/{site_id}/anchor-ranges").status_code == 204
    assert samples(client, site_id) == 0


GOOD = {"from": "P1", "to": "P2", "distance_m": 6.3, "timestamp": 1765704000.0, "rx_power_dbm": -80.0,
        "fp_power_dbm": -82.0}


@pytest.mark.parametrize(
    ("bad", "field", "words"),
    [
        ({"distance_m": -0.5}, "ranges[1].distance_m", "greater than or equal to 0"),
        ({"distance_m": 1e6}, "ranges[1].distance_m", "LOCUS_MAX_DISTANCE_M"),
        ({"from": "ZZ"}, "ranges[1].from", "unknown anchor 'ZZ'"),
        ({"to": "ZZ"}, "ranges[1].to", "unknown anchor 'ZZ'"),
        ({"to": "P1"}, "ranges[1].to", "cannot range itself"),
        ({"colour": "red"}, "ranges[1].colour", "unknown field"),
        ({"timestamp": "yesterday"}, "ranges[1].timestamp", "ISO 8601"),
        ({"fp_power_dbm": 99.0}, "ranges[1].fp_power_dbm", "less than or equal to 30"),
        ({"distance_m": None}, "ranges[1].distance_m", "valid number"),
    ],
)
def test_a_bad_range_refuses_the_request_by_field(client, site, site_id, bad, field, words):
    before = samples(client, site_id)
    r = post_ranges(client, site_id, [GOOD, {**GOOD, **bad}, GOOD])
    assert r.status_code == 422, r.text
    assert any(e["field"] == field and words in e["message"] for e in r.json()["errors"]), r.json()
    assert samples(client, site_id) == before  # nothing of the request stored


def test_malformed_bodies_are_refused(client, site, site_id):
    before = samples(client, site_id)
    url = f"/api/v1/sites/{site_id}/anchor-ranges"
    nan = client.post(url, content=b'{"ranges": [{"from": "P1", "to": "P2", "distance_m": NaN}]}',
                      headers={"content-type": "application/json"})
    assert nan.status_code == 422 and nan.json()["errors"][0]["field"] == "ranges[0].distance_m"
    empty = post_ranges(client, site_id, [])
    assert empty.status_code == 422 and empty.json()["errors"][0]["field"] == "ranges"
    wrong = client.post(url, json=[GOOD])
    assert wrong.status_code == 422 and wrong.json()["errors"][0]["field"] == "body"
    garbled = client.post(url, content=b"{", headers={"content-type": "application/json"})
    assert garbled.status_code == 400
    assert client.post("/api/v1/sites/no-such-site/anchor-ranges", json={"ranges": [GOOD]}).status_code == 404
    assert samples(client, site_id) == before


def test_calibrate_answers_the_contracts_proposal(client, site, site_id):
    before = client.get(f"/api/v1/sites/{site_id}/deployment").json()
    r = calibrate(client, site_id)
    assert r.status_code == 200, r.text
    p = r.json()
    assert {"anchors", "links_rejected", "rmse_m"} <= set(p)
    truth = positions(site)
    assert {a["id"] for a in p["anchors"]} == set(truth) and p["anchors_unplaced"] == []
    for a in p["anchors"]:
        assert {"id", "x_m", "y_m", "z_m", "sigma_m"} <= set(a)
        err = math.dist((a["x_m"], a["y_m"], a["z_m"]), truth[a["id"]])
        assert err <= 3 * a["sigma_m"] + 1e-9 and err < 0.05, a
        assert a["status"] == ("pinned" if a["id"] in PINS else "placed")
    assert 0 < p["rmse_m"] < 0.03 and p["links_used"] == 120 - len(p["links_rejected"])
    assert all({"from", "to", "residual_m"} <= set(link) for link in p["links_rejected"])
    assert p["deployment_version"] == client.get(f"/api/v1/sites/{site_id}").json()["version"]
    assert isinstance(p["basis"], str) and len(p["basis"]) == 32
    # A proposal changes nothing by itself.
    assert client.get(f"/api/v1/sites/{site_id}/deployment").json() == before


def test_apply_writes_the_proposal_as_a_new_version(client, site, site_id):
    version = client.get(f"/api/v1/sites/{site_id}").json()["version"]
    proposal = calibrate(client, site_id).json()
    r = client.post(f"/api/v1/sites/{site_id}/anchors/calibrate/apply", json=proposal)
    assert r.status_code == 200, r.text
    result = r.json()
    assert result["changed"] is True and result["version"] == version + 1
    deployed = positions(client.get(f"/api/v1/sites/{site_id}/deployment").json())
    for a in proposal["anchors"]:
        assert deployed[a["id"]] == (a["x_m"], a["y_m"], a["z_m"])
    p2 = next(m for m in result["anchors"] if m["id"] == "P2")
    assert p2["to"] == list(deployed["P2"]) and p2["moved_m"] > 0
    # Applying the same proposal again (a retried request) changes nothing.
    again = client.post(f"/api/v1/sites/{site_id}/anchors/calibrate/apply", json=proposal)
    assert again.status_code == 200 and again.json()["changed"] is False
    assert again.json()["version"] == version + 1


def test_apply_takes_out_anchors_left_out_of_the_body(client, site, site_id):
    proposal = calibrate(client, site_id).json()
    before = positions(client.get(f"/api/v1/sites/{site_id}/deployment").json())
    proposal["anchors"] = [a for a in proposal["anchors"] if a["id"] != "S9"]
    assert client.post(f"/api/v1/sites/{site_id}/anchors/calibrate/apply", json=proposal).status_code == 200
    after = positions(client.get(f"/api/v1/sites/{site_id}/deployment").json())
    assert after["S9"] == before["S9"] and after["P2"] != before["P2"]


def test_a_stale_proposal_is_refused(client, site, site_id):
    proposal = calibrate(client, site_id).json()
    current = client.get(f"/api/v1/sites/{site_id}/deployment").json()
    put(client, moved(current, "S9", -0.2))  # someone moves S9 by hand meanwhile
    r = client.post(f"/api/v1/sites/{site_id}/anchors/calibrate/apply", json=proposal)
    assert r.status_code == 409 and r.json()["errors"][0]["field"] == "basis"
    after = positions(client.get(f"/api/v1/sites/{site_id}/deployment").json())
    assert after == positions(moved(current, "S9", -0.2))  # the hand edit stands


@pytest.mark.parametrize(
    ("mutate", "status", "field"),
    [
        (lambda p: p["anchors"][1].update(id="ZZ"), 422, "anchors[1].id"),
        (lambda p: p["anchors"].append(dict(p["anchors"][1])), 422, "anchors[1].id"),
        (lambda p: p["anchors"][1].update(x_m=500.0), 422, "anchors[1]"),  # off the floor: the deployment's rule
        (lambda p: p.pop("basis"), 422, "basis"),
        (lambda p: p.update(colour="red"), 422, "colour"),
    ],
)
def test_apply_refuses_a_bad_proposal_and_changes_nothing(client, site, site_id, mutate, status, field):
    proposal = calibrate(client, site_id).json()
    before = client.get(f"/api/v1/sites/{site_id}/deployment").json()
    mutate(proposal)
    r = client.post(f"/api/v1/sites/{site_id}/anchors/calibrate/apply", json=proposal)
    assert r.status_code == status, r.text
    assert any(e["field"] == field for e in r.json()["errors"]), r.json()
    assert client.get(f"/api/v1/sites/{site_id}/deployment").json() == before


@pytest.mark.parametrize(
    ("body", "field", "words"),
    [
        ({"pinned": ["P1", "ZZ", "P6"]}, "pinned[1]", "unknown anchor 'ZZ'"),
        ({"pinned": ["P1", "P1", "P6"]}, "pinned[1]", "pinned twice"),
        ({"pinned": ["P4"]}, "pinned", "too few pins"),
        ({"pinned": ["P4", "P6"]}, "pinned", "mirror image open"),
        ({"pinned": ["P4", {"id": "P6", "fix": "yz"}]}, "pinned", "mirror image open"),
        ({"pinned": [{"id": "P4", "fix": "north"}]}, "pinned[0].fix", "pattern"),
        ({"pinned": []}, "pinned", "at least 1"),
        ({"pinned": PINS, "anchors": ["ZZ"]}, "anchors[0]", "unknown anchor"),
        ({"pinned": PINS, "height_sigma_m": None}, "height_sigma_m", "not observable"),
        ({"pinned": PINS, "height_sigma_m": -1}, "height_sigma_m", "greater than 0"),
    ],
)
def test_calibrate_refuses_by_field(client, site, site_id, body, field, words):
    r = client.post(f"/api/v1/sites/{site_id}/anchors/calibrate", json=body)
    assert r.status_code == 422, r.text
    assert any(e["field"] == field and words in e["message"] for e in r.json()["errors"]), r.json()


def test_origin_axis_and_side(client, site, site_id):
    """P4 the origin, P6's y the x axis, P2's rough position the side."""
    body = {"pinned": ["P4", {"id": "P6", "fix": "yz"}, {"id": "P2", "fix": "side"}]}
    r = client.post(f"/api/v1/sites/{site_id}/anchors/calibrate", json=body)
    assert r.status_code == 200, r.text
    truth = positions(site)
    for a in r.json()["anchors"]:
        assert math.dist((a["x_m"], a["y_m"]), truth[a["id"]][:2]) < 0.05, a


def test_an_anchor_with_too_few_links_is_named(client, site_id):
    truth = flat_site(site_id)
    put(client, truth)
    lines = [line for line in range_lines(truth) if "S9" not in (line["from"], line["to"])
             or {line["from"], line["to"]} in ({"S9", "P2"}, {"S9", "P3"})]
    assert post_ranges(client, site_id, lines).status_code == 202
    r = calibrate(client, site_id)
    assert r.status_code == 422
    assert r.json()["errors"][0]["field"] == "ranges"
    assert "anchor 'S9' has 2 links (to 'P2', 'P3'), needs at least 3" in r.json()["detail"]
    # Leaving it out places the others.
    others = [a["id"] for a in truth["anchors"] if a["id"] != "S9"]
    ok = calibrate(client, site_id, anchors=others)
    assert ok.status_code == 200 and "S9" not in {a["id"] for a in ok.json()["anchors"]}


def test_calibrate_without_ranges_and_unknown_site(client, site_id):
    put(client, flat_site(site_id))
    r = calibrate(client, site_id)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "ranges"
    assert "POST them to" in r.json()["detail"]
    assert calibrate(client, "no-such-site").status_code == 404


def test_since_leaves_out_older_ranges(client, site, site_id):
    """Ranges from before the anchors were moved (older timestamps) are left out by since."""
    wrong = [{**line, "distance_m": line["distance_m"] + 0.7, "timestamp": 1_000_000.0}
             for line in range_lines(site, seed=9)[:300]]
    assert post_ranges(client, site_id, wrong).status_code == 202
    r = calibrate(client, site_id, since="2025-12-14T00:00:00Z")
    assert r.status_code == 200, r.text
    truth = positions(site)
    assert all(math.dist((a["x_m"], a["y_m"]), truth[a["id"]][:2]) < 0.05 for a in r.json()["anchors"])
    assert r.json()["samples_used"] == len(range_lines(site))


def test_openapi_lists_the_calibration_routes(client):
    paths = client.get("/openapi.json").json()["paths"]
    assert {"post", "get", "delete"} <= set(paths["/api/v1/sites/{site_id}/anchor-ranges"])
    assert "post" in paths["/api/v1/sites/{site_id}/anchors/calibrate"]
    assert "post" in paths["/api/v1/sites/{site_id}/anchors/calibrate/apply"]
    body = paths["/api/v1/sites/{site_id}/anchor-ranges"]["post"]["requestBody"]["content"]["application/json"]
    assert "from" in body["schema"]["properties"]["ranges"]["items"]["properties"]
