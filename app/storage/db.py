"""Engine, sessions, migrations to head, and what keeps a sick database from hanging the server.

Three mechanisms, each small:

- **Timeouts.** Connecting gives up after ``connect_timeout_s``; PostgreSQL cancels a statement
  after ``statement_timeout_s``; SQLite waits that long for a lock. A *frozen* PostgreSQL (a
  stopped process, a dead network path) answers nothing, not even a cancel, so a
  :class:`Watchdog` thread also cuts the socket of any connection checked out for longer than
  its deadline: the blocked thread gets an error at once instead of waiting forever.
- **A breaker** (:class:`DatabaseHealth`). When the database cannot be reached, every unit of
  work fails fast with :class:`DatabaseUnavailable` (a 503 with ``Retry-After``) instead of
  tying up a thread, and one background probe reconnects; the first successful probe closes
  the breaker, so service resumes by itself.
- **Errors in one type.** Connection-level failures become :class:`DatabaseUnavailable`;
  everything else propagates unchanged.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy import Connection, Engine, create_engine, event, exc, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

from app.errors import LocusError
from app.resources import MIGRATIONS_DIR

log = logging.getLogger("locus.db")


class DatabaseUnavailable(LocusError):
    """The database cannot be reached (or did not answer in time): 503 with Retry-After."""

    def __init__(self, reason: str, *, retry_after_s: int = 5):
        super().__init__(f"database unavailable: {reason}", status=503,
                         headers={"Retry-After": str(retry_after_s)})
        self.reason = reason


def normalise_database_url(url: str) -> str:
    """Accept what people paste: ``postgres://`` and ``postgresql://`` (Heroku, libpq style)
    become the psycopg 3 driver; a plain file path becomes a SQLite URL."""
    if "://" not in url:
        return f"sqlite:///{Path(url).expanduser().resolve()}"
    scheme, rest = url.split("://", 1)
    if scheme in ("postgres", "postgresql"):
        return f"postgresql+psycopg://{rest}"
    return url


class Watchdog:
    """Cuts the socket of a PostgreSQL connection checked out past its deadline.

    ``shutdown`` on the socket (through a duplicate of its descriptor) wakes the thread blocked
    reading it with an error; SQLAlchemy then discards the connection. The thread that holds
    the connection is never touched, so nothing is left half-done in Python: the transaction
    is lost, as it would be if the server had gone away.
    """

    def __init__(self, *, tick_s: float = 0.2):
        self._armed: dict[int, tuple[int, float]] = {}  # id(dbapi connection) -> (fd, deadline)
        self._lock = threading.Lock()
        self._tick_s = tick_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.cuts = 0

    def arm(self, dbapi_connection, deadline: float) -> None:
        try:
            fd = dbapi_connection.fileno()
        except Exception:  # closed already: nothing to watch
            return
        with self._lock:
            self._armed[id(dbapi_connection)] = (fd, deadline)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="locus-db-watchdog", daemon=True)
                self._thread.start()

    def disarm(self, dbapi_connection) -> None:
        with self._lock:
            self._armed.pop(id(dbapi_connection), None)

    def _run(self) -> None:
        while not self._stop.wait(self._tick_s):
            now = time.monotonic()
            with self._lock:
                late = [(key, fd) for key, (fd, deadline) in self._armed.items() if now > deadline]
                for key, _ in late:
                    del self._armed[key]
            for _, fd in late:
                self._cut(fd)

    def _cut(self, fd: int) -> None:
        try:
            dup = os.dup(fd)
        except OSError:
            return
        try:
            with socket.socket(fileno=dup) as sock:
                sock.shutdown(socket.SHUT_RDWR)
            self.cuts += 1
            log.warning("a database call overran its deadline; its connection was cut")
        except OSError:
            pass

    def close(self) -> None:
        self._stop.set()


class DatabaseHealth:
    """Up or down, with the reason; while down, one background probe reconnects."""

    def __init__(self, probe, *, interval_s: float = 1.0):
        self._probe = probe
        self._interval_s = interval_s
        self._lock = threading.Lock()
        self.up = True
        self.reason: str | None = None
        self.down_since: float | None = None
        self._prober: threading.Thread | None = None
        self._closed = threading.Event()

    def mark_down(self, reason: str) -> None:
        with self._lock:
            if self.up:
                log.error("database unreachable (%s); answering 503 until it returns", reason)
                self.up, self.reason, self.down_since = False, reason, time.time()
            if self._prober is None or not self._prober.is_alive():
                self._prober = threading.Thread(target=self._probe_until_up, name="locus-db-probe", daemon=True)
                self._prober.start()

    def mark_up(self) -> None:
        with self._lock:
            if not self.up:
                log.warning("database reachable again after %.1f s", time.time() - (self.down_since or time.time()))
            self.up, self.reason, self.down_since = True, None, None

    def _probe_until_up(self) -> None:
        while not self._closed.wait(self._interval_s):
            try:
                self._probe()
            except Exception as error:  # still down: keep the first reason, try again
                log.debug("database probe failed: %s", error)
                continue
            self.mark_up()
            return

    def close(self) -> None:
        self._closed.set()


def _connection_failure(error: BaseException) -> str | None:
    """Why ``error`` means the database is unreachable, or None when the server answered (a
    constraint, a bad statement: those are not outages)."""
    if isinstance(error, exc.TimeoutError):  # no pooled connection came free in time
        return "no database connection free in time"
    if isinstance(error, exc.DBAPIError):
        orig = error.orig
        if getattr(orig, "sqlstate", None) in ("57014",):  # statement_timeout
            return "a statement ran past LOCUS_DB_STATEMENT_TIMEOUT_S"
        if isinstance(error, (exc.OperationalError, exc.InterfaceError)) or error.connection_invalidated:
            if getattr(orig, "sqlstate", None) and not error.connection_invalidated:
                return None  # the server answered: a lock or deadlock, not an outage
            first_line = str(orig).strip().splitlines()[0] if str(orig).strip() else type(orig).__name__
            return first_line[:200]
    return None


def make_engine(database_url: str, *, connect_timeout_s: float = 3.0, statement_timeout_s: float = 10.0,
                watchdog: Watchdog | None = None) -> Engine:
    """An engine with the per-dialect settings Locus relies on."""
    if database_url.startswith("sqlite"):
        engine = create_engine(
            database_url, connect_args={"check_same_thread": False, "timeout": statement_timeout_s}
        )

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection, _record):  # pragma: no cover - driver hook
            cursor = dbapi_connection.cursor()
            cursor.execute("PRAGMA foreign_keys=ON")
            if ":memory:" not in database_url:
                cursor.execute("PRAGMA journal_mode=WAL")
                cursor.execute("PRAGMA synchronous=NORMAL")
            cursor.close()

        _serialise_sqlite_writers(engine)
        return engine

    engine = create_engine(
        database_url, pool_size=10, max_overflow=20, pool_timeout=min(5.0, statement_timeout_s),
        connect_args={"connect_timeout": max(2, round(connect_timeout_s))},
    )
    statement_timeout_ms = int(statement_timeout_s * 1000)

    @event.listens_for(engine, "connect")
    def _session_settings(dbapi_connection, _record):  # pragma: no cover - driver hook
        with dbapi_connection.cursor() as cursor:
            cursor.execute(f"SET statement_timeout = {statement_timeout_ms}")
        dbapi_connection.commit()

    if watchdog is not None:
        @event.listens_for(engine, "checkout")
        def _arm_and_ping(dbapi_connection, record, _proxy):
            watchdog.arm(dbapi_connection, time.monotonic() + _deadline_s(statement_timeout_s))
            if record.info.get("checked_out_before"):
                # SQLAlchemy's pre-ping runs before this hook, where the watchdog cannot see it;
                # this ping is armed, so a frozen server cannot hold it.
                try:
                    with dbapi_connection.cursor() as cursor:
                        cursor.execute("SELECT 1")
                    dbapi_connection.rollback()
                except Exception as error:
                    watchdog.disarm(dbapi_connection)
                    raise exc.DisconnectionError(str(error)) from error
            record.info["checked_out_before"] = True

        @event.listens_for(engine, "checkin")
        def _disarm(dbapi_connection, _record):
            if dbapi_connection is not None:
                watchdog.disarm(dbapi_connection)

        @event.listens_for(engine, "invalidate")
        def _disarm_invalidated(dbapi_connection, _record, _exception):
            if dbapi_connection is not None:
                watchdog.disarm(dbapi_connection)
    return engine


class _WriterTurn:
    """One SQLite writer at a time within a process, released from whichever thread returns
    the connection to the pool.

    FastAPI runs a sync endpoint and the teardown of its session dependency on different
    threadpool threads, so the thread that writes first is often not the one that commits:
    an ``RLock`` (owned by a thread) then cannot be released and every writer waits forever.
    The turn belongs to the process's current writing thread and counts its connections, so a
    thread that writes on a second connection while its first is still open goes ahead (SQLite's
    own lock orders those two), and any thread can give a turn back. A turn not given back
    within ``wait_s`` (a connection leaked without being checked in) is overridden with a
    warning: writers then fall back to SQLite's busy handler instead of waiting forever."""

    def __init__(self, wait_s: float):
        self._wait_s = wait_s
        self._free = threading.Condition()
        self._thread: int | None = None
        self._count = 0

    def take(self) -> None:
        me = threading.get_ident()
        deadline = time.monotonic() + self._wait_s
        with self._free:
            while self._count and self._thread != me:
                left = deadline - time.monotonic()
                if left <= 0:
                    log.warning("a SQLite write turn was not given back within %.0f s; going ahead", self._wait_s)
                    self._count = 0
                    break
                self._free.wait(left)
            self._thread = me
            self._count += 1

    def give(self) -> None:
        with self._free:
            if self._count:
                self._count -= 1
            if not self._count:
                self._thread = None
                self._free.notify_all()


