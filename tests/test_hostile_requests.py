"""A catalogue of hostile requests against every endpoint, on SQLite and PostgreSQL.

Each must get a 4xx in the one error shape naming the field, store nothing, and leave the
connection usable (the next request on the same connection answers). Found by probing the
server as an attacker would: booleans as numbers, NUL bytes, numbers past 64 bits, JSON
nested 100,000 deep, bodies past every limit, files that are not what they say.
"""

from __future__ import annotations

import base64
import json
import socket
import struct
import zlib

import httpx
import pytest
from sqlalchemy import create_engine, func, select
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from app.storage import models
from tests.factories import png_floorplan, ranges_for, square_room_deployment

SITE = "hostile"
OTHER = "hostile-b"
TAG = "hostile-t1"


def _doc(site_id: str = SITE) -> dict:
    return square_room_deployment(site_id, tag_ids=(f"{site_id}-t1",))


def _report(**changes) -> dict:
    report = {"tag_id": TAG, "site_id": SITE, "timestamp": 1000.0, "ranges": ranges_for(_doc(), 3.0, 4.0)}
    report.update(changes)
    return report


def _range(**changes) -> dict:
    return _report(ranges=[{**ranges_for(_doc(), 3.0, 4.0)[0], **changes}, *ranges_for(_doc(), 3.0, 4.0)[1:]])


def _scan(**changes) -> dict:
    return {"tag_id": TAG, "site_id": SITE, "timestamp": 1000.0, "rss": {"aa:bb:cc:00:00:01": -60.0}, **changes}


def _with(doc: dict, path: str, value) -> dict:
    """``doc`` with the value at ``path`` ("anchors.0.x_m") replaced."""
    out = json.loads(json.dumps(doc))
    *parents, last = path.split(".")
    node = out
    for part in parents:
        node = node[int(part)] if part.isdigit() else node[part]
    node[int(last) if last.isdigit() else last] = value
    return out


def _cursor(raw: str) -> str:
    return base64.urlsafe_b64encode(raw.encode()).decode().rstrip("=")


