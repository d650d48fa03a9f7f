"""Deployment REST over real HTTP: import/export, item CRUD, validation that names the problem."""

from __future__ import annotations

import copy

import pytest

from tests.factories import png_floorplan, square_room_deployment


def put(client, doc):
    return client.put(f"/api/v1/sites/{doc['site']['id']}/deployment", json=doc)


def test_import_then_export_round_trips_and_is_idempotent(client, site_id):
    doc = square_room_deployment(site_id)
    first = put(client, doc)
    assert first.status_code == 200, first.text
    assert first.json()["changed"] is True
    second = put(client, doc)
    assert second.json()["changed"] is False
    assert second.json()["version"] == first.json()["version"]
    exported = client.get(f"/api/v1/sites/{site_id}/deployment").json()
    assert put(client, exported).json()["changed"] is False
    assert [a["id"] for a in exported["anchors"]] == ["A1", "A2", "A3", "A4"]
    assert exported["floors"][0]["walls"][0]["from"] == [5.0, 0.0]
    zones = {z["id"]: z for z in exported["zones"]}
    assert zones["west"]["los_set"] == ["A1", "A4", "A2"]
    assert {s["id"] for s in client.get("/api/v1/sites").json()} >= {site_id}


def test_unknown_field_is_refused_by_name(client, site_id):
    doc = square_room_deployment(site_id)
    doc["anchors"][1]["colour"] = "red"
    r = put(client, doc)
    assert r.status_code == 422
    assert "anchors[1].colour" in r.json()["detail"] and "unknown field" in r.json()["detail"]
    assert client.get(f"/api/v1/sites/{site_id}").status_code == 404  # nothing stored


def test_unknown_anchor_in_los_set(client, site_id):
    doc = square_room_deployment(site_id)
    doc["zones"][1]["los_set"] = ["A2", "A9", "A1"]
    r = put(client, doc)
    assert r.status_code == 422
    assert r.json()["errors"][0]["field"] == "zones[1].los_set[1]"
    assert "A9" in r.json()["detail"]


def test_duplicate_ids_and_indexes(client, site_id):
    doc = square_room_deployment(site_id)
    doc["anchors"][2]["id"] = "A1"
    doc["anchors"][3]["index"] = 0
    r = put(client, doc)
    assert r.status_code == 422
    fields = {e["field"] for e in r.json()["errors"]}
    assert {"anchors[2].id", "anchors[3].index"} <= fields


def test_polygon_needs_three_points(client, site_id):
    doc = square_room_deployment(site_id)
    doc["zones"][0]["polygon"] = [[0, 0], [1, 1]]
    r = put(client, doc)
    assert r.status_code == 422 and "zones[0].polygon" in r.json()["detail"]


def test_anchor_outside_every_floor(client, site_id):
    doc = square_room_deployment(site_id)
    doc["anchors"][0]["x_m"] = 40.0
    r = put(client, doc)
    assert r.status_code == 422
    assert r.json()["errors"][0]["field"] == "anchors[0]" and "outside" in r.json()["detail"]


def test_unknown_floor_reference(client, site_id):
    doc = square_room_deployment(site_id)
    doc["zones"][0]["floor"] = "f9"
    r = put(client, doc)
    assert r.status_code == 422 and "zones[0].floor" in r.json()["detail"]


def test_site_in_path_must_match_document(client, site_id):
    doc = square_room_deployment(site_id)
    r = client.put("/api/v1/sites/other-site/deployment", json=doc)
    assert r.status_code == 422 and "site.id" in r.json()["detail"]


def test_item_crud_goes_through_whole_document_validation(client, site_id):
    assert put(client, square_room_deployment(site_id)).status_code == 200
    base = f"/api/v1/sites/{site_id}"
    new_anchor = {"id": "A5", "index": 4, "floor": "f0", "x_m": 5.0, "y_m": 5.0, "z_m": 2.5, "role": "secondary"}
    created = client.post(f"{base}/anchors", json=new_anchor)
    assert created.status_code == 201, created.text
    assert client.get(f"{base}/anchors/A5").json()["role"] == "secondary"
    assert client.post(f"{base}/anchors", json=new_anchor).status_code == 409
    clash = client.put(f"{base}/anchors/A5", json={**new_anchor, "index": 0})
    assert clash.status_code == 422 and "index" in clash.json()["detail"]
    moved = client.put(f"{base}/anchors/A5", json={**new_anchor, "x_m": 6.0})
    assert moved.status_code == 200 and moved.json()["x_m"] == 6.0
    # A1 is in a LOS-set: deleting it would leave a dangling reference.
    refused = client.delete(f"{base}/anchors/A1")
    assert refused.status_code == 422 and "A1" in refused.json()["detail"]
    assert client.delete(f"{base}/anchors/A5").status_code == 204
    assert client.get(f"{base}/anchors/A5").status_code == 404
    assert [z["id"] for z in client.get(f"{base}/zones").json()] == ["east", "west"]
    assert client.get(f"{base}/gadgets").status_code == 404