def _serialise_sqlite_writers(engine: Engine, *, wait_s: float = 60.0) -> None:
    """Writers of one process take turns (:class:`_WriterTurn`) before SQLite's own lock.

    SQLite allows one writer at a time; the others wait in its busy handler, which *sleeps*
    (1, 2, 5, 10 ... 100 ms) between tries: with eight request threads writing at once that
    sleep, not the work, set the pace (112 single-report requests/s measured). Taking a turn
    in Python first makes the waiting writer wake the moment the previous one is done. The
    turn is taken just before a transaction's first write (the sqlite3 module begins the
    transaction there, so earlier reads never hold a stale snapshot) and given back when the
    connection goes back to the pool, after its commit or rollback. Other processes on the
    same file still meet SQLite's busy handler; several workers on SQLite is not the setup for
    load (PostgreSQL is)."""
    turn = _WriterTurn(wait_s)
    writes = ("INSERT", "UPDATE", "DELETE", "REPLAC")

    @event.listens_for(engine, "before_cursor_execute")
    def _take_turn(conn, _cursor, statement, _parameters, _context, _executemany):
        record = conn.connection._connection_record
        if record is not None and not record.info.get("writing") and statement.lstrip()[:6].upper() in writes:
            turn.take()
            record.info["writing"] = True

    def _give_back(_dbapi_connection, record, *_):
        if record is not None and record.info.pop("writing", False):
            turn.give()

    event.listen(engine, "checkin", _give_back)
    event.listen(engine, "invalidate", _give_back)


