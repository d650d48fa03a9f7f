"""Shared fixtures: a real server over real HTTP, on SQLite and (when reachable) PostgreSQL.

PostgreSQL is tried at ``LOCUS_TEST_POSTGRES_URL`` (default: the local ``test`` database);
each session gets a fresh schema. In CI (``CI`` set) an unreachable PostgreSQL fails the run
instead of skipping, so both dialects are always covered there.
"""

from __future__ import annotations

import asyncio
import os
import socket
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

POSTGRES_URL = os.environ.get("LOCUS_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
REPO_ROOT = Path(__file__).resolve().parents[1]
DATASETS_DIR = Path(os.environ.get("LOCUS_DATASETS_DIR", REPO_ROOT.parent / "shared" / "datasets"))


def postgres_reachable() -> bool:
    import psycopg

    try:
        with psycopg.connect(POSTGRES_URL.replace("+psycopg", ""), connect_timeout=3):
            return True
    except psycopg.Error:
        return False


@pytest.fixture(scope="session")
def postgres_schema_url():
    """A URL on a fresh PostgreSQL schema, dropped at the end of the session."""
    if not postgres_reachable():
        if os.environ.get("CI"):
            pytest.fail(f"PostgreSQL unreachable at {POSTGRES_URL} (CI must test both dialects)")
        pytest.skip(f"PostgreSQL unreachable at {POSTGRES_URL}")
    import psycopg

    schema = f"locus_test_{os.getpid()}_{uuid.uuid4().hex[:6]}"
    plain = POSTGRES_URL.replace("+psycopg", "")
    with psycopg.connect(plain, autocommit=True) as conn:
        conn.execute(f'CREATE SCHEMA "{schema}"')
    yield f"{POSTGRES_URL}?options=-csearch_path%3D{schema}"
    with psycopg.connect(plain, autocommit=True) as conn:
        conn.execute(f'DROP SCHEMA "{schema}" CASCADE')


@pytest.fixture(scope="session", params=["sqlite", "postgresql"])
def database_url(request, tmp_path_factory):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path_factory.mktemp('db') / 'locus.db'}"
    return request.getfixturevalue("postgres_schema_url")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class LiveServer:
    base_url: str
    app: object
    dialect: str
    database_url: str
    # An admin key for the server (None when it runs with LOCUS_AUTH=off).
    admin_key: str | None = None

    @property
    def ws_url(self) -> str:
        return self.base_url.replace("http://", "ws://")

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.admin_key}"} if self.admin_key else {}

    def key(self, scope: str, *, site_id: str | None = None) -> str:
        """A new key of ``scope`` (optionally bound to ``site_id``) on this server's database."""
        return make_key(self.database_url, scope=scope, site_id=site_id)

    @property
    def services(self):
        return self.app.state.services


def make_key(database_url: str, *, scope: str, site_id: str | None = None) -> str:
    """A new API key straight in the database (as ``locus auth create-key`` makes one)."""
    from app.auth.service import create_key
    from app.storage.db import Database, migrate_to_head

    db = Database(database_url)
    try:
        migrate_to_head(db.engine)
        with db.unit_of_work() as session:
            return create_key(session, name=f"test-{scope}-{uuid.uuid4().hex[:8]}", scope=scope,
                              site_id=site_id).secret
    finally:
        db.dispose()


def start_server(database_url: str, *, auth: str = "on", **settings):
    """A real server in a thread; with ``auth="on"`` (the default, as ``locus serve``) it comes
    with an admin key (``LiveServer.admin_key``)."""
    import uvicorn

    from app.cli import websocket_options
    from app.config import Settings
    from app.main import create_app

    port = free_port()
    admin_key = make_key(database_url, scope="admin") if auth == "on" else None
    app_settings = Settings(database_url=database_url, port=port, auth=auth, **settings)
    app = create_app(app_settings)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           **websocket_options(app_settings)))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    base_url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base_url}/api/v1/health", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.05)
    else:
        raise RuntimeError("test server did not start")
    return server, thread, LiveServer(base_url, app, database_url.split(":")[0].split("+")[0], database_url, admin_key)


@pytest.fixture(scope="session")
def live_server(database_url):
    """A real Locus server (uvicorn on a free port) on a fresh database, per dialect."""
    server, thread, live = start_server(database_url)
    yield live
    server.should_exit = True
    thread.join(timeout=10)


@pytest.fixture
def client(live_server):
    """An HTTP client of the shared server, with its admin key."""
    with httpx.Client(base_url=live_server.base_url, timeout=10, headers=live_server.headers) as c:
        yield c


@pytest.fixture
def site_id() -> str:
    """A site id no other test uses (tests share one server per dialect)."""
    return f"site-{uuid.uuid4().hex[:10]}"


def drain(live_server: LiveServer) -> None:
    """Wait until the server has located, stored and published everything posted so far."""
    services = live_server.services
    loop = services_loop(live_server)
    asyncio.run_coroutine_threadsafe(services.locator.drain(), loop).result(timeout=30)


