"""Keys and scopes (CONTRACT §7) over real HTTP and a real websocket, on SQLite and PostgreSQL."""

from __future__ import annotations

import json
import time

import httpx
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from app.cli import main
from tests.conftest import ServerProcess, drain, make_key, start_server
from tests.factories import square_room_deployment, uwb_report


def bearer(key: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"} if key else {}


@pytest.fixture
def two_sites(client, site_id):
    """Two sites with a tag each and a fix for the first site's tag."""
    docs = {}
    for sid in (site_id, f"{site_id}-b"):
        docs[sid] = square_room_deployment(sid)
        assert client.put(f"/api/v1/sites/{sid}/deployment", json=docs[sid]).status_code == 200
    return docs


def test_cli_keys_print_the_secret_once_and_store_only_a_hash(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'keys.db'}"
    assert main(["auth", "create-key", "--name", "gw-1", "--scope", "ingest", "--site", "flat",
                 "--database-url", url]) == 0
    out = capsys.readouterr().out
    secret = out.strip()
    assert out == secret + "\n" and secret.startswith("locus_") and len(secret) >= 40  # the secret alone
    assert main(["auth", "list", "--json", "--database-url", url]) == 0
    listing = json.loads(capsys.readouterr().out)
    assert [(k["name"], k["scope"], k["site_id"], k["revoked_at"]) for k in listing] == [("gw-1", "ingest", "flat", None)]
    assert secret[:12] == listing[0]["prefix"] and secret not in json.dumps(listing)
    assert secret not in (tmp_path / "keys.db").read_bytes().decode("latin-1")  # only its hash is kept
    assert main(["auth", "create-key", "--name", "gw-1", "--scope", "read", "--database-url", url]) == 2
    assert "exists already" in capsys.readouterr().err
    assert main(["auth", "create-key", "--name", "bad name", "--scope", "read", "--database-url", url]) == 2
    assert "name" in capsys.readouterr().err
    assert main(["auth", "revoke", "gw-1", "--database-url", url]) == 0
    assert main(["auth", "revoke", "nope", "--database-url", url]) == 2
    capsys.readouterr()
    assert main(["auth", "list", "--database-url", url]) == 0
    table = capsys.readouterr().out
    assert "gw-1" in table and "ingest" in table and "flat" in table and secret not in table


def test_missing_unknown_and_malformed_keys_get_401(live_server):
    url = f"{live_server.base_url}/api/v1/sites"
    missing = httpx.get(url)
    assert missing.status_code == 401 and missing.headers["www-authenticate"].startswith("Bearer")
    assert missing.json()["errors"][0]["field"] == "authorization"
    unknown = httpx.get(url, headers=bearer("locus_" + "x" * 43))
    assert unknown.status_code == 401 and 'error="invalid_token"' in unknown.headers["www-authenticate"]
    basic = httpx.get(url, headers={"Authorization": "Basic dXNlcjpwdw=="})
    assert basic.status_code == 401 and "Bearer" in basic.json()["detail"]
    # Health and readiness stay open for probes; the dashboard page loads and asks for a key.
    assert httpx.get(f"{live_server.base_url}/api/v1/health").json()["auth"] == "on"
    assert httpx.get(f"{live_server.base_url}/").status_code == 200


def test_scopes_include_lower_ones(live_server, two_sites, site_id):
    doc = two_sites[site_id]
    base = live_server.base_url
    report = uwb_report(doc, f"{site_id}-t1", 3.0, 4.0, timestamp=100.0)
    keys = {scope: live_server.key(scope) for scope in ("ingest", "read", "admin")}
    expected = {  # (post a report, read positions, edit the deployment)
        "ingest": (202, 403, 403),
        "read": (202, 200, 403),
        "admin": (202, 200, 200),
    }
    for scope, (post, read, edit) in expected.items():
        h = bearer(keys[scope])
        assert httpx.post(f"{base}/api/v1/measurements/uwb", json=report, headers=h).status_code == post, scope
        assert httpx.get(f"{base}/api/v1/positions", params={"site_id": site_id}, headers=h).status_code == read, scope
        r = httpx.put(f"{base}/api/v1/sites/{site_id}/deployment", json=doc, headers=h)
        assert r.status_code == edit, scope
        if edit == 403:
            assert "admin" in r.json()["detail"]
    denied = httpx.delete(f"{base}/api/v1/sites/{site_id}", headers=bearer(keys["read"]))
    assert denied.status_code == 403
    assert httpx.get(f"{base}/api/v1/sites/{site_id}", headers=bearer(keys["read"])).status_code == 200


def test_a_key_bound_to_a_site_works_on_that_site_only(live_server, two_sites, site_id):
    base = live_server.base_url
    other = f"{site_id}-b"
    ingest = bearer(live_server.key("ingest", site_id=site_id))
    mine = uwb_report(two_sites[site_id], f"{site_id}-t1", 3.0, 4.0, timestamp=200.0)
    theirs = uwb_report(two_sites[other], f"{other}-t1", 3.0, 4.0, timestamp=200.0)
    refused = httpx.post(f"{base}/api/v1/measurements/uwb", json=[mine, theirs], headers=ingest)
    assert refused.status_code == 403 and refused.json()["errors"][0]["field"] == "[1].site_id"
    assert httpx.post(f"{base}/api/v1/measurements/uwb", json=mine, headers=ingest).status_code == 202
    admin = live_server.headers
    assert httpx.post(f"{base}/api/v1/measurements/uwb", json=theirs, headers=admin).status_code == 202
    drain(live_server)
    positions = httpx.get(f"{base}/api/v1/positions", params={"tag_id": f"{other}-t1"}, headers=admin).json()
    assert len(positions["positions"]) == 1  # only the admin's post of the other site's report was stored

    read = bearer(live_server.key("read", site_id=site_id))
    assert [s["id"] for s in httpx.get(f"{base}/api/v1/sites", headers=read).json()] == [site_id]
    assert httpx.get(f"{base}/api/v1/sites/{other}/deployment", headers=read).status_code == 403
    assert httpx.get(f"{base}/api/v1/positions", params={"site_id": other}, headers=read).status_code == 403
    everything = httpx.get(f"{base}/api/v1/positions", headers=read).json()["positions"]
    assert everything and {p["site_id"] for p in everything} == {site_id}
    assert httpx.get(f"{base}/api/v1/tags/{other}-t1/position", headers=read).status_code == 403
    assert httpx.get(f"{base}/api/v1/tags/{site_id}-t1/position", headers=read).status_code == 200

    site_admin = bearer(live_server.key("admin", site_id=site_id))
    made = httpx.post(f"{base}/api/v1/keys", json={"name": f"k-{site_id}", "scope": "read", "site_id": other},
                      headers=site_admin)
    assert made.status_code == 403
    made = httpx.post(f"{base}/api/v1/keys", json={"name": f"k-{site_id}", "scope": "read"}, headers=site_admin)
    assert made.status_code == 403  # a site's admin cannot make a key for every site
    listing = httpx.get(f"{base}/api/v1/keys", headers=site_admin).json()
    assert listing and {k["site_id"] for k in listing} == {site_id}


def test_admin_makes_and_revokes_keys_over_rest(client, live_server, site_id):
    made = client.post("/api/v1/keys", json={"name": f"svc-{site_id}", "scope": "read"})
    assert made.status_code == 201
    secret = made.json()["secret"]
    assert made.json()["prefix"] == secret[:12] and made.json()["scope"] == "read"
    assert httpx.get(f"{live_server.base_url}/api/v1/sites", headers=bearer(secret)).status_code == 200
    listed = [k for k in client.get("/api/v1/keys").json() if k["name"] == f"svc-{site_id}"]
    assert listed and "secret" not in listed[0]
    assert client.post("/api/v1/keys", json={"name": f"svc-{site_id}", "scope": "read"}).status_code == 409
    bad = client.post("/api/v1/keys", json={"name": f"x-{site_id}", "scope": "root"})
    assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == "scope"
    assert client.delete(f"/api/v1/keys/svc-{site_id}").status_code == 204
    assert httpx.get(f"{live_server.base_url}/api/v1/sites", headers=bearer(secret)).status_code == 401
    assert client.delete("/api/v1/keys/never-made").status_code == 404


def test_writes_must_be_json(client, site_id):
    """A foreign page can send text/plain or a form without asking first: both are refused."""
    body = json.dumps({"tag_id": "t", "site_id": site_id, "ranges": [{"anchor_id": "A1", "distance_m": 1.0}]})
    for content_type in ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data; boundary=x"):
        r = client.post("/api/v1/measurements/uwb", content=body, headers={"content-type": content_type})
        assert r.status_code == 415 and r.json()["errors"][0]["field"] == "content-type", content_type
    r = client.put(f"/api/v1/sites/{site_id}/deployment", content=json.dumps(square_room_deployment(site_id)),
                   headers={"content-type": "text/plain"})
    assert r.status_code == 415
    assert client.get(f"/api/v1/sites/{site_id}").status_code == 404  # nothing stored


def receive_close(ws) -> tuple[int, str]:
    with pytest.raises(ConnectionClosed) as closed:
        while True:
            ws.recv(timeout=10)
    return closed.value.rcvd.code, closed.value.rcvd.reason


def test_websocket_needs_a_read_key(live_server, two_sites, site_id):
    stream = f"{live_server.ws_url}/api/v1/stream"
    with connect(f"{stream}?site_id={site_id}&token=locus_wrong") as ws:
        assert receive_close(ws)[0] == 4401
    with connect(f"{stream}?token={live_server.key('ingest')}") as ws:
        code, reason = receive_close(ws)
        assert code == 4403 and "read" in reason
    with connect(f"{stream}?site_id={site_id}") as ws:
        ws.send(json.dumps({"type": "auth", "token": live_server.key("read")}))
        hello = json.loads(ws.recv(timeout=5))
        assert hello["type"] == "hello" and hello["filters"]["site_id"] == site_id
        ws.send(json.dumps({"type": "ping"}))
        assert json.loads(ws.recv(timeout=5)) == {"type": "pong"}
    bound = live_server.key("read", site_id=site_id)
    with connect(f"{stream}?site_id={site_id}-b&token={bound}") as ws:
        assert receive_close(ws)[0] == 4403
    with connect(f"{stream}?token={bound}") as ws:  # no filter: the key's site
        assert json.loads(ws.recv(timeout=5))["filters"]["site_id"] == site_id


def test_websocket_without_a_key_is_closed_after_five_seconds(live_server):
    started = time.monotonic()
    with connect(f"{live_server.ws_url}/api/v1/stream") as ws:
        code, reason = receive_close(ws)
    assert code == 4401 and "token" in reason and time.monotonic() - started >= 4.5


def test_websocket_refuses_foreign_origins(live_server):
    stream = f"{live_server.ws_url}/api/v1/stream?token={live_server.admin_key}"
    with pytest.raises(InvalidStatus) as refused:
        connect(stream, origin="http://evil.example")
    assert refused.value.response.status_code == 403
    host = live_server.base_url.removeprefix("http://")
    with connect(stream, origin=f"http://{host}") as ws:  # the dashboard's own origin
        assert json.loads(ws.recv(timeout=5))["type"] == "hello"


def test_allowed_origins_setting(database_url):
    server, thread, live = start_server(database_url, allowed_origins="https://ops.example.com")
    try:
        stream = f"{live.ws_url}/api/v1/stream?token={live.admin_key}"
        with connect(stream, origin="https://ops.example.com") as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "hello"
        with pytest.raises(InvalidStatus):
            connect(stream, origin=live.base_url)  # listed origins only, once the setting is given
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_auth_off_opens_everything_and_says_so(database_url, site_id):
    server, thread, live = start_server(database_url, auth="off")
    try:
        assert httpx.get(f"{live.base_url}/api/v1/health").json()["auth"] == "off"
        me = httpx.get(f"{live.base_url}/api/v1/keys/me").json()
        assert me == {"name": None, "scope": "admin", "site_id": None, "auth": "off"}
        doc = square_room_deployment(site_id)
        assert httpx.put(f"{live.base_url}/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
        with connect(f"{live.ws_url}/api/v1/stream?site_id={site_id}") as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "hello"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_openapi_declares_the_bearer_scheme(client):
    schema = client.get("/openapi.json").json()
    assert schema["components"]["securitySchemes"]["ApiKey"] == {
        "type": "http", "scheme": "bearer", "description": schema["components"]["securitySchemes"]["ApiKey"]["description"]}
    post = schema["paths"]["/api/v1/measurements/uwb"]["post"]
    assert {"ApiKey": []} in post["security"] and "401" in post["responses"] and "403" in post["responses"]
    assert "security" not in schema["paths"]["/api/v1/health"]["get"]


def test_no_secret_reaches_the_log(tmp_path):
    """Keys in headers, in ``?token=``, refused ones: none is in any log line."""
    url = f"sqlite:///{tmp_path / 'logged.db'}"
    secret = make_key(url, scope="admin")
    server = ServerProcess(url, tmp_path / "server.log").start()
    try:
        h = bearer(secret)
        assert httpx.get(f"{server.base_url}/api/v1/sites", headers=h).status_code == 200
        assert httpx.get(f"{server.base_url}/api/v1/sites", headers=bearer("locus_refused-secret")).status_code == 401
        with connect(f"ws://127.0.0.1:{server.port}/api/v1/stream?token={secret}") as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "hello"
        with connect(f"ws://127.0.0.1:{server.port}/api/v1/stream?token=locus_refused-secret") as ws:
            assert receive_close(ws)[0] == 4401
        time.sleep(0.5)
    finally:
        server.stop()
    log = server.log
    assert "/api/v1/sites" in log and "token=***" in log  # the access log is on, and masks
    assert secret not in log and "refused-secret" not in log


def test_a_key_can_ask_who_it_is(live_server, site_id):
    """GET /api/v1/keys/me names the key's scope and site, so the dashboard offers only what
    the key may do; any valid key may ask, an unknown one gets 401."""
    base = live_server.base_url
    for scope in ("ingest", "read", "admin"):
        me = httpx.get(f"{base}/api/v1/keys/me", headers=bearer(live_server.key(scope)))
        assert me.status_code == 200, me.text
        assert me.json()["scope"] == scope and me.json()["site_id"] is None and me.json()["auth"] == "on"
        assert me.json()["name"].startswith(f"test-{scope}-")
    bound = httpx.get(f"{base}/api/v1/keys/me", headers=bearer(live_server.key("read", site_id=site_id)))
    assert bound.json()["site_id"] == site_id
    assert httpx.get(f"{base}/api/v1/keys/me").status_code == 401
    assert httpx.get(f"{base}/api/v1/keys/me", headers=bearer("locus_" + "x" * 43)).status_code == 401