def test_swapping_anchor_indexes_in_one_import(client, site_id):
    doc = square_room_deployment(site_id)
    assert put(client, doc).status_code == 200
    swapped = copy.deepcopy(doc)
    swapped["anchors"][0]["index"], swapped["anchors"][1]["index"] = 1, 0
    r = put(client, swapped)
    assert r.status_code == 200, r.text
    indexes = {a["id"]: a["index"] for a in client.get(f"/api/v1/sites/{site_id}/anchors").json()}
    assert indexes["A1"] == 1 and indexes["A2"] == 0


def test_sites_create_rename_delete(client, site_id):
    assert client.post("/api/v1/sites", json={"id": site_id, "name": "New"}).status_code == 201
    assert client.post("/api/v1/sites", json={"id": site_id, "name": "New"}).status_code == 409
    assert client.patch(f"/api/v1/sites/{site_id}", json={"name": "Renamed"}).json()["changed"] is True
    assert client.get(f"/api/v1/sites/{site_id}").json()["name"] == "Renamed"
    assert client.delete(f"/api/v1/sites/{site_id}").status_code == 204
    assert client.get(f"/api/v1/sites/{site_id}").status_code == 404
    assert client.delete(f"/api/v1/sites/{site_id}").status_code == 404


def test_floorplan_upload_and_download(client, site_id):
    assert put(client, square_room_deployment(site_id)).status_code == 200
    url = f"/api/v1/sites/{site_id}/floors/f0/floorplan"
    assert client.get(url).status_code == 404
    png = png_floorplan(40, 20)
    assert client.put(url, content=png, headers={"content-type": "image/png"}).status_code == 204
    got = client.get(url)
    assert got.status_code == 200 and got.content == png and got.headers["content-type"] == "image/png"
    exported = client.get(f"/api/v1/sites/{site_id}/deployment").json()
    assert exported["floors"][0]["floorplan"]["image"] == "f0.png"  # so clients know to fetch it
    refused = client.put(url, content=b"hello", headers={"content-type": "text/plain"})
    assert refused.status_code == 415
    assert client.put(f"/api/v1/sites/{site_id}/floors/f9/floorplan", content=png,
                      headers={"content-type": "image/png"}).status_code == 404


def test_floorplan_needs_a_size(client, site_id):
    doc = square_room_deployment(site_id)
    del doc["floors"][0]["floorplan"]
    doc["anchors"] = doc["anchors"][:0]
    doc["zones"] = []
    assert put(client, doc).status_code == 200
    r = client.put(f"/api/v1/sites/{site_id}/floors/f0/floorplan", content=png_floorplan(4, 4),
                   headers={"content-type": "image/png"})
    assert r.status_code == 422 and "width_m" in r.json()["detail"]


def test_site_settings_choose_the_method_per_site(client, live_server, site_id):
    from tests.conftest import drain
    from tests.factories import uwb_report

    doc = square_room_deployment(site_id)
    assert put(client, doc).status_code == 200
    url = f"/api/v1/sites/{site_id}/settings"
    assert client.get(url).json() == {"method": None, "effective_method": "auto", "nlos_classifier": None,
                                      "effective_nlos_classifier": "rule", "zone_margin_m": None,
                                      "effective_zone_margin_m": 0.3, "zone_dwell_s": None,
                                      "effective_zone_dwell_s": 1.0, "faul_online_updates": None,
                                      "effective_faul_online_updates": False, "faul_online_max_per_zone": None,
                                      "effective_faul_online_max_per_zone": 2000}
    bad = client.put(url, json={"method": "telepathy"})
    assert bad.status_code == 422 and "telepathy" in bad.json()["detail"]
    assert client.put(url, json={"method": "lss"}).json()["effective_method"] == "lss"
    tag = doc["tags"][0]["id"]
    client.post("/api/v1/measurements/uwb", json=uwb_report(doc, tag, 3.0, 3.0, timestamp=5.0))
    drain(live_server)
    assert client.get(f"/api/v1/tags/{tag}/position").json()["method"] == "lss"
    assert client.put(url, json={"method": None}).json()["effective_method"] == "auto"


