"""Database growth per report, and whether retention stops it (README: "Retention").

Posts --reports UWB reports (4 ranges with rx/fp powers, as a DW1000 gateway sends them) to a
real server in arrays of 200, waits until each has its fix, and measures the database's size
before and after: bytes per report, the report and its fix with their indexes. Then deletes
every located report and fix (retention with a cutoff of now; on PostgreSQL a VACUUM, as
autovacuum would run) and posts the same number again, twice: how much more the database
takes after those two rounds than after the first is what it grows by under retention once it
holds the retained window (freed pages are reused). Prints a JSON list, one object per dialect.

    python bench/storage.py --json [--database-url postgresql+psycopg://...] [--reports 20000]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import httpx
from sqlalchemy import create_engine, text

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._server import BenchServer, fresh_postgres_schema  # noqa: E402
from tests.factories import ranges_for, square_room_deployment  # noqa: E402

TABLES = ("uwb_measurements", "positions", "latest_positions", "wifi_scans")


def size_bytes(engine) -> int:
    """Space the database has taken for these tables (free pages included: they are what a
    deletion gives back for reuse, not to the file system)."""
    with engine.connect() as c:
        if engine.dialect.name == "sqlite":
            c.execute(text("PRAGMA wal_checkpoint(TRUNCATE)"))
            return c.execute(text("PRAGMA page_count")).scalar() * c.execute(text("PRAGMA page_size")).scalar()
        return sum(c.execute(text(f"SELECT pg_total_relation_size('{t}')")).scalar() for t in TABLES)


def vacuum(engine) -> None:
    """What PostgreSQL's autovacuum does on its own after a deletion: mark the space reusable."""
    if engine.dialect.name == "postgresql":
        with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as c:
            for _ in range(2):  # a B-tree page emptied by one VACUUM is recycled by the next
                for table in TABLES:
                    c.execute(text(f"VACUUM {table}"))


def post_round(server: BenchServer, doc: dict, n: int, start_seq: int) -> None:
    site = doc["site"]["id"]
    with httpx.Client(base_url=server.base_url, headers=server.headers, timeout=60) as c:
        for first in range(0, n, 200):
            body = []
            for i in range(first, min(first + 200, n)):
                ranges = [{**r, "rx_power_dbm": -78.5, "fp_power_dbm": -80.25}
                          for r in ranges_for(doc, 1 + (i % 80) / 10, 1 + (i % 70) / 10)]
                body.append({"tag_id": f"{site}-t{i % 50}", "site_id": site, "timestamp": time.time(),
                             "gateway_id": "gw-bench", "seq": start_seq + i, "ranges": ranges})
            c.post("/api/v1/measurements/uwb", json=body).raise_for_status()


def wait_located(engine, expected: int) -> None:
    for _ in range(1200):
        with engine.connect() as c:
            if c.execute(text("SELECT count(*) FROM uwb_measurements WHERE located_at IS NULL")).scalar() == 0 and \
                    c.execute(text("SELECT count(*) FROM positions")).scalar() >= expected:
                return
        time.sleep(0.25)
    raise RuntimeError("reports were not located in time")


def measure(database_url: str | None, n: int) -> dict:
    with BenchServer(database_url, env={"LOCUS_RETENTION_INTERVAL_S": "1e9"}) as server:
        engine = create_engine(server.database_url)
        site = f"storage-{int(time.time())}"
        doc = square_room_deployment(site, tag_ids=tuple(f"{site}-t{i}" for i in range(50)))
        httpx.put(f"{server.base_url}/api/v1/sites/{site}/deployment", json=doc, headers=server.headers,
                  timeout=30).raise_for_status()
        empty = size_bytes(engine)
        post_round(server, doc, n, 0)
        wait_located(engine, n)
        first = size_bytes(engine)

        from app.storage.db import Database
        from app.storage.retention import RetentionPolicy, purge

        db = Database(server.database_url)
        policy = RetentionPolicy(measurements_days=1e-9, positions_days=1e-9)
        # Rounds of deleting the retained window and refilling it: under retention the size
        # with a window's worth of data stays where the first window left it.
        rounds = 3
        for round_ in range(1, rounds):
            purge(db, policy, now=datetime.now(timezone.utc) + timedelta(seconds=1))
            vacuum(engine)
            post_round(server, doc, n, round_ * n)
            wait_located(engine, n)
        last = size_bytes(engine)
        db.dispose()
        engine.dispose()
    per_report = (first - empty) / n
    return {"database": server.database_url.split(":")[0].split("+")[0], "reports": n,
            "bytes_per_report": round(per_report),
            "bytes_per_report_after_retention": round((last - first) / ((rounds - 1) * n)),
            "gb_per_day_at_200_reports_per_s": round(per_report * 200 * 86400 / 1e9, 2)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--database-url", default=None, help="PostgreSQL to measure beside SQLite (a new schema)")
    parser.add_argument("--reports", type=int, default=20_000)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results = [measure(None, args.reports)]
    if args.database_url:
        results.append(measure(fresh_postgres_schema(args.database_url), args.reports))
    print(json.dumps(results) if args.json else json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
