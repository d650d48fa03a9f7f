"""Model versions (issue 12 item 3): every fit recorded with its figures, one live, an
earlier one restorable over REST and ``locus model``; on SQLite and PostgreSQL."""

from __future__ import annotations

import json
import time

import httpx
import pytest

from app.locating.training import TrainedModels
from app.storage.db import Database, migrate_to_head
from app.training import versions
from tests.conftest import make_key, wait_models_ready
from tests.factories import square_room_deployment


def _fingerprints(doc: dict, points) -> str:
    lines = [{"kind": "wifi_fingerprint", "floor": "f0", "x_m": float(x), "y_m": float(y),
              "rss": {ap["bssid"]: round(-40.0 - 3.0 * abs(ap["x_m"] - x) - 3.0 * abs(ap["y_m"] - y), 1)
                      for ap in doc["wifi_aps"]}} for x, y in points]
    return "\n".join(json.dumps(line) for line in lines)


def _survey(client, site_id: str, doc: dict, points) -> None:
    r = client.post(f"/api/v1/sites/{site_id}/fingerprints", content=_fingerprints(doc, points),
                    headers={"content-type": "application/x-ndjson"})
    assert r.status_code == 200, r.text


def _serving(client, site_id: str, *, wifi_lines: int) -> dict:
    """The model status once models fitted on ``wifi_lines`` WiFi lines serve."""
    return wait_models_ready(client, site_id, until=lambda s: s["survey_lines"]["wifi"] == wifi_lines)


GRID = [(x / 2, y / 2) for x in range(2, 20) for y in range(2, 20)]  # 324 points, 0.5 m apart


def test_every_fit_is_a_version_and_an_earlier_one_can_be_restored(client, site_id, live_server, capsys):
    from app.cli import main

    doc = square_room_deployment(site_id)
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    _survey(client, site_id, doc, GRID[::2])
    first = _serving(client, site_id, wifi_lines=162)
    _survey(client, site_id, doc, GRID[1::2])
    second = _serving(client, site_id, wifi_lines=324)
    assert second["model_version"] > first["model_version"] >= 1

    listed = client.get(f"/api/v1/sites/{site_id}/models/versions").json()
    assert [v["number"] for v in listed] == sorted((v["number"] for v in listed), reverse=True)
    assert [v["number"] for v in listed if v["live"]] == [second["model_version"]]
    old = next(v for v in listed if v["number"] == first["model_version"])
    assert old["survey_lines"]["wifi"] == 162 and old["restorable"] and not old["live"]
    # The WiFi kNN's grouped cross-validation, recorded with the fit.
    assert old["figures"]["wifi"]["selection"]["n_scans"] == 162
    assert old["figures"]["wifi"]["selection"]["mde_m"] > 0

    a, b = first["model_version"], second["model_version"]
    diff = client.get(f"/api/v1/sites/{site_id}/models/compare", params={"a": a, "b": b}).json()
    scans = next(f for f in diff["figures"] if f["figure"] == "wifi.selection.n_scans")
    assert (scans["a"], scans["b"], scans["change"]) == (162, 324, 162)

    key = ["--key", live_server.admin_key] if live_server.admin_key else []
    assert main(["model", "restore", site_id, str(a), "--url", live_server.base_url, *key]) == 0
    assert f"model version {a} is live again" in capsys.readouterr().out
    # Served at once, on the 162 lines it was fitted on, although the survey now holds 324.
    restored = client.get(f"/api/v1/sites/{site_id}/models").json()
    assert restored["model_version"] == a and restored["survey_lines"]["wifi"] == 162
    assert restored["status"] == "ready"
    time.sleep(1.5)  # past the cache's recheck: no fit replaces a restored version unasked
    assert client.get(f"/api/v1/sites/{site_id}/models").json()["model_version"] == a
    live = [v["number"] for v in client.get(f"/api/v1/sites/{site_id}/models/versions").json() if v["live"]]
    assert live == [a]

    assert main(["model", "versions", site_id, "--url", live_server.base_url, *key]) == 0
    out = capsys.readouterr().out
    assert f"* v{a} " in out and f"  v{b} " in out and "162 wifi" in out
    assert main(["model", "compare", site_id, str(a), str(b), "--url", live_server.base_url, *key]) == 0
    assert "wifi.selection.n_scans" in capsys.readouterr().out

    # The next survey change fits anew, and that fit goes live.
    _survey(client, site_id, doc, [(5.25, 5.25)])
    third = _serving(client, site_id, wifi_lines=325)
    assert third["model_version"] > b


def test_a_restore_that_cannot_serve_is_refused_and_a_read_key_cannot_restore(client, site_id, live_server):
    doc = square_room_deployment(site_id)
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    _survey(client, site_id, doc, GRID)
    number = _serving(client, site_id, wifi_lines=324)["model_version"]
    base = f"/api/v1/sites/{site_id}/models/versions"
    assert client.post(f"{base}/999/restore").status_code == 404
    assert client.get(f"{base}/999").status_code == 404
    assert client.get(f"{base}/{number}").json()["live"] is True
    assert client.get("/api/v1/sites/no-such-site/models/versions").status_code == 404
    if live_server.admin_key:
        read = make_key(live_server.database_url, scope="read")
        with httpx.Client(base_url=live_server.base_url, headers={"Authorization": f"Bearer {read}"}) as reader:
            assert reader.get(base).status_code == 200
            assert reader.post(f"{base}/{number}/restore").status_code == 403
    # Move an anchor: the fit no longer describes the site's geometry.
    moved = json.loads(json.dumps(doc))
    moved["anchors"][0]["x_m"] += 1.0
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=moved).status_code == 200
    refused = client.post(f"{base}/{number}/restore")
    assert refused.status_code == 409 and "anchor layout" in refused.json()["detail"]


def _trained(site_version: int, lines: int) -> TrainedModels:
    return TrainedModels(site_version=site_version, geometry_key=("g",), estimators={}, window_svm=None,
                         selection_tau=None, survey_lines={"wifi": lines, "uwb": 0}, methods=frozenset({"auto"}),
                         fitted_at=time.time())


def test_only_the_newest_versions_keep_their_models_and_one_fit_per_site_version(fresh_database_url):
    from app.deployment import repository as deployment_repository
    from app.storage.models import Site

    db = Database(fresh_database_url)
    try:
        migrate_to_head(db.engine)
        with db.unit_of_work() as session:
            session.add(Site(id="s", name="s", version=1))
        numbers = []
        for k in range(versions.KEEP_MODELS + 3):
            with db.unit_of_work() as session:
                numbers.append(versions.record(session, "s", _trained(k + 1, k)))
                # Another process fitting the same site version records nothing new.
                assert versions.record(session, "s", _trained(k + 1, k)) == numbers[-1]
                deployment_repository.bump_version(session, "s")
        assert numbers == list(range(1, versions.KEEP_MODELS + 4))
        with db.unit_of_work() as session:
            rows = versions.list_versions(session, "s")
            assert [r["number"] for r in rows if r["restorable"]] == numbers[::-1][:versions.KEEP_MODELS]
            assert [r["number"] for r in rows if r["live"]] == [numbers[-1]]
            assert versions.load(session, "s", numbers[-1]).survey_lines["wifi"] == len(numbers) - 1
            assert versions.load(session, "s", 1) is None
            with pytest.raises(Exception, match="newest"):
                versions.restore(session, "s", 1, versions.geometry_digest(("g",)))
    finally:
        db.dispose()
