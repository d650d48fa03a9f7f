"""Every write of raw measurements, deduplicated on (gateway_id, seq) by the database.

Core statements on a Connection (the ingestion writer's hot path: no ORM unit of work)."""

from __future__ import annotations

import functools

from sqlalchemy import Connection, select
from sqlalchemy.dialects import postgresql, sqlite

from app.storage.models import Tag, UwbMeasurement, WifiScan

UWB, WIFI, TAGS = UwbMeasurement.__table__, WifiScan.__table__, Tag.__table__


_INSERTS = {"postgresql": postgresql.insert, "sqlite": sqlite.insert}


@functools.cache
def _statements(dialect: str) -> dict:
    """The hot path's statements, built once per dialect (building one costs more than
    executing it on a single row)."""
    insert = _INSERTS[dialect]
    return {
        "tags": insert(TAGS).on_conflict_do_nothing(index_elements=["id"]),
        "uwb": insert(UWB).returning(UWB.c.id, sort_by_parameter_order=True),
        "uwb_keyed": insert(UWB).on_conflict_do_nothing(index_elements=["gateway_id", "seq"])
        .returning(UWB.c.id, UWB.c.gateway_id, UWB.c.seq),
        "wifi": insert(WIFI).returning(WIFI.c.id, sort_by_parameter_order=True),
    }


def tag_sites(connection: Connection, tag_ids: set[str]) -> dict[str, str]:
    if not tag_ids:
        return {}
    return dict(connection.execute(select(TAGS.c.id, TAGS.c.site_id).where(TAGS.c.id.in_(tag_ids))).all())


def register_tags(connection: Connection, tags: dict[str, str]) -> None:
    """Insert tag -> site pairs that do not exist yet (a concurrent insert wins quietly)."""
    if tags:
        connection.execute(_statements(connection.dialect.name)["tags"],
                           [{"id": t, "site_id": s} for t, s in tags.items()])


def insert_uwb(connection: Connection, rows: list[dict]) -> list[int | None]:
    """Store reports; returns each row's new id, None for a repeated (gateway_id, seq)."""
    if not rows:
        return []
    ids: list[int | None] = [None] * len(rows)
    keyed, plain, seen = [], [], set()
    for i, r in enumerate(rows):
        if r["gateway_id"] is None or r["seq"] is None:
            plain.append(i)
        elif (r["gateway_id"], r["seq"]) not in seen:  # a repeat within these rows is a duplicate too
            seen.add((r["gateway_id"], r["seq"]))
            keyed.append(i)
    statements = _statements(connection.dialect.name)
    if plain:
        for i, new_id in zip(plain, connection.execute(statements["uwb"], [rows[i] for i in plain]).scalars()):
            ids[i] = new_id
    if keyed:
        statement = statements["uwb_keyed"]
        where = {(rows[i]["gateway_id"], rows[i]["seq"]): i for i in keyed}
        # One statement per chunk keeps RETURNING rows and parameters in one round trip.
        for start in range(0, len(keyed), 500):
            chunk = [rows[i] for i in keyed[start : start + 500]]
            for new_id, gateway_id, seq in connection.execute(statement.values(chunk)).all():
                ids[where[(gateway_id, seq)]] = new_id
    return ids


def insert_wifi(connection: Connection, rows: list[dict]) -> list[int]:
    if not rows:
        return []
    return list(connection.execute(_statements(connection.dialect.name)["wifi"], rows).scalars())