def wait_models_ready(client, site_id: str, *, timeout_s: float = 120.0, until=None) -> dict:
    """The site's model status once its models serve its current version (and ``until(status)``
    holds, when given); fails on a failed fit or after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        status = client.get(f"/api/v1/sites/{site_id}/models").json()
        if status["status"] == "ready" and status["serving_version"] == status["site_version"] \
                and (until is None or until(status)):
            return status
        assert status["status"] != "failed" and time.monotonic() < deadline, status
        time.sleep(0.05)


def services_loop(live_server: LiveServer):
    return live_server.services.locator._task.get_loop()


@pytest.fixture(scope="session")
def datasets_dir() -> Path:
    return DATASETS_DIR


class ServerProcess:
    """``locus serve`` as its own process (for what a thread cannot show: SIGKILL, real logs).

    Output goes to ``log_path``; ``kill()`` is SIGKILL, with no chance to clean up."""

    def __init__(self, database_url: str, log_path: Path, *, env: dict[str, str] | None = None, workers: int = 1,
                 role: str | None = None):
        """``role``: ``ingest`` for ``locus serve --role ingest``, ``locate`` for ``locus locate``
        (no HTTP: started once its log says so)."""
        self.database_url = database_url
        self.workers = workers
        self.role = role
        self.log_path = log_path
        self.port = free_port()
        self.env = {**os.environ, "LOCUS_LOG_LEVEL": "info", **(env or {})}
        self.process = None
        self.base_url = f"http://127.0.0.1:{self.port}"

    def start(self, *, timeout_s: float = 60.0) -> ServerProcess:
        import subprocess
        import sys

        log = open(self.log_path, "ab")
        if self.role == "locate":
            argv = ["locate", "--database-url", self.database_url]
        else:
            argv = ["serve", "--port", str(self.port), "--database-url", self.database_url, "--workers", str(self.workers)]
            argv += ["--role", self.role] if self.role else []
        started_lines = self.log.count("Locus locator on") if self.log_path.exists() else 0
        self.process = subprocess.Popen([sys.executable, "-m", "app.cli", *argv], stdout=log, stderr=subprocess.STDOUT,
                                        env=self.env, cwd=REPO_ROOT)
        log.close()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"server exited with {self.process.returncode}: {self.log_path.read_text()[-2000:]}")
            if self.role == "locate":
                if self.log.count("Locus locator on") > started_lines:
                    return self
                time.sleep(0.1)
                continue
            try:
                if httpx.get(f"{self.base_url}/api/v1/health", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                time.sleep(0.1)
        raise RuntimeError("server did not come up")

    def kill(self) -> None:
        import signal

        self.process.send_signal(signal.SIGKILL)
        self.process.wait(timeout=30)

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=20)
            except Exception:
                self.kill()

    @property
    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


@pytest.fixture(params=["sqlite", "postgresql"])
def fresh_database_url(request, tmp_path):
    """A database of its own for one test (a new SQLite file, or a new PostgreSQL schema)."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'own.db'}"
        return
    if not postgres_reachable():
        if os.environ.get("CI"):
            pytest.fail(f"PostgreSQL unreachable at {POSTGRES_URL} (CI must test both dialects)")
        pytest.skip(f"PostgreSQL unreachable at {POSTGRES_URL}")
    import psycopg

    schema = f"locus_own_{os.getpid()}_{uuid.uuid4().hex[:6]}"
    plain = POSTGRES_URL.replace("+psycopg", "")
    with psycopg.connect(plain, autocommit=True) as conn:
        conn.execute(f'CREATE SCHEMA "{schema}"')
    yield f"{POSTGRES_URL}?options=-csearch_path%3D{schema}"
    with psycopg.connect(plain, autocommit=True) as conn:
        conn.execute(f'DROP SCHEMA "{schema}" CASCADE')


class OwnPostgres:
    """A PostgreSQL instance of the test's own (initdb and pg_ctl from the installed packages, on
    a free port), to stop, start, freeze and thaw. The machine's shared PostgreSQL is never
    touched. As root, the server runs as the ``postgres`` user (initdb refuses root)."""

    def __init__(self):
        import glob
        import tempfile

        bins = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"))
        if not bins:
            pytest.skip("PostgreSQL server binaries (initdb, pg_ctl) are not installed")
        self.bin = Path(bins[-1]).parent
        self.port = free_port()
        self.dir = Path(tempfile.mkdtemp(prefix="locus-pg-"))
        self.data = self.dir / "data"
        self.as_postgres = os.geteuid() == 0
        if self.as_postgres:
            import shutil

            shutil.chown(self.dir, "postgres", "postgres")
        self.dir.chmod(0o755)
        self._run(str(self.bin / "initdb"), "-D", str(self.data), "-U", "postgres", "--auth=trust", "-E", "UTF8",
                  "--no-sync")
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def _run(self, *argv: str, check: bool = True):
        import subprocess

        command = ["runuser", "-u", "postgres", "--", *argv] if self.as_postgres else list(argv)
        return subprocess.run(command, capture_output=True, text=True, check=check, timeout=120)

    def start(self) -> None:
        options = f"-p {self.port} -c listen_addresses=127.0.0.1 -k {self.dir} -c fsync=off"
        self._run(str(self.bin / "pg_ctl"), "-D", str(self.data), "-o", options, "-l", str(self.dir / "log"),
                  "-w", "start")

    def stop(self) -> None:
        self.thaw()
        self._run(str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", "immediate", "-w", "stop", check=False)

    def _pids(self) -> list[int]:
        import subprocess

        postmaster = int((self.data / "postmaster.pid").read_text().split()[0])
        children = subprocess.run(["pgrep", "-P", str(postmaster)], capture_output=True, text=True).stdout.split()
        return [postmaster, *map(int, children)]

    def freeze(self) -> None:
        """SIGSTOP every process of the instance: connections stay open, nothing answers."""
        import signal

        for pid in self._pids():
            os.kill(pid, signal.SIGSTOP)

    def thaw(self) -> None:
        import signal

        if (self.data / "postmaster.pid").exists():
            for pid in self._pids():
                try:
                    os.kill(pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass

    def destroy(self) -> None:
        import shutil

        self.stop()
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture
def own_postgres():
    pg = OwnPostgres()
    pg.start()
    yield pg
    pg.destroy()
