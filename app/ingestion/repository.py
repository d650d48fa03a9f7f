"""Every write of raw measurements, deduplicated on (gateway_id, seq) by the database."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from app.storage.models import Tag, UwbMeasurement, WifiScan


def _insert(session: Session, model):
    dialect = session.get_bind().dialect.name
    if dialect == "postgresql":
        return postgresql.insert(model)
    if dialect == "sqlite":
        return sqlite.insert(model)
    raise RuntimeError(f"unsupported database dialect {dialect!r}")


def tag_sites(session: Session, tag_ids: set[str]) -> dict[str, str]:
    if not tag_ids:
        return {}
    return dict(session.execute(select(Tag.id, Tag.site_id).where(Tag.id.in_(tag_ids))).all())


def register_tags(session: Session, tags: dict[str, str]) -> None:
    """Insert tag -> site pairs that do not exist yet (a concurrent insert wins quietly)."""
    if tags:
        statement = _insert(session, Tag).on_conflict_do_nothing(index_elements=["id"])
        session.execute(statement, [{"id": t, "site_id": s} for t, s in tags.items()])


def insert_uwb(session: Session, rows: list[dict]) -> list[int | None]:
    """Store reports; returns each row's new id, None for a repeated (gateway_id, seq)."""
    if not rows:
        return []
    ids: list[int | None] = [None] * len(rows)
    keyed = [i for i, r in enumerate(rows) if r["gateway_id"] is not None and r["seq"] is not None]
    plain = [i for i, r in enumerate(rows) if r["gateway_id"] is None or r["seq"] is None]
    if plain:
        statement = _insert(session, UwbMeasurement).returning(UwbMeasurement.id, sort_by_parameter_order=True)
        for i, new_id in zip(plain, session.scalars(statement, [rows[i] for i in plain])):
            ids[i] = new_id
    if keyed:
        statement = (
            _insert(session, UwbMeasurement)
            .on_conflict_do_nothing(index_elements=["gateway_id", "seq"])
            .returning(UwbMeasurement.id, UwbMeasurement.gateway_id, UwbMeasurement.seq)
        )
        where = {(rows[i]["gateway_id"], rows[i]["seq"]): i for i in keyed}
        # One statement per chunk keeps RETURNING rows and parameters in one round trip.
        for start in range(0, len(keyed), 500):
            chunk = [rows[i] for i in keyed[start : start + 500]]
            for new_id, gateway_id, seq in session.execute(statement.values(chunk)).all():
                ids[where[(gateway_id, seq)]] = new_id
    return ids


def insert_wifi(session: Session, rows: list[dict]) -> list[int]:
    if not rows:
        return []
    statement = _insert(session, WifiScan).returning(WifiScan.id, sort_by_parameter_order=True)
    return list(session.scalars(statement, rows))