_local = threading.local()


def _deadline_s(default_s: float) -> float:
    """How long this thread's current unit of work may hold a connection (+1 s for the server's
    own statement timeout to answer first)."""
    return getattr(_local, "timeout_s", None) or default_s + 1.0


def alembic_config(database_url: str) -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("sqlalchemy.url", database_url.replace("%", "%%"))
    return config


def migrate_to_head(engine: Engine) -> None:
    """Bring the schema to the newest migration (idempotent, safe on every start)."""
    config = alembic_config(engine.url.render_as_string(hide_password=False))
    with _long_work(3600.0), engine.begin() as connection:
        if connection.dialect.name == "postgresql":
            # A migration may rewrite a big table: no statement timeout for it.
            connection.execute(text("SET LOCAL statement_timeout = 0"))
            # Several workers start at once: let one migrate while the others wait.
            connection.execute(text("SELECT pg_advisory_xact_lock(74210001)"))
        config.attributes["connection"] = connection
        command.upgrade(config, "head")


@contextmanager
def _long_work(timeout_s: float | None):
    previous = getattr(_local, "timeout_s", None)
    _local.timeout_s = timeout_s
    try:
        yield
    finally:
        _local.timeout_s = previous


class Database:
    """The engine, a session factory and the database's health; one per process."""

    def __init__(self, database_url: str, *, connect_timeout_s: float = 3.0, statement_timeout_s: float = 10.0,
                 retry_after_s: int = 5):
        self.url = normalise_database_url(database_url)
        self.retry_after_s = retry_after_s
        is_sqlite = self.url.startswith("sqlite")
        self.watchdog = None if is_sqlite else Watchdog()
        self.engine = make_engine(self.url, connect_timeout_s=connect_timeout_s,
                                  statement_timeout_s=statement_timeout_s, watchdog=self.watchdog)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)
        self.health = DatabaseHealth(self._probe)

    @property
    def dialect(self) -> str:
        return self.engine.dialect.name

    @property
    def safe_url(self) -> str:
        return make_url(self.url).render_as_string(hide_password=True)

    def _probe(self) -> None:
        with self.engine.connect() as connection:
            connection.execute(text("SELECT 1"))

    def check(self) -> None:
        """Raise :class:`DatabaseUnavailable` unless the database answers now."""
        self._guard()
        try:
            self._probe()
        except Exception as error:
            self._raise_if_unreachable(error)
            raise

    def _guard(self) -> None:
        if not self.health.up:
            from app import metrics

            metrics.database_errors.labels("breaker_open").inc()
            raise DatabaseUnavailable(self.health.reason or "unreachable", retry_after_s=self.retry_after_s)

    def _raise_if_unreachable(self, error: BaseException) -> None:
        reason = _connection_failure(error)
        if reason is None:
            return
        from app import metrics

        metrics.database_errors.labels("timeout" if "timeout" in reason or "in time" in reason else "unreachable").inc()
        if self.dialect == "postgresql" and "statement_timeout" not in reason:
            self.health.mark_down(reason)
        raise DatabaseUnavailable(reason, retry_after_s=self.retry_after_s) from error

    @contextmanager
    def unit_of_work(self, *, timeout_s: float | None = None) -> Iterator[Session]:
        """A session that commits when the block ends and rolls back on any error.

        Fails fast with :class:`DatabaseUnavailable` while the database is known to be down,
        and raises it when the database turns out to be unreachable. ``timeout_s`` lengthens the
        deadline for long work done in this thread (imports, recovery)."""
        self._guard()
        try:
            with _long_work(timeout_s), self.sessions() as session:
                with session.begin():
                    yield session
        except (exc.DBAPIError, exc.TimeoutError) as error:
            self._raise_if_unreachable(error)
            raise

    @contextmanager
    def transaction(self, *, timeout_s: float | None = None) -> Iterator[Connection]:
        """A Core connection in a transaction, for hot paths that need no ORM session (the
        ingestion writer, the locator's store): committed when the block ends, with the same
        fail-fast and error mapping as :meth:`unit_of_work`."""
        self._guard()
        try:
            with _long_work(timeout_s), self.engine.begin() as connection:
                yield connection
        except (exc.DBAPIError, exc.TimeoutError) as error:
            self._raise_if_unreachable(error)
            raise

    def dispose(self) -> None:
        self.health.close()
        if self.watchdog is not None:
            self.watchdog.close()
        self.engine.dispose()


