"""``GET /api/v1/sites/{site_id}/status``: what an operator checks first, from the database
(so it holds for the whole installation, not one worker) plus this process's websocket
clients and the site's model status.

Anchors are judged from the site's newest reports (at most :data:`SCAN_REPORTS` of the last
:data:`SCAN_S`): ``ok`` when heard within the window, ``quiet`` when heard earlier in the scan,
``silent`` when not heard in it at all (never, or only before it)."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.deployment import repository as deployment_repository
from app.deployment.service import require_site
from app.storage.models import Position, UwbMeasurement, WifiScan

SCAN_S = 3600.0
SCAN_REPORTS = 5000


def site_status(session: Session, site_id: str, *, window_s: float = 60.0, now: datetime | None = None) -> dict:
    site = require_site(session, site_id)
    now = now or datetime.now(timezone.utc)
    since = now - timedelta(seconds=window_s)
    scan_since = now - timedelta(seconds=max(SCAN_S, window_s))
    doc = deployment_repository.load_document(session, site).dump()

    rows = session.execute(
        select(UwbMeasurement.received_at, UwbMeasurement.ranges, UwbMeasurement.distances_m)
        .where(UwbMeasurement.site_id == site_id, UwbMeasurement.received_at >= scan_since)
        .order_by(UwbMeasurement.received_at.desc()).limit(SCAN_REPORTS)).all()
    by_index = {a["index"]: a["id"] for a in doc["anchors"]}
    last: dict[str, datetime] = {}
    in_window: dict[str, list[float]] = {}
    nlos: dict[str, int] = {}
    for received, ranges, vector in rows:
        heard = ([(r["anchor_id"], r["distance_m"], r.get("rx_power_dbm"), r.get("fp_power_dbm")) for r in ranges]
                 if ranges else [(by_index.get(i), d, None, None) for i, d in enumerate(vector or []) if d])
        for anchor_id, distance_m, rx_dbm, fp_dbm in heard:
            if anchor_id is None:
                continue
            last.setdefault(anchor_id, received)
            if received >= since:
                in_window.setdefault(anchor_id, []).append(float(distance_m))
                if rx_dbm is not None and fp_dbm is not None and rx_dbm - fp_dbm > 6.0:
                    nlos[anchor_id] = nlos.get(anchor_id, 0) + 1
    anchors = []
    for a in doc["anchors"]:
        seen = last.get(a["id"])
        window = in_window.get(a["id"], [])
        anchors.append({
            "id": a["id"], "floor": a["floor"], "role": a.get("role", "primary"),
            "last_range_at": seen.isoformat() if seen else None,
            "ranges_in_window": len(window),
            "median_distance_m": round(float(np.median(window)), 3) if window else None,
            # The rx - fp power rule (CONTRACT §3 diagnostics) on the ranges that carry both.
            "nlos_share_in_window": round(nlos.get(a["id"], 0) / len(window), 3) if window else None,
            "health": "ok" if window else ("quiet" if seen else "silent"),
        })

    def count(table) -> int:
        return session.scalar(select(func.count()).select_from(table).where(
            table.site_id == site_id, table.received_at >= since)) or 0

    uwb_n, wifi_n = count(UwbMeasurement), count(WifiScan)
    by_method = dict(session.execute(select(Position.method, func.count()).where(
        Position.site_id == site_id, Position.computed_at >= since).group_by(Position.method)).all())
    last_fix = session.scalar(select(func.max(Position.computed_at)).where(Position.site_id == site_id))
    last_report = rows[0][0] if rows else None
    return {
        "site_id": site_id, "at": now.isoformat(), "window_s": window_s,
        "ingestion": {"uwb_reports_per_s": round(uwb_n / window_s, 2), "wifi_scans_per_s": round(wifi_n / window_s, 2),
                      "last_uwb_report_at": last_report.isoformat() if last_report else None},
        "fixes": {"per_s": round(sum(by_method.values()) / window_s, 2), "by_method": by_method,
                  "last_fix_at": last_fix.isoformat() if last_fix else None},
        "anchors": anchors,
        "anchors_silent": [a["id"] for a in anchors if a["health"] == "silent"],
    }