def _png_claiming(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width`` x ``height`` (a decompression bomb's calling card)."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")


JSON = {"content-type": "application/json"}
UWB = "/api/v1/measurements/uwb"
WIFI = "/api/v1/measurements/wifi"
DEPLOYMENT = f"/api/v1/sites/{SITE}/deployment"
ITEMS = f"/api/v1/sites/{SITE}"
PLAN = f"/api/v1/sites/{SITE}/floors/f0/floorplan"
PRINTS = f"/api/v1/sites/{SITE}/fingerprints"
DEEP = b"[" * 100_000 + b"]" * 100_000
HUGE_INT = b"9" * 5000

# (id, method, path, request keyword arguments, expected status, a word of the field named)
CASES = [
    # ---- ingestion: UWB
    ("uwb-bool-distance", "POST", UWB, {"json": _range(distance_m=True)}, 422, "ranges[0].distance_m"),
    ("uwb-bool-timestamp", "POST", UWB, {"json": _report(timestamp=True)}, 422, "timestamp"),
    ("uwb-string-distance", "POST", UWB, {"json": _range(distance_m="3.2")}, 422, "distance_m"),
    ("uwb-nan", "POST", UWB, {"content": b'{"tag_id": "hostile-t1", "site_id": "hostile", "ranges": '
                                          b'[{"anchor_id": "A1", "distance_m": NaN}]}', "headers": JSON},
     422, "ranges[0].distance_m"),
    ("uwb-infinity", "POST", UWB, {"content": b'{"tag_id": "hostile-t1", "site_id": "hostile", "ranges": '
                                               b'[{"anchor_id": "A1", "distance_m": Infinity}]}', "headers": JSON},
     422, "ranges[0].distance_m"),
    ("uwb-1e400", "POST", UWB, {"content": b'{"tag_id": "hostile-t1", "site_id": "hostile", "ranges": '
                                           b'[{"anchor_id": "A1", "distance_m": 1e400}]}', "headers": JSON},
     422, "ranges[0].distance_m"),
    ("uwb-negative", "POST", UWB, {"json": _range(distance_m=-0.5)}, 422, "ranges[0].distance_m"),
    ("uwb-absurd", "POST", UWB, {"json": _range(distance_m=5000.0)}, 422, "ranges[0].distance_m"),
    ("uwb-unknown-anchor", "POST", UWB, {"json": _range(anchor_id="A99")}, 422, "ranges[0].anchor_id"),
    ("uwb-unknown-field", "POST", UWB, {"json": _report(colour="red")}, 422, "colour"),
    ("uwb-both-forms", "POST", UWB, {"json": _report(distances_m=[1.0, 2.0])}, 422, "body"),
    ("uwb-empty-ranges", "POST", UWB, {"json": _report(ranges=[])}, 422, "body"),
    ("uwb-zero-vector", "POST", UWB, {"json": {"tag_id": TAG, "site_id": SITE, "distances_m": [0, 0, 0]}},
     422, "body"),
    ("uwb-vector-index", "POST", UWB, {"json": {"tag_id": TAG, "site_id": SITE, "distances_m": [1, 2, 3, 4, 5]}},
     422, "distances_m[4]"),
    ("uwb-seq-past-64-bits", "POST", UWB, {"json": _report(gateway_id="gw", seq=2**63)}, 422, "seq"),
    ("uwb-seq-negative", "POST", UWB, {"json": _report(gateway_id="gw", seq=-1)}, 422, "seq"),
    ("uwb-seq-float", "POST", UWB, {"json": _report(gateway_id="gw", seq=1.5)}, 422, "seq"),
    ("uwb-gateway-nul", "POST", UWB, {"json": _report(gateway_id="gw\u0000x", seq=1)}, 422, "gateway_id"),
    ("uwb-tag-nul", "POST", UWB, {"json": _report(tag_id="t\u0000")}, 422, "tag_id"),
    ("uwb-tag-too-long", "POST", UWB, {"json": _report(tag_id="t" * 65)}, 422, "tag_id"),
    ("uwb-deep-json", "POST", UWB, {"content": DEEP, "headers": JSON}, 400, "body"),
    ("uwb-huge-int", "POST", UWB, {"content": b'{"tag_id": "hostile-t1", "ranges": [{"anchor_id": "A1", '
                                              b'"distance_m": ' + HUGE_INT + b"}]}", "headers": JSON}, 400, "body"),
    ("uwb-bad-utf8", "POST", UWB, {"content": b'{"tag_id": "\xff\xfe"}', "headers": JSON}, 400, "body"),
    ("uwb-trailing", "POST", UWB, {"content": json.dumps(_report()).encode() + b" trailing", "headers": JSON},
     400, "body"),
    ("uwb-not-json", "POST", UWB, {"content": b"tag=robot&x=1", "headers": JSON}, 400, "body"),
    ("uwb-a-string", "POST", UWB, {"json": "hello"}, 422, "body"),
    ("uwb-null", "POST", UWB, {"content": b"null", "headers": JSON}, 422, "body"),
    ("uwb-too-many", "POST", UWB, {"json": [_report()] * 10_001}, 413, "body"),
    ("uwb-text-plain", "POST", UWB, {"content": json.dumps(_report()), "headers": {"content-type": "text/plain"}},
     415, "content-type"),
    ("uwb-no-type", "POST", UWB, {"content": json.dumps(_report()).encode()}, 415, "content-type"),
    ("uwb-unknown-site", "POST", UWB, {"json": _report(tag_id="hostile-new", site_id="no-such-site")}, 422, "site_id"),
    ("uwb-other-sites-tag", "POST", UWB, {"json": _report(site_id=OTHER)}, 422, "site_id"),
    ("uwb-milliseconds", "POST", UWB, {"json": _report(timestamp=1765704000125)}, 422, "timestamp"),
    ("uwb-bad-iso", "POST", UWB, {"json": _report(timestamp="yesterday")}, 422, "timestamp"),
    ("uwb-anchor-twice", "POST", UWB, {"json": _report(ranges=ranges_for(_doc(), 3, 4)[:1] * 2)}, 422, "ranges"),
    ("uwb-samples-too-many", "POST", UWB, {"json": _range(samples_m=[1.0] * 1001)}, 422, "samples_m"),
    ("uwb-absurd-power", "POST", UWB, {"json": _range(rx_power_dbm=1e6)}, 422, "rx_power_dbm"),
    ("uwb-too-many-new-tags", "POST", UWB, {"json": [_report(tag_id=f"flood-{i}") for i in range(201)]}, 413, "tag_id"),
    ("uwb-half-bad-array", "POST", UWB, {"json": [_report(), _range(distance_m=-1.0)]}, 422, "[1].ranges[0].distance_m"),
    # ---- ingestion: WiFi
    ("wifi-bool-rss", "POST", WIFI, {"json": _scan(rss={"aa:bb:cc:00:00:01": True})}, 422, "rss"),
    ("wifi-rss-range", "POST", WIFI, {"json": _scan(rss={"aa:bb:cc:00:00:01": -130.0})}, 422, "rss"),
    ("wifi-rss-empty", "POST", WIFI, {"json": _scan(rss={})}, 422, "rss"),
    ("wifi-too-many-aps", "POST", WIFI, {"json": _scan(rss={f"ap-{i}": -70.0 for i in range(1001)})}, 413, "rss"),
    ("wifi-bssid-nul", "POST", WIFI, {"json": _scan(rss={"aa\u0000": -60.0})}, 422, "rss"),
    ("wifi-rss-list", "POST", WIFI, {"json": _scan(rss=[-60.0])}, 422, "rss"),
    # ---- the deployment document
    ("doc-unknown-field", "PUT", DEPLOYMENT, {"json": {**_doc(), "colour": "red"}}, 422, "colour"),
    ("doc-duplicate-anchor", "PUT", DEPLOYMENT, {"json": _with(_doc(), "anchors.1.id", "A1")}, 422, "anchors[1].id"),
    ("doc-two-point-zone", "PUT", DEPLOYMENT, {"json": _with(_doc(), "zones.0.polygon", [[0, 0], [1, 1]])},
     422, "zones[0].polygon"),
    ("doc-flat-zone", "PUT", DEPLOYMENT, {"json": _with(_doc(), "zones.0.polygon", [[0, 0], [1, 1], [2, 2]])},
     422, "zones[0].polygon"),
    ("doc-los-set", "PUT", DEPLOYMENT, {"json": _with(_doc(), "zones.0.los_set", ["A1", "ZZ"])},
     422, "zones[0].los_set[1]"),
    ("doc-too-many-walls", "PUT", DEPLOYMENT, {"json": _with(_doc(), "floors.0.walls",
                                                             [{"from": [0, 0], "to": [1, 1]}] * 5001)}, 413, "walls"),
    ("doc-too-many-zones", "PUT", DEPLOYMENT, {"json": _with(_doc(), "zones", [
        {"id": f"z{i}", "floor": "f0", "polygon": [[0, 0], [1, 0], [1, 1]]} for i in range(1001)])}, 413, "zones"),
    ("doc-other-site", "PUT", DEPLOYMENT, {"json": _doc(OTHER)}, 422, "site.id"),
    ("doc-bool-coordinate", "PUT", DEPLOYMENT, {"json": _with(_doc(), "anchors.0.x_m", True)}, 422, "anchors[0].x_m"),
    ("doc-float-level", "PUT", DEPLOYMENT, {"json": _with(_doc(), "floors.0.level", 1.5)}, 422, "floors[0].level"),
    ("doc-image-escape", "PUT", DEPLOYMENT, {"json": _with(_doc(), "floors.0.floorplan.image", "../../etc/passwd")},
     422, "floors[0].floorplan.image"),
    ("doc-image-absolute", "PUT", DEPLOYMENT, {"json": _with(_doc(), "floors.0.floorplan.image", "/etc/passwd")},
     422, "floors[0].floorplan.image"),
    ("doc-name-nul", "PUT", DEPLOYMENT, {"json": _with(_doc(), "site.name", "flat\u0000")}, 422, "site.name"),
    ("doc-deep", "PUT", DEPLOYMENT, {"content": b'{"site": ' + DEEP + b"}", "headers": JSON}, 400, "body"),
    ("doc-text-plain", "PUT", DEPLOYMENT, {"content": json.dumps(_doc()), "headers": {"content-type": "text/plain"}},
     415, "content-type"),
    # ---- items
    ("item-unknown-field", "POST", f"{ITEMS}/anchors", {"json": {"id": "A9", "index": 9, "floor": "f0", "x_m": 1,
                                                                 "y_m": 1, "owner": "me"}}, 422, "owner"),
    ("item-missing-id", "POST", f"{ITEMS}/anchors", {"json": {"index": 9, "floor": "f0", "x_m": 1, "y_m": 1}},
     422, "id"),
    ("item-id-mismatch", "PUT", f"{ITEMS}/anchors/A1", {"json": {"id": "A2", "index": 0, "floor": "f0", "x_m": 0,
                                                                 "y_m": 0}}, 422, "id"),
    ("item-unknown-collection", "POST", f"{ITEMS}/gadgets", {"json": {"id": "g"}}, 404, "collection"),
    ("item-string-polygon", "POST", f"{ITEMS}/zones", {"json": {"id": "zz", "floor": "f0",
                                                               "polygon": [["0", "0"], [1, 0], [1, 1]]}},
     422, "polygon"),
    ("item-array", "POST", f"{ITEMS}/anchors", {"json": [{"id": "A9"}]}, 422, "body"),
    ("item-deep", "POST", f"{ITEMS}/zones", {"content": b'{"id": "z", "polygon": ' + DEEP + b"}", "headers": JSON},
     400, "body"),
    ("item-tags-bool-height", "POST", f"{ITEMS}/tags", {"json": {"id": "tb", "height_m": True}}, 422, "height_m"),
    # ---- sites and settings
    ("site-bad-id", "POST", "/api/v1/sites", {"json": {"id": "a b/c"}}, 422, "id"),
    ("site-long-name", "PATCH", ITEMS, {"json": {"name": "n" * 201}}, 422, "name"),
    ("site-path-nul", "GET", "/api/v1/sites/a%00b", {}, 422, "site_id"),
    ("site-path-long", "GET", f"/api/v1/sites/{'s' * 65}", {}, 422, "site_id"),
    ("settings-unknown-method", "PUT", f"{ITEMS}/settings", {"json": {"method": "magic"}}, 422, "method"),
    ("settings-bool-method", "PUT", f"{ITEMS}/settings", {"json": {"method": True}}, 422, "method"),
    # ---- floorplans
    ("plan-svg-script", "PUT", PLAN, {"content": b"<svg xmlns='http://www.w3.org/2000/svg'><script>alert(1)"
                                                 b"</script></svg>", "headers": {"content-type": "image/svg+xml"}},
     415, "content-type"),
    ("plan-svg-as-png", "PUT", PLAN, {"content": b"<svg><script>alert(1)</script></svg>",
                                      "headers": {"content-type": "image/png"}}, 415, "body"),
    ("plan-truncated-png", "PUT", PLAN, {"content": png_floorplan(40, 20)[:60],
                                         "headers": {"content-type": "image/png"}}, 415, "body"),
    ("plan-type-mismatch", "PUT", PLAN, {"content": png_floorplan(40, 20), "headers": {"content-type": "image/jpeg"}},
     415, "body"),
    ("plan-bomb", "PUT", PLAN, {"content": _png_claiming(100_000, 100_000), "headers": {"content-type": "image/png"}},
     413, "body"),
    ("plan-text", "PUT", PLAN, {"content": b"hello", "headers": {"content-type": "text/plain"}}, 415, "content-type"),
    ("plan-empty", "PUT", PLAN, {"content": b"", "headers": {"content-type": "image/png"}}, 422, "body"),
    # ---- survey lines
    ("prints-bad-line", "POST", PRINTS, {"content": b'{"kind": "wifi_fingerprint"}\n{oops',
                                         "headers": {"content-type": "application/x-ndjson"}}, 400, "line 2"),
    ("prints-unknown-kind", "POST", PRINTS, {"json": [{"kind": "treasure"}]}, 422, "[0].kind"),
    ("prints-bool-rss", "POST", PRINTS, {"json": [{"kind": "wifi_fingerprint", "floor": "f0", "x_m": 1, "y_m": 1,
                                                   "rss": {"aa:bb:cc:00:00:01": True}}]}, 422, "rss"),
    ("prints-unknown-floor", "POST", PRINTS, {"json": [{"kind": "wifi_fingerprint", "floor": "f9", "x_m": 1,
                                                        "y_m": 1, "rss": {"aa:bb:cc:00:00:01": -50}}]},
     422, "[0].floor"),
    ("prints-text", "POST", PRINTS, {"content": b"[]", "headers": {"content-type": "text/plain"}}, 415, "content-type"),
    ("prints-deep-line", "POST", PRINTS, {"content": DEEP, "headers": {"content-type": "application/x-ndjson"}},
     400, "line 1"),
    # ---- positions
    ("cursor-garbage", "GET", "/api/v1/positions", {"params": {"cursor": "!!!"}}, 422, "cursor"),
    ("cursor-inf", "GET", "/api/v1/positions", {"params": {"cursor": _cursor("inf:1")}}, 422, "cursor"),
    ("cursor-1e300", "GET", "/api/v1/positions", {"params": {"cursor": _cursor("1e300:1")}}, 422, "cursor"),
    ("cursor-30-digits", "GET", "/api/v1/positions", {"params": {"cursor": _cursor("10.0:" + "9" * 30)}}, 422, "cursor"),
    ("from-words", "GET", "/api/v1/positions", {"params": {"from": "yesterday"}}, 422, "from"),
    ("from-1e300", "GET", "/api/v1/positions", {"params": {"from": "1e300"}}, 422, "from"),
    ("to-nan", "GET", "/api/v1/positions", {"params": {"to": "nan"}}, 422, "to"),
    ("limit-zero", "GET", "/api/v1/positions", {"params": {"limit": 0}}, 422, "limit"),
    ("limit-huge", "GET", "/api/v1/positions", {"params": {"limit": 10**9}}, 422, "limit"),
    ("limit-words", "GET", "/api/v1/positions", {"params": {"limit": "all"}}, 422, "limit"),
    ("positions-tag-nul", "GET", "/api/v1/positions", {"params": {"tag_id": "t\u0000"}}, 422, "tag_id"),
    ("quality-maybe", "GET", "/api/v1/positions", {"params": {"quality": "maybe"}}, 422, "quality"),
    ("latest-tag-nul", "GET", "/api/v1/tags/a%00b/position", {}, 422, "tag_id"),
    # ---- anchor self-calibration
    ("anchor-range-bool", "POST", f"{ITEMS}/anchor-ranges", {"json": {"ranges": [
        {"from": "A1", "to": "A2", "distance_m": True}]}}, 422, "ranges[0].distance_m"),
    ("anchor-range-self", "POST", f"{ITEMS}/anchor-ranges", {"json": {"ranges": [
        {"from": "A1", "to": "A1", "distance_m": 3.0}]}}, 422, "ranges[0].to"),
    ("anchor-range-unknown", "POST", f"{ITEMS}/anchor-ranges", {"json": {"ranges": [
        {"from": "A1", "to": "Z9", "distance_m": 3.0}]}}, 422, "ranges[0].to"),
    ("anchor-range-deep", "POST", f"{ITEMS}/anchor-ranges", {"content": b'{"ranges": ' + DEEP + b"}",
                                                              "headers": JSON}, 400, "body"),
    ("calibrate-no-pins", "POST", f"{ITEMS}/anchors/calibrate", {"json": {"pinned": []}}, 422, "pinned"),
    ("calibrate-text", "POST", f"{ITEMS}/anchors/calibrate", {"content": b"{}", "headers": {"content-type": "text/plain"}},
     415, "content-type"),
    # ---- model versions and efficacy
    ("model-version-zero", "GET", f"{ITEMS}/models/versions/0", {}, 422, "number"),
    ("model-version-huge", "POST", f"{ITEMS}/models/versions/{10**30}/restore", {}, 422, "number"),
    ("model-version-unknown", "POST", f"{ITEMS}/models/versions/7/restore", {}, 404, "model version 7"),
    ("model-compare-missing", "GET", f"{ITEMS}/models/compare", {"params": {"a": 1}}, 422, "b"),
    ("model-compare-text", "GET", f"{ITEMS}/models/compare", {"params": {"a": "one", "b": 2}}, 422, "a"),
    ("efficacy-unknown-site", "GET", "/api/v1/sites/nowhere/efficacy", {}, 404, "nowhere"),
    ("status-window-zero", "GET", f"{ITEMS}/status", {"params": {"window_s": 0}}, 422, "window_s"),
    ("status-window-text", "GET", f"{ITEMS}/status", {"params": {"window_s": "a minute"}}, 422, "window_s"),
    ("status-unknown-site", "GET", "/api/v1/sites/nowhere/status", {}, 404, "nowhere"),
    ("efficacy-bad-plot", "GET", f"{ITEMS}/efficacy/pie.png", {}, 422, "plot"),
    # ---- keys
    ("key-bad-scope", "POST", "/api/v1/keys", {"json": {"name": "k1", "scope": "root"}}, 422, "scope"),
    ("key-bad-name", "POST", "/api/v1/keys", {"json": {"name": "k 1", "scope": "read"}}, 422, "name"),
    ("key-unknown-field", "POST", "/api/v1/keys", {"json": {"name": "k1", "scope": "read", "ttl": 5}}, 422, "ttl"),
    ("key-revoke-nul", "DELETE", "/api/v1/keys/a%00b", {}, 422, "name"),
]


@pytest.fixture(scope="module")
def hostile_site(live_server):
    with httpx.Client(base_url=live_server.base_url, headers=live_server.headers, timeout=30) as c:
        for site_id in (SITE, OTHER):
            assert c.put(f"/api/v1/sites/{site_id}/deployment", json=_doc(site_id)).status_code == 200
    engine = create_engine(live_server.database_url)
    yield engine
    engine.dispose()


def snapshot(engine) -> dict:
    """What a refused request must not change: every table's row count and the sites' versions."""
    tables = [models.UwbMeasurement, models.WifiScan, models.Position, models.Tag, models.WifiFingerprint,
              models.UwbFingerprint, models.FloorplanImage, models.ApiKey, models.Anchor, models.Zone, models.Site]
    with engine.connect() as connection:
        counts = {t.__tablename__: connection.scalar(select(func.count()).select_from(t)) for t in tables}
        counts["versions"] = sorted(connection.execute(select(models.Site.id, models.Site.version)).all())
    return counts


def test_the_catalogue_is_long_enough():
    assert len(CASES) >= 60 and len({case[0] for case in CASES}) == len(CASES)


@pytest.mark.parametrize(("method", "path", "kwargs", "status", "field"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_hostile_request_is_refused_cleanly(live_server, hostile_site, method, path, kwargs, status, field):
    before = snapshot(hostile_site)
    # One connection for both requests: the second proves the first left it usable.
    with httpx.Client(base_url=live_server.base_url, headers=live_server.headers, timeout=30,
                      limits=httpx.Limits(max_connections=1, max_keepalive_connections=1)) as c:
        r = c.request(method, path, **kwargs)
        assert r.status_code == status, r.text[:500]
        body = r.json()
        assert set(body) >= {"detail", "errors"}, body
        named = [e["field"] or "" for e in body["errors"]] + [body["detail"]]
        assert any(field in text for text in named), body
        assert r.headers["x-content-type-options"] == "nosniff" and "frame-ancestors" in r.headers["content-security-policy"]
        assert c.get("/api/v1/health").status_code == 200
    assert snapshot(hostile_site) == before


def test_csv_with_quality_answers(client, hostile_site):
    r = client.get("/api/v1/positions", params={"site_id": SITE, "quality": "true"}, headers={"accept": "text/csv"})
    assert r.status_code == 200 and r.text.splitlines()[0].endswith(",quality")


def _raw_request(base_url: str, head: bytes) -> bytes:
    host, port = base_url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as sock:
        sock.sendall(head)
        chunks = []
        while True:
            data = sock.recv(65536)
            if not data:
                break
            chunks.append(data)
    return b"".join(chunks)


def test_an_oversized_body_is_refused_before_it_is_read(live_server, hostile_site):
    """A Content-Length past the limit gets its 413 at once (the body is never sent here)."""
    before = snapshot(hostile_site)
    auth = f"Authorization: Bearer {live_server.admin_key}\r\n".encode() if live_server.admin_key else b""
    answer = _raw_request(live_server.base_url, b"POST /api/v1/measurements/uwb HTTP/1.1\r\nHost: x\r\n" + auth +
                          b"Content-Type: application/json\r\nContent-Length: 104857600\r\n\r\n")
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 413") and b"connection: close" in head.lower()
    assert b"limit" in body
    assert snapshot(hostile_site) == before


def test_a_chunked_body_is_cut_off_at_the_limit(live_server, hostile_site):
    before = snapshot(hostile_site)
    limit = live_server.services.settings.max_body_bytes

    def body():
        yield b"[" + b" " * 65536
        for _ in range(limit // 65536 + 2):
            yield b" " * 65536

    with httpx.Client(base_url=live_server.base_url, headers=live_server.headers, timeout=30) as c:
        r = c.post(UWB, content=body(), headers=JSON)
        assert r.status_code == 413 and r.headers.get("connection") == "close"
        assert c.get("/api/v1/health").status_code == 200  # a new connection, as the answer said
    assert snapshot(hostile_site) == before


WS_CASES = [
    ("unknown-param", "?colour=red", 4400, "colour"),
    ("bad-site-id", "?site_id=a%20b", 4400, "site_id"),
    ("repeated-filter", "?site_id=a&site_id=b", 4400, "site_id"),
    ("long-tag", f"?tag_id={'t' * 65}", 4400, "tag_id"),
]


@pytest.mark.parametrize(("query", "code", "field"), [c[1:] for c in WS_CASES], ids=[c[0] for c in WS_CASES])
def test_hostile_websocket_parameters_close_naming_them(live_server, query, code, field):
    token = f"&token={live_server.admin_key}" if live_server.admin_key else ""
    with connect(f"{live_server.ws_url}/api/v1/stream{query}{token}") as ws:
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
    assert closed.value.rcvd.code == code and field in closed.value.rcvd.reason


def test_hostile_websocket_messages_get_error_frames_and_the_stream_goes_on(live_server):
    with connect(f"{live_server.ws_url}/api/v1/stream?token={live_server.admin_key}") as ws:
        assert json.loads(ws.recv(timeout=5))["type"] == "hello"
        for message, field in [("not json", "message"), ('{"type": "subscribe"}', "type"), ("[1, 2]", "type"),
                               (b"\x00\x01", "message"), ('{"type": "ping"}', None)]:
            ws.send(message)
            reply = json.loads(ws.recv(timeout=5))
            if field is None:
                assert reply == {"type": "pong"}
            else:
                assert reply["type"] == "error" and reply["field"] == field
        ws.send("x" * (70 * 1024))  # past the server's frame limit: the server closes (1009)
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1009
