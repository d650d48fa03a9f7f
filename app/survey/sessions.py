"""Surveys as sessions (issue 12): fingerprints collected from one tag's live reports.

A session puts the site in collection mode for one tag:

- ``zone``: seed 000's automatic zone survey (§3.4). While auxiliary anchors stand in the
  zone's secondary placeholders, every distance vector the tag sends becomes a distance
  fingerprint labelled with the zone (FAUL finds coarse positions from the primary anchors
  itself when it fits: no ground truth needed).
- ``wifi``: every scan the tag sends becomes a WiFi fingerprint at the session's reference
  point or coordinates.
- ``uwb_labelled``: every distance vector becomes a fingerprint at known coordinates, for the
  labelled-fingerprint baselines (seed 000's C-kNN, seed 003's FPE).

A session collects until it has ``count`` fingerprints or ``duration_s`` seconds of active
time (whichever is given), or until it is stopped; it can be paused and resumed. Fingerprints
are stored in the transaction that stores the report they come from, and counted there, so
a count never runs past its target. When a session stops the site's version moves on, and its
survey models are trained again with the new fingerprints.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone

import numpy as np
from sqlalchemy import Connection, insert, select, update
from sqlalchemy.orm import Session

from app.deployment import repository as deployment_repository
from app.deployment.service import export_document
from app.errors import Conflict, LocusError, NotFound
from app.estimation.geometry import polygon_area_m2
from app.storage.models import Site, SurveySession, UwbFingerprint, WifiFingerprint
from app.storage.types import datetime_to_epoch

KINDS = ("zone", "wifi", "uwb_labelled")
SESSIONS = SurveySession.__table__


# Managing sessions (REST and CLI) --------------------------------------------------------------

def _now() -> datetime:
    return datetime.now(timezone.utc)


def _elapsed_s(session: SurveySession, now: datetime) -> float:
    running = (now - session.resumed_at).total_seconds() if session.resumed_at is not None else 0.0
    return session.active_s + max(0.0, running)


def view(session: SurveySession, *, area_m2: float | None, now: datetime | None = None) -> dict:
    """A session with its progress: fingerprints so far, density per square metre of its zone,
    active seconds, what is left."""
    now = now or _now()
    elapsed = _elapsed_s(session, now)
    return {
        "id": session.id, "site_id": session.site_id, "kind": session.kind, "tag_id": session.tag_id,
        "zone_id": session.zone_id, "floor": session.floor_id, "x_m": session.x_m, "y_m": session.y_m,
        "rp_id": session.rp_id, "auxiliary_anchors": session.auxiliary_anchors or [],
        "count": session.count, "target_count": session.target_count, "duration_s": session.duration_s,
        "state": session.state, "stop_reason": session.stop_reason, "active_s": round(elapsed, 3),
        "density_per_m2": round(session.count / area_m2, 3) if area_m2 else None,
        "remaining_count": max(0, session.target_count - session.count) if session.target_count else None,
        "remaining_s": round(max(0.0, session.duration_s - elapsed), 3) if session.duration_s else None,
        "created_at": datetime_to_epoch(session.created_at),
        "stopped_at": datetime_to_epoch(session.stopped_at) if session.stopped_at else None,
    }


def _zone_area(doc, zone_id: str | None) -> float | None:
    zone = next((z for z in doc.zones if z.id == zone_id), None)
    return polygon_area_m2(np.asarray(zone.polygon, dtype=float)) if zone is not None else None


def start(session: Session, site_id: str, body) -> dict:
    """Open a session (``body``: :class:`app.survey.schemas.SurveyStart`), checked against the
    deployment: 422 naming what does not fit, 409 if the tag is surveying already."""
    doc = export_document(session, site_id)
    zones = {z.id: z for z in doc.zones}
    anchors = {a.id: a for a in doc.anchors}
    floors = {f.id for f in doc.floors}
    points = {r.id: r for r in doc.reference_points}
    errors = []
    zone_id, floor_id, x_m, y_m = body.zone_id, body.floor, body.x_m, body.y_m
    if body.kind == "zone":
        if zone_id not in zones:
            errors.append({"field": "zone_id", "message": f"unknown zone {zone_id!r}" if zone_id else
                           "a zone survey needs a zone_id"})
        for i, anchor_id in enumerate(body.auxiliary_anchors or []):
            anchor = anchors.get(anchor_id)
            if anchor is None:
                errors.append({"field": f"auxiliary_anchors[{i}]", "message": f"unknown anchor {anchor_id!r}"})
            elif anchor.role != "secondary":
                errors.append({"field": f"auxiliary_anchors[{i}]",
                               "message": f"{anchor_id!r} is a primary anchor, not a secondary placeholder"})
    else:
        if body.rp_id is not None:
            point = points.get(body.rp_id)
            if point is None:
                errors.append({"field": "rp_id", "message": f"unknown reference point {body.rp_id!r}"})
            else:
                floor_id, x_m, y_m = point.floor, point.x_m, point.y_m
        if body.rp_id is None and (x_m is None or y_m is None or floor_id is None):
            errors.append({"field": "x_m", "message": "give an rp_id, or floor, x_m and y_m"})
        elif floor_id not in floors:
            errors.append({"field": "floor", "message": f"unknown floor {floor_id!r}"})
        if body.kind == "uwb_labelled" and not errors and zone_id is None:
            from app.estimation.geometry import points_in_polygon

            inside = [z.id for z in doc.zones if z.floor == floor_id and
                      points_in_polygon(np.array([[x_m, y_m]]), np.asarray(z.polygon, dtype=float))[0]]
            if not inside:
                errors.append({"field": "zone_id", "message": "the point lies in no zone: name the zone it counts for"})
            zone_id = inside[0] if inside else None
        elif zone_id is not None and zone_id not in zones:
            errors.append({"field": "zone_id", "message": f"unknown zone {zone_id!r}"})
    if errors:
        raise LocusError.from_errors(errors)
    if session.scalar(select(SurveySession.id).where(SurveySession.site_id == site_id, SurveySession.tag_id ==
                                                     body.tag_id, SurveySession.state != "stopped")):
        raise Conflict(f"tag {body.tag_id!r} is surveying already: stop that session first", field="tag_id")
    now = _now()
    row = SurveySession(site_id=site_id, kind=body.kind, tag_id=body.tag_id, zone_id=zone_id, floor_id=floor_id,
                        x_m=x_m, y_m=y_m, rp_id=body.rp_id, auxiliary_anchors=body.auxiliary_anchors,
                        target_count=body.count, duration_s=body.duration_s, state="active", count=0, active_s=0.0,
                        resumed_at=now, created_at=now)
    session.add(row)
    session.flush()
    return view(row, area_m2=_zone_area(doc, zone_id), now=now)


def _get(session: Session, site_id: str, session_id: int) -> SurveySession:
    row = session.get(SurveySession, session_id)
    if row is None or row.site_id != site_id:
        raise NotFound(f"no survey session {session_id} on site {site_id!r}", field="session_id")
    return row


def get(session: Session, site_id: str, session_id: int) -> dict:
    row = _get(session, site_id, session_id)
    return view(row, area_m2=_zone_area(export_document(session, site_id), row.zone_id))


def list_sessions(session: Session, site_id: str) -> list[dict]:
    doc = export_document(session, site_id)
    rows = session.scalars(select(SurveySession).where(SurveySession.site_id == site_id).order_by(SurveySession.id))
    return [view(r, area_m2=_zone_area(doc, r.zone_id)) for r in rows]


def change(session: Session, site_id: str, session_id: int, action: str) -> dict:
    """``pause``, ``resume`` or ``stop`` a session (stopping bumps the site's version, so the
    survey models train on what it collected)."""
    row = _get(session, site_id, session_id)
    now = _now()
    if row.state == "stopped":
        raise Conflict(f"survey session {session_id} is stopped already", field="session_id")
    if action == "pause" and row.state == "active":
        row.active_s, row.resumed_at, row.state = _elapsed_s(row, now), None, "paused"
    elif action == "resume" and row.state == "paused":
        row.resumed_at, row.state = now, "active"
    elif action == "stop":
        row.active_s, row.resumed_at = _elapsed_s(row, now), None
        row.state, row.stopped_at, row.stop_reason = "stopped", now, "stopped"
        deployment_repository.bump_version(session, site_id)
    elif action not in ("pause", "resume", "stop"):
        raise LocusError(f"unknown action {action!r}; expected pause, resume or stop", field="action")
    session.flush()
    return view(row, area_m2=_zone_area(export_document(session, site_id), row.zone_id), now=now)


# Collecting from live reports (the ingestion hook) -----------------------------------------------

@dataclass(frozen=True)
class OpenSession:
    id: int
    kind: str
    zone_id: str | None
    floor_id: str | None
    x_m: float | None
    y_m: float | None
    rp_id: str | None


class SurveyCapture:
    """Which tags are surveying, per site (read at most once a second per site, so other
    processes' sessions are seen within a second), and the fingerprints their reports make."""

    def __init__(self, db, *, recheck_s: float = 1.0):
        self._db = db
        self._recheck_s = recheck_s
        self._sites: dict[str, tuple[float, dict[str, OpenSession]]] = {}
        self._lock = threading.Lock()

    def open_sessions(self, site_id: str) -> dict[str, OpenSession]:
        now = time.monotonic()
        cached = self._sites.get(site_id)
        if cached is not None and now - cached[0] < self._recheck_s:
            return cached[1]
        with self._db.transaction() as connection:
            rows = connection.execute(select(SESSIONS.c.tag_id, SESSIONS.c.id, SESSIONS.c.kind, SESSIONS.c.zone_id,
                                             SESSIONS.c.floor_id, SESSIONS.c.x_m, SESSIONS.c.y_m, SESSIONS.c.rp_id)
                                      .where(SESSIONS.c.site_id == site_id, SESSIONS.c.state == "active")).all()
        sessions = {tag: OpenSession(*rest) for tag, *rest in rows}
        with self._lock:
            self._sites[site_id] = (now, sessions)
        return sessions

    def forget(self, site_id: str) -> None:
        with self._lock:
            self._sites.pop(site_id, None)

    def fingerprints(self, kind: str, rows: list[dict], site_models) -> list[tuple[str, int, dict] | None]:
        """For each row to store (of ``kind``: "uwb" or "wifi"), the fingerprint it makes for
        an open session, as (site_id, session id, fingerprint), or None."""
        out: list[tuple[str, int, dict] | None] = []
        by_site: dict[str, dict[str, OpenSession]] = {}
        for row in rows:
            site_id = row["site_id"]
            sessions = by_site.get(site_id)
            if sessions is None:
                sessions = by_site[site_id] = self.open_sessions(site_id)
            survey = sessions.get(row["tag_id"])
            fingerprint = _fingerprint(survey, kind, row, site_models(site_id)) if survey is not None else None
            out.append((site_id, survey.id, fingerprint) if fingerprint is not None else None)
        return out


def _distance_vector(row: dict, model) -> list[float]:
    if row.get("distances_m") is not None:
        return list(row["distances_m"])
    index_of = {anchor_id: index for index, anchor_id in model.anchor_by_index.items()}
    vector = [0.0] * (max(index_of.values(), default=-1) + 1)
    for r in row["ranges"] or []:
        if r["anchor_id"] in index_of:
            vector[index_of[r["anchor_id"]]] = r["distance_m"]
    return vector


def _fingerprint(survey: OpenSession, kind: str, row: dict, model) -> dict | None:
    if kind == "uwb" and survey.kind in ("zone", "uwb_labelled"):
        labelled = survey.kind == "uwb_labelled"
        return {"table": "uwb", "zone_id": survey.zone_id, "distances_m": _distance_vector(row, model),
                "x_m": survey.x_m if labelled else None, "y_m": survey.y_m if labelled else None,
                "ranges": row.get("ranges")}
    if kind == "wifi" and survey.kind == "wifi" and row["rss"]:
        return {"table": "wifi", "floor_id": survey.floor_id, "x_m": survey.x_m, "y_m": survey.y_m,
                "rp_id": survey.rp_id, "rss": row["rss"]}
    return None


def store_fingerprints(connection: Connection, captured: list[tuple[str, int, dict]]) -> None:
    """Add sessions' fingerprints, ``(site_id, session id, fingerprint)`` each, in the
    transaction of the reports they come from, counting them; a session that is no longer
    active takes none; one that reaches its count or duration stops, and the site's version
    moves on."""
    now = _now()
    by_session: dict[tuple[str, int], list[dict]] = {}
    for site_id, session_id, fingerprint in captured:
        by_session.setdefault((site_id, session_id), []).append(fingerprint)
    for (site_id, session_id), fingerprints in by_session.items():
        state = connection.execute(select(SESSIONS.c.count, SESSIONS.c.target_count, SESSIONS.c.duration_s,
                                          SESSIONS.c.active_s, SESSIONS.c.resumed_at, SESSIONS.c.state)
                                   .where(SESSIONS.c.id == session_id)).first()
        if state is None or state.state != "active":
            continue
        elapsed = state.active_s + ((now - state.resumed_at).total_seconds() if state.resumed_at else 0.0)
        take = len(fingerprints)
        if state.target_count is not None:
            take = min(take, max(0, state.target_count - state.count))
        if state.duration_s is not None and elapsed >= state.duration_s:
            take = 0
        if take:
            for table, model in (("uwb", UwbFingerprint), ("wifi", WifiFingerprint)):
                mine = [{k: v for k, v in f.items() if k != "table"} | {"site_id": site_id}
                        for f in fingerprints[:take] if f["table"] == table]
                if mine:
                    connection.execute(insert(model.__table__), mine)
        count = state.count + take
        done = (state.target_count is not None and count >= state.target_count) or \
            (state.duration_s is not None and elapsed >= state.duration_s)
        values = {"count": count}
        if done:
            values |= {"state": "stopped", "stopped_at": now, "active_s": elapsed, "resumed_at": None,
                       "stop_reason": "count reached" if state.target_count is not None and count >= state.target_count
                       else "duration reached"}
        connection.execute(update(SESSIONS).where(SESSIONS.c.id == session_id).values(**values))
        if done:
            connection.execute(update(Site.__table__).where(Site.__table__.c.id == site_id)
                               .values(version=Site.__table__.c.version + 1))
