"""Group commit: the writes of many threads stored in one transaction.

A commit costs far more than an insert (SQLite writes every page the transaction touched to
its WAL; PostgreSQL flushes its WAL), and the hot path writes twice per report: the report
when it is posted, its fix when it is located. With gateways posting one report per request
and the locator storing small batches, committing each alone made the commits, not the work,
set the pace. Threads hand their writes to one writer thread and wait; the writer takes
everything waiting, applies it in one transaction and then answers each with its result. A
write is answered only once committed (a 202 still means stored). If a group's transaction
fails, each write is retried in a transaction of its own, so one bad write never takes its
neighbours down. One writer also means SQLite's single write lock is never fought over.

Writes of one registered kind (:meth:`GroupWriter.merging`) are applied together: one call
over every waiting caller's payload, so eight gateways posting one report each cost one
INSERT of eight rows, not eight statements (a statement's fixed cost is most of a one-row
insert).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import Connection

from app.storage.db import Database

log = logging.getLogger("locus.storage")


@dataclass
class WriteJob:
    """One caller's writes: ``apply(connection)`` runs inside the group's transaction and
    returns the caller's result; ``size`` (rows) bounds how much one group takes. A job of a
    merging kind carries ``payload`` instead, applied with the other jobs of its kind."""

    apply: Callable[[Connection], Any] | None
    size: int = 1
    kind: str | None = None
    payload: Any = None
    future: Future = field(default_factory=Future)


class GroupWriter:
    def __init__(self, db: Database, *, max_rows: int = 20_000, timeout_s: float = 120.0):
        self._db = db
        self._max_rows = max_rows
        self._timeout_s = timeout_s
        self._jobs: queue.Queue[WriteJob | None] = queue.Queue()
        self._merged: dict[str, Callable[[Connection, list], list]] = {}
        self._thread = threading.Thread(target=self._run, name="locus-writer", daemon=True)
        self._thread.start()
        self.groups = 0
        self.jobs = 0

    def merging(self, kind: str, apply_many: Callable[[Connection, list], list]) -> None:
        """Register ``kind``: ``apply_many(connection, payloads)`` applies the payloads of every
        waiting ``write_merged(kind, ...)`` at once, in their order, and returns one result per
        payload."""
        self._merged[kind] = apply_many

    def write(self, apply: Callable[[Connection], Any], *, size: int = 1) -> Any:
        """Run ``apply`` in the next group's transaction and return its result once committed
        (blocking); raises what the transaction raised."""
        return self._submit(WriteJob(apply, size))

    def write_merged(self, kind: str, payload: Any, *, size: int = 1) -> Any:
        """Like :meth:`write`, for a payload of a kind registered with :meth:`merging`."""
        if kind not in self._merged:
            raise KeyError(f"no merged write kind {kind!r}")
        return self._submit(WriteJob(None, size, kind, payload))

    def _submit(self, job: WriteJob) -> Any:
        self._jobs.put(job)
        return job.future.result(timeout=self._timeout_s)

    def _run(self) -> None:
        while True:
            first = self._jobs.get()
            if first is None:
                return
            group, rows = [first], first.size
            while rows < self._max_rows:
                try:
                    job = self._jobs.get_nowait()
                except queue.Empty:
                    break
                if job is None:
                    self._jobs.put(None)
                    break
                group.append(job)
                rows += job.size
            self._store(group)

    def _apply(self, connection: Connection, group: list[WriteJob]) -> list:
        """Every job's result: plain jobs one by one, each merging kind in one call at the
        place of its first job."""
        results: list = [None] * len(group)
        by_kind: dict[str, list[int]] = {}
        for i, job in enumerate(group):
            if job.kind is not None:
                by_kind.setdefault(job.kind, []).append(i)
        done: set[str] = set()
        for i, job in enumerate(group):
            if job.kind is None:
                results[i] = job.apply(connection)
            elif job.kind not in done:
                done.add(job.kind)
                where = by_kind[job.kind]
                merged = self._merged[job.kind](connection, [group[k].payload for k in where])
                if len(merged) != len(where):
                    raise RuntimeError(f"merged write {job.kind!r} gave {len(merged)} results for {len(where)}")
                for k, result in zip(where, merged):
                    results[k] = result
        return results

    def _store(self, group: list[WriteJob]) -> None:
        try:
            with self._db.transaction() as connection:
                results = self._apply(connection, group)
        except BaseException as error:
            if len(group) == 1:
                group[0].future.set_exception(error)
                return
            for job in group:  # alone, so that only the job at fault fails
                self._store([job])
            return
        self.groups += 1
        self.jobs += len(group)
        for job, result in zip(group, results):
            job.future.set_result(result)

    def close(self) -> None:
        self._jobs.put(None)
        self._thread.join(timeout=10)
