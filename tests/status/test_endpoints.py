"""A site's status (issue 13 item 6's figures): anchors heard, rates, clients, models."""

from __future__ import annotations

import json

from websockets.sync.client import connect

from tests.conftest import drain
from tests.factories import ranges_for, square_room_deployment


def test_the_status_names_the_silent_anchor_and_counts_what_came_in(client, site_id, live_server, capsys):
    from app.cli import main

    doc = square_room_deployment(site_id)
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    tag = doc["tags"][0]["id"]
    reports = [{"tag_id": tag, "site_id": site_id, "timestamp": 1_700_000_000.0 + i,
                "ranges": [r for r in ranges_for(doc, 2.0 + i % 5, 3.0) if r["anchor_id"] != "A4"]}
               for i in range(12)]
    token = f"&token={live_server.admin_key}" if live_server.admin_key else ""
    with connect(f"{live_server.ws_url}/api/v1/stream?site_id={site_id}{token}") as ws:
        json.loads(ws.recv(timeout=5))
        assert client.post("/api/v1/measurements/uwb", json=reports).status_code == 202
        drain(live_server)
        status = client.get(f"/api/v1/sites/{site_id}/status").json()
        assert status["websocket_clients"] >= 1
    anchors = {a["id"]: a for a in status["anchors"]}
    assert anchors["A4"]["health"] == "silent" and anchors["A4"]["last_range_at"] is None
    assert status["anchors_silent"] == ["A4"]
    for anchor_id in ("A1", "A2", "A3"):
        assert anchors[anchor_id]["health"] == "ok" and anchors[anchor_id]["ranges_in_window"] == 12
    assert anchors["A1"]["median_distance_m"] > 0
    assert status["ingestion"]["uwb_reports_per_s"] == round(12 / 60, 2)
    assert sum(status["fixes"]["by_method"].values()) == 12 and status["fixes"]["last_fix_at"]
    assert status["models"]["site_id"] == site_id
    # A shorter window is a different rate; a bad one is refused by name.
    assert client.get(f"/api/v1/sites/{site_id}/status", params={"window_s": 30}).json()["ingestion"][
        "uwb_reports_per_s"] == round(12 / 30, 2)
    bad = client.get(f"/api/v1/sites/{site_id}/status", params={"window_s": 0})
    assert bad.status_code == 422 and "window_s" in bad.text
    assert client.get("/api/v1/sites/nowhere/status").status_code == 404
    key = ["--key", live_server.admin_key] if live_server.admin_key else []
    assert main(["status", site_id, "--url", live_server.base_url, *key]) == 0
    out = capsys.readouterr().out
    assert "A4" in out and "silent" in out and "reports/s" in out
