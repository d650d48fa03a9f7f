"""Test data builders: small deployments and reports computed from known positions."""

from __future__ import annotations

import math
import struct
import zlib


def square_room_deployment(site_id: str, *, size_m: float = 10.0, anchor_z_m: float = 2.0, tag_ids=None,
                           with_aps: bool = True) -> dict:
    """A square room with four corner anchors, two zones (west/east halves) and a wall stub.

    Tags are global, so the default tag is named after the site: ``{site_id}-t1``.
    """
    s = size_m
    tag_ids = tag_ids if tag_ids is not None else (f"{site_id}-t1",)
    doc = {
        "version": 1,
        "site": {"id": site_id, "name": f"Test {site_id}"},
        "floors": [{"id": "f0", "level": 0, "name": "Ground",
                    "floorplan": {"width_m": s, "height_m": s},
                    "walls": [{"from": [s / 2, 0.0], "to": [s / 2, s * 0.3], "attenuation_db": 5.0}]}],
        "anchors": [
            {"id": "A1", "index": 0, "floor": "f0", "x_m": 0.0, "y_m": 0.0, "z_m": anchor_z_m, "role": "primary"},
            {"id": "A2", "index": 1, "floor": "f0", "x_m": s, "y_m": 0.0, "z_m": anchor_z_m, "role": "primary"},
            {"id": "A3", "index": 2, "floor": "f0", "x_m": s, "y_m": s, "z_m": anchor_z_m, "role": "primary"},
            {"id": "A4", "index": 3, "floor": "f0", "x_m": 0.0, "y_m": s, "z_m": anchor_z_m, "role": "primary"},
        ],
        "zones": [
            {"id": "west", "floor": "f0", "name": "West half", "polygon": [[0, 0], [s / 2, 0], [s / 2, s], [0, s]],
             "los_set": ["A1", "A4", "A2"]},
            {"id": "east", "floor": "f0", "name": "East half", "polygon": [[s / 2, 0], [s, 0], [s, s], [s / 2, s]],
             "los_set": ["A2", "A3", "A1"]},
        ],
        "tags": [{"id": t, "name": f"Tag {t}", "height_m": 1.0} for t in tag_ids],
    }
    if with_aps:
        doc["wifi_aps"] = [
            {"bssid": f"aa:bb:cc:00:00:0{i}", "floor": "f0", "x_m": x, "y_m": y, "z_m": 2.5}
            for i, (x, y) in enumerate([(1.0, 1.0), (s - 1, 1.0), (s - 1, s - 1), (1.0, s - 1)], start=1)
        ]
    return doc


def ranges_for(doc: dict, x_m: float, y_m: float, z_m: float = 1.0, *, anchors=None, bias_m=None) -> list[dict]:
    """Exact 3D ranges from (x, y, z) to the deployment's anchors (optionally biased)."""
    out = []
    for a in doc["anchors"]:
        if anchors is not None and a["id"] not in anchors:
            continue
        d = math.dist((x_m, y_m, z_m), (a["x_m"], a["y_m"], a["z_m"]))
        d += (bias_m or {}).get(a["id"], 0.0)
        out.append({"anchor_id": a["id"], "distance_m": round(d, 6)})
    return out


def uwb_report(doc: dict, tag_id: str, x_m: float, y_m: float, *, timestamp: float, **extra) -> dict:
    return {"tag_id": tag_id, "site_id": doc["site"]["id"], "timestamp": timestamp,
            "ranges": ranges_for(doc, x_m, y_m), **extra}


def rss_for(doc: dict, x_m: float, y_m: float) -> dict:
    """Noise-free log-distance RSS from every AP (for WiFi tests)."""
    out = {}
    for ap in doc.get("wifi_aps", []):
        d = max(0.5, math.dist((x_m, y_m), (ap["x_m"], ap["y_m"])))
        out[ap["bssid"]] = round(-40.0 - 25.0 * math.log10(d), 2)
    return out


def png_floorplan(width_px: int, height_px: int) -> bytes:
    """A plain PNG: off-white with a dark frame and a dark wall down the middle."""
    rows = []
    for y in range(height_px):
        row = bytearray(b"\x00")  # filter type: none
        for x in range(width_px):
            dark = x < 3 or y < 3 or x >= width_px - 3 or y >= height_px - 3 or abs(x - width_px // 2) < 2
            row += b"\x30\x30\x30" if dark else b"\xf4\xf1\xea"
        rows.append(bytes(row))

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    header = struct.pack(">IIBBBBB", width_px, height_px, 8, 2, 0, 0, 0)
    pixels = zlib.compress(b"".join(rows))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", pixels) + chunk(b"IEND", b"")