class SingletonLock:
    """Held by one process of an installation at a time, and given up when the process dies:
    a PostgreSQL session-level advisory lock on a connection of its own, or an ``flock`` on a
    file beside the SQLite database. For work only one process may do, such as holding the
    MQTT subscription whose client id the broker keeps the session under."""

    def __init__(self, db: Database, name: str):
        import hashlib

        self._db = db
        self.name = name
        self._key = int.from_bytes(hashlib.sha256(f"locus:{name}".encode()).digest()[:8], "big", signed=True)
        self._connection = None
        self._file = None

    def try_acquire(self) -> bool:
        if self.held:
            return True
        if self._db.dialect == "postgresql":
            return self._try_postgres()
        return self._try_file()

    @property
    def held(self) -> bool:
        return self._connection is not None or self._file is not None

    def _try_postgres(self) -> bool:
        import psycopg

        conninfo = make_url(self._db.url).set(drivername="postgresql").render_as_string(hide_password=False)
        try:
            connection = psycopg.connect(conninfo, autocommit=True, connect_timeout=3, keepalives=1,
                                         keepalives_idle=10, keepalives_interval=5, keepalives_count=3)
        except psycopg.Error as error:
            log.debug("singleton %s: cannot connect (%s)", self.name, error)
            return False
        try:
            got = connection.execute("SELECT pg_try_advisory_lock(%s)", (self._key,)).fetchone()[0]
        except psycopg.Error:
            connection.close()
            return False
        if not got:
            connection.close()
            return False
        self._connection = connection
        return True

    def _try_file(self) -> bool:
        import fcntl

        database = make_url(self._db.url).database
        if not database or database == ":memory:":
            self._file = True  # one process only, by construction
            return True
        handle = open(f"{database}.{self.name}.lock", "a+")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            return False
        self._file = handle
        return True

    def still_held(self) -> bool:
        """False once the lock is known lost (its database connection broke)."""
        if self._connection is None:
            return self.held
        try:
            self._connection.execute("SELECT 1")
            return True
        except Exception:
            self.release()
            return False

    def release(self) -> None:
        if self._connection is not None:
            try:
                self._connection.close()
            except Exception:
                pass
            self._connection = None
        if self._file is not None and self._file is not True:
            self._file.close()
        self._file = None