def test_site_settings_choose_the_nlos_classifier_per_site(client, site_id):
    doc = square_room_deployment(site_id)
    assert put(client, doc).status_code == 200
    url = f"/api/v1/sites/{site_id}/settings"
    bad = client.put(url, json={"nlos_classifier": "tea-leaves"})
    assert bad.status_code == 422 and "nlos_classifier" in bad.json()["detail"] and "tea-leaves" in bad.json()["detail"]
    assert client.get(url).json()["nlos_classifier"] is None  # nothing stored
    body = client.put(url, json={"method": "filtered_lss", "nlos_classifier": "window_svm"}).json()
    assert {k: v for k, v in body.items() if "zone" not in k and "faul_online" not in k} == {
        "method": "filtered_lss", "effective_method": "filtered_lss", "nlos_classifier": "window_svm",
        "effective_nlos_classifier": "window_svm"}
    assert client.get(url).json() == body
    # A PUT replaces the settings: what it leaves out goes back to the server's.
    assert client.put(url, json={"method": "lss"}).json()["effective_nlos_classifier"] == "rule"


def test_etag_and_if_match_keep_two_editors_from_losing_an_edit(client, site_id):
    from concurrent.futures import ThreadPoolExecutor

    assert put(client, square_room_deployment(site_id)).status_code == 200
    base = f"/api/v1/sites/{site_id}"
    got = client.get(f"{base}/deployment")
    etag = got.headers["etag"]
    assert etag == f'"{client.get(base).json()["version"]}"'
    assert client.get(f"{base}/anchors/A1").headers["etag"] == etag
    anchor = client.get(f"{base}/anchors/A1").json()

    # Two operators read the same version and both save: one wins, the other is told.
    def save(x_m):
        return client.put(f"{base}/anchors/A1", json={**anchor, "x_m": x_m}, headers={"If-Match": etag})

    with ThreadPoolExecutor(2) as pool:
        answers = list(pool.map(save, [0.3, 0.4]))
    assert sorted(a.status_code for a in answers) == [200, 412]
    winner = next(a for a in answers if a.status_code == 200)
    loser = next(a for a in answers if a.status_code == 412)
    assert winner.headers["etag"] != etag and "reload" in loser.json()["detail"]
    assert loser.json()["errors"][0]["field"] == "if-match"
    assert client.get(f"{base}/anchors/A1").json()["x_m"] == winner.json()["x_m"]

    fresh = winner.headers["etag"]
    stale = client.delete(f"{base}/anchors/A2", headers={"If-Match": etag})
    assert stale.status_code == 412 and client.get(f"{base}/anchors/A2").status_code == 200
    assert client.put(f"{base}/deployment", json=square_room_deployment(site_id),
                      headers={"If-Match": '"nonsense"'}).status_code == 412
    assert client.put(f"{base}/settings", json={"method": "uwb"}, headers={"If-Match": etag}).status_code == 412
    ok = client.put(f"{base}/settings", json={"method": "uwb"}, headers={"If-Match": fresh})
    assert ok.status_code == 200 and ok.headers["etag"] != fresh
    assert client.put(f"{base}/settings", json={"method": "uwb"}, headers={"If-Match": "*"}).status_code == 200


def test_sites_listing_says_when_each_site_last_had_a_fix(client, live_server, site_id):
    """``last_fix_at`` (the newest fix's time, null without fixes) lets the dashboard open the
    site in use rather than the alphabetically first."""
    from tests.conftest import drain
    from tests.factories import uwb_report

    idle = f"{site_id}-idle"
    docs = {sid: square_room_deployment(sid, tag_ids=[f"{sid}-t"]) for sid in (site_id, idle)}
    for doc in docs.values():
        assert put(client, doc).status_code == 200
    report = uwb_report(docs[site_id], f"{site_id}-t", 3.0, 4.0, timestamp=1765704000.5)
    assert client.post("/api/v1/measurements/uwb", json=report).status_code == 202
    drain(live_server)
    sites = {s["id"]: s for s in client.get("/api/v1/sites").json()}
    assert sites[site_id]["last_fix_at"] == pytest.approx(1765704000.5)
    assert sites[idle]["last_fix_at"] is None
    assert client.get(f"/api/v1/sites/{site_id}").json()["last_fix_at"] == pytest.approx(1765704000.5)
    assert client.get(f"/api/v1/sites/{idle}").json()["last_fix_at"] is None
