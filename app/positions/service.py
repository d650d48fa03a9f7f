"""Reading positions: latest, history pages with keyset cursors, CSV."""

from __future__ import annotations

import base64
import csv
import io
import json
import math
from datetime import datetime

from sqlalchemy.orm import Session

from app.errors import LocusError, NotFound
from app.ingestion.schemas import MAX_EPOCH_S, to_epoch_s
from app.positions import repository
from app.storage.models import Position
from app.storage.types import datetime_to_epoch, epoch_to_datetime

CSV_COLUMNS = ["tag_id", "site_id", "floor", "x_m", "y_m", "z_m", "accuracy_m", "method",
               "anchors_used", "nlos_anchors", "zone_id", "timestamp", "computed_at"]


def position_dict(row: Position, *, with_quality: bool = False) -> dict:
    out = {
        "tag_id": row.tag_id, "site_id": row.site_id, "floor": row.floor_id,
        "x_m": round(row.x_m, 4), "y_m": round(row.y_m, 4), "z_m": round(row.z_m, 4),
        "accuracy_m": None if row.accuracy_m is None else round(row.accuracy_m, 4),
        "method": row.method, "anchors_used": row.anchors_used, "nlos_anchors": row.nlos_anchors,
        "zone_id": row.zone_id, "timestamp": datetime_to_epoch(row.timestamp),
        "computed_at": datetime_to_epoch(row.computed_at),
    }
    if with_quality:
        out["quality"] = row.quality or {}
    return out


def latest(session: Session, tag_id: str) -> dict:
    fix = repository.latest(session, tag_id)
    if fix is None:
        raise NotFound(f"no position for tag {tag_id!r} yet", field="tag_id")
    return fix


def encode_cursor(row: Position) -> str:
    raw = f"{datetime_to_epoch(row.timestamp)!r}:{row.id}".encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


MAX_ROW_ID = 2**63 - 1


def decode_cursor(cursor: str) -> tuple[datetime, int]:
    """The (timestamp, row id) a cursor of :func:`encode_cursor` holds; anything else (a time
    out of range, an id past 64 bits) is a 422 naming ``cursor``."""
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        ts, row_id = raw.rsplit(":", 1)
        timestamp_s, row = float(ts), int(row_id)
        if not (math.isfinite(timestamp_s) and 0 <= timestamp_s <= MAX_EPOCH_S and 0 <= row <= MAX_ROW_ID):
            raise ValueError("out of range")
        return epoch_to_datetime(timestamp_s), row
    except (ValueError, UnicodeDecodeError, OverflowError, OSError):
        raise LocusError("not a cursor this server issued", field="cursor") from None


def _time(value: str | None, field: str) -> datetime | None:
    if value is None or value == "":
        return None
    try:
        epoch_s = to_epoch_s(float(value) if _is_number(value) else value, now_s=0.0)
        if not (math.isfinite(epoch_s) and 0 <= epoch_s <= MAX_EPOCH_S):
            raise ValueError(f"{value!r} is outside 1970..2200 (epoch seconds or ISO 8601 expected)")
        return epoch_to_datetime(epoch_s)
    except (ValueError, OverflowError, OSError) as exc:
        raise LocusError(str(exc), field=field) from None


def _is_number(value: str) -> bool:
    try:
        float(value)
    except ValueError:
        return False
    return True


def history_page(session: Session, *, tag_id, site_id, start, end, cursor, limit,
                 with_quality: bool = False) -> tuple[list[dict], str | None]:
    rows = repository.history(
        session, tag_id=tag_id, site_id=site_id, start=_time(start, "from"), end=_time(end, "to"),
        after=decode_cursor(cursor) if cursor else None, limit=limit + 1,
    )
    next_cursor = encode_cursor(rows[limit - 1]) if len(rows) > limit else None
    return [position_dict(r, with_quality=with_quality) for r in rows[:limit]], next_cursor


def to_csv(positions: list[dict], *, with_quality: bool = False) -> str:
    """One row per fix; with quality, a ``quality`` column holds each fix's quality as JSON."""
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=CSV_COLUMNS + (["quality"] if with_quality else []), lineterminator="\n")
    writer.writeheader()
    for p in positions:
        row = {**p, "anchors_used": ";".join(p["anchors_used"]), "nlos_anchors": ";".join(p["nlos_anchors"])}
        if with_quality:
            row["quality"] = json.dumps(p.get("quality") or {}, separators=(",", ":"))
        writer.writerow(row)
    return out.getvalue()


def occupancy(session: Session, site_id: str, *, stale_s: float, now_s: float) -> dict:
    """Each zone of the site with the tags in it (by their debounced zone events), counting
    tags with a fix in the last ``stale_s`` seconds."""
    from app.deployment.service import export_document

    doc = export_document(session, site_id)
    inside = repository.occupancy(session, site_id, since=epoch_to_datetime(max(0.0, now_s - stale_s)))
    zones = [{"zone_id": z.id, "name": z.name, "floor": z.floor, "count": len(inside.get(z.id, [])),
              "tags": inside.get(z.id, [])} for z in doc.zones]
    return {"site_id": site_id, "as_of": now_s, "stale_after_s": stale_s, "zones": zones}
