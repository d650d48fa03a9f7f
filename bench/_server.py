"""A real Locus server for the benches: its own process, its own database, an admin key."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class BenchServer:
    """``locus serve`` on a free port; ``database_url`` None = a new SQLite file."""

    def __init__(self, database_url: str | None = None, *, workers: int = 1, env: dict[str, str] | None = None,
                 role: str | None = None, key: str | None = None):
        self.tmp = tempfile.mkdtemp(prefix="locus-bench-")
        self.database_url = database_url or f"sqlite:///{self.tmp}/bench.db"
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, "LOCUS_DATABASE_URL": self.database_url, "LOCUS_LOG_LEVEL": "warning",
                    **(env or {})}
        self.workers = workers
        self.role = role
        self.key = key or subprocess.run([sys.executable, "-m", "app.cli", "auth", "create-key", "--name",
                                          f"bench-{self.port}", "--scope", "admin"], env=self.env, cwd=REPO,
                                         capture_output=True, text=True, check=True).stdout.strip()
        self.headers = {"Authorization": f"Bearer {self.key}"}
        self.process = None

    def __enter__(self) -> BenchServer:
        role = ["--role", self.role] if self.role else []
        self.process = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(self.port),
                                         "--workers", str(self.workers), *role], env=self.env, cwd=REPO,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for _ in range(600):
            try:
                if httpx.get(f"{self.base_url}/api/v1/health", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError("bench server did not start")

    def __exit__(self, *exc) -> None:
        if self.process is not None:
            self.process.terminate()
            self.process.wait(timeout=30)

    @property
    def pid(self) -> int:
        return self.process.pid


def fresh_postgres_schema(url: str) -> str:
    """A new schema on the PostgreSQL at ``url``, as a URL whose search_path is that schema."""
    import uuid

    import psycopg

    schema = f"locus_bench_{uuid.uuid4().hex[:8]}"
    with psycopg.connect(url.replace("+psycopg", ""), autocommit=True) as conn:
        conn.execute(f'CREATE SCHEMA "{schema}"')
    return f"{url}?options=-csearch_path%3D{schema}"


class BenchLocator:
    """``locus locate`` on the same database and broker (no HTTP)."""

    def __init__(self, database_url: str, env: dict[str, str]):
        self.env = {**os.environ, "LOCUS_DATABASE_URL": database_url, "LOCUS_LOG_LEVEL": "info", **env}
        self.log = tempfile.NamedTemporaryFile(prefix="locus-locator-", suffix=".log", delete=False)
        self.process = None

    def __enter__(self) -> BenchLocator:
        self.process = subprocess.Popen([sys.executable, "-m", "app.cli", "locate"], env=self.env, cwd=REPO,
                                        stdout=self.log, stderr=subprocess.STDOUT)
        for _ in range(600):
            if "Locus locator on" in Path(self.log.name).read_text(errors="replace"):
                return self
            if self.process.poll() is not None:
                raise RuntimeError(Path(self.log.name).read_text()[-2000:])
            time.sleep(0.1)
        raise RuntimeError("bench locator did not start")

    def __exit__(self, *exc) -> None:
        if self.process is not None:
            self.process.terminate()
            self.process.wait(timeout=30)
