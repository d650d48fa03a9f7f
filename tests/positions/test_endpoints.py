"""Positions out: latest, paged history with cursors and time filters, CSV."""

from __future__ import annotations

import csv
import io

from tests.conftest import drain
from tests.factories import square_room_deployment, uwb_report


def seed_track(client, live_server, site_id, tag, n=25):
    doc = square_room_deployment(site_id)
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    # Posted newest first: history must still come back oldest first.
    body = [uwb_report(doc, tag, 1.0 + 0.3 * i, 2.0, timestamp=100.0 + i) for i in reversed(range(n))]
    assert client.post("/api/v1/measurements/uwb", json=body).status_code == 202
    drain(live_server)
    return doc


def test_paged_history_oldest_first(client, live_server, site_id):
    tag = f"{site_id}-p"
    seed_track(client, live_server, site_id, tag)
    seen, cursor = [], None
    while True:
        params = {"tag_id": tag, "limit": 10, **({"cursor": cursor} if cursor else {})}
        page = client.get("/api/v1/positions", params=params).json()
        seen += [p["timestamp"] for p in page["positions"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert seen == [100.0 + i for i in range(25)]
    latest = client.get(f"/api/v1/tags/{tag}/position").json()
    assert latest["timestamp"] == 124.0  # the newest, though it was computed first


def test_time_filters_and_csv(client, live_server, site_id):
    tag = f"{site_id}-c"
    seed_track(client, live_server, site_id, tag)
    r = client.get("/api/v1/positions", params={"tag_id": tag, "from": 110, "to": "1970-01-01T00:01:55Z"},
                   headers={"accept": "text/csv"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [float(row["timestamp"]) for row in rows] == [110.0 + i for i in range(6)]
    assert rows[0]["anchors_used"] == "A1;A2;A3;A4" and rows[0]["method"] == "uwb"


def test_site_latest_and_errors(client, live_server, site_id):
    tag = f"{site_id}-l"
    seed_track(client, live_server, site_id, tag, n=3)
    latest = client.get(f"/api/v1/sites/{site_id}/positions/latest").json()["positions"]
    assert [p["tag_id"] for p in latest] == [tag]
    assert client.get("/api/v1/tags/nobody/position").status_code == 404
    assert client.get("/api/v1/sites/nowhere/positions/latest").status_code == 404
    bad = client.get("/api/v1/positions", params={"cursor": "!!!"})
    assert bad.status_code == 422 and "cursor" in bad.json()["detail"]
    assert client.get("/api/v1/positions", params={"limit": 0}).status_code == 422
    assert client.get("/api/v1/positions", params={"from": "last week"}).status_code == 422


def test_quality_on_request(client, live_server, site_id):
    tag = f"{site_id}-q"
    seed_track(client, live_server, site_id, tag, n=2)
    plain = client.get("/api/v1/positions", params={"tag_id": tag}).json()["positions"][0]
    assert "quality" not in plain  # CONTRACT §4's shape by default
    rich = client.get("/api/v1/positions", params={"tag_id": tag, "quality": "true"}).json()["positions"][0]
    q = rich["quality"]
    cov = q["covariance_m2"]
    assert len(cov) == 2 and cov[0][1] == cov[1][0] and cov[0][0] > 0
    assert abs((cov[0][0] + cov[1][1]) ** 0.5 - rich["accuracy_m"]) < 1e-3  # accuracy_m is its DRMS
    assert q["gdop"] > 0 and q["tracked"] is True


def test_zone_occupancy_follows_the_zone_events(client, live_server, site_id):
    import time

    from tests.conftest import drain
    from tests.factories import uwb_report

    doc = square_room_deployment(site_id, tag_ids=(f"{site_id}-a", f"{site_id}-b", f"{site_id}-old"))
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    now = time.time()
    body = [uwb_report(doc, f"{site_id}-a", 2.0, 5.0, timestamp=now - 2 + 0.5 * k) for k in range(4)]
    body += [uwb_report(doc, f"{site_id}-b", 8.0, 5.0, timestamp=now - 2 + 0.5 * k) for k in range(4)]
    body += [uwb_report(doc, f"{site_id}-b", 8.0, 5.0, timestamp=now - 2 + 0.5 * k) for k in range(4, 5)]
    body += [uwb_report(doc, f"{site_id}-old", 2.0, 5.0, timestamp=now - 3600 + k) for k in range(3)]
    assert client.post("/api/v1/measurements/uwb", json=sorted(body, key=lambda r: r["timestamp"])).status_code == 202
    drain(live_server)
    occupancy = client.get(f"/api/v1/sites/{site_id}/occupancy").json()
    zones = {z["zone_id"]: (z["count"], z["tags"]) for z in occupancy["zones"]}
    assert zones == {"west": (1, [f"{site_id}-a"]), "east": (1, [f"{site_id}-b"])}  # the hour-old tag is not counted
    assert client.get("/api/v1/sites/no-such-site/occupancy").status_code == 404
    bad = client.put(f"/api/v1/sites/{site_id}/settings", json={"zone_dwell_s": -1})
    assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == "zone_dwell_s"
