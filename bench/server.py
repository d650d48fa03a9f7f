"""End-to-end server figures over loopback (issue 9), on SQLite and PostgreSQL.

A real ``locus serve`` (its own process, keys on, one worker) with a 4-anchor room; in the same
run, per database:

- ``batched``: POSTs of 200 reports from 4 concurrent clients, reports/s until every fix has
  reached the websocket;
- ``single``: one report per POST from 8 concurrent clients, reports/s likewise;
- ``latency_ms``: measurement POST to its fix on a websocket, sampled while a steady
  ``--rate`` reports/s flows from other tags (p50, p95, p99); the flow comes from a process of
  its own, so the probe's timing never waits for the load generator's interpreter (gateways
  are other machines);
- ``fanout``: the same latency with ``--fanout`` more websocket clients subscribed that never
  read (raw sockets from the load process: a stalled dashboard);
- ``rss_mb``: the server's resident memory at start and end;
- ``health_requests_per_s``: the HTTP floor, GET /api/v1/health from the same 8 clients, so the
  single-report figure reads as a ratio against what the server does for an empty request;
- ``server_cpu_ms``: the server's CPU time (every worker process) per report in the batched and
  single phases and per health request: what the server itself spends, apart from the clients
  that share the machine.

Each figure is the median of ``--repeats`` runs (a fresh server and database each). With
``--workers N`` the server runs N worker processes, their fixes fanned out through the Redis at
``--redis-url`` (every worker's websocket clients see every fix).

Prints one JSON object ({"sqlite": {...}, "postgresql": {...}}; PostgreSQL is skipped when
``--postgres-url`` is unreachable).

    python bench/server.py --json [--postgres-url URL] [--seconds 8] [--rate 1000] [--fanout 100]
                                  [--workers 1] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._server import BenchServer, fresh_postgres_schema  # noqa: E402
from tests.factories import square_room_deployment, uwb_report  # noqa: E402

POSTGRES_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def _tree(pid: int) -> list[int]:
    """``pid`` and its descendants (a server's worker processes)."""
    parents: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += parents.get(p, [])
    return out


def rss_mb(pid: int) -> float:
    """Resident memory of the server, its workers included."""
    total_kb = 0
    for p in _tree(pid):
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total_kb += int(line.split()[1])
        except OSError:
            pass
    return round(total_kb / 1024, 1)


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of the server and its workers so far."""
    ticks = 0
    for p in _tree(pid):
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        ticks += int(fields[11]) + int(fields[12])
    return ticks / os.sysconf("SC_CLK_TCK")


class FixCounter:
    """A websocket reader counting the fixes of one site, and noting when each tag's fix came."""

    def __init__(self, ws_url: str):
        self.ws = connect(ws_url, max_size=None, legacy=True)
        self.ws.recv(timeout=5)  # the hello frame
        self.count = 0
        self.seen: dict[str, float] = {}
        self.waiting: dict[str, threading.Event] = {}
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        while not self.stop.is_set():
            try:
                frame = json.loads(self.ws.recv(timeout=0.5))
            except TimeoutError:
                continue
            except Exception:
                return
            if frame.get("type") == "positions":
                now = time.perf_counter()
                with self.lock:
                    self.count += len(frame["positions"]) + frame.get("superseded_fixes", 0)
                    for fix in frame["positions"]:
                        key = f"{fix['tag_id']}@{fix['timestamp']}"
                        self.seen[key] = now
                        if key in self.waiting:
                            self.waiting.pop(key).set()

    def expect(self, key: str) -> threading.Event:
        """An event set when the fix ``tag_id@timestamp`` arrives (at once if it has)."""
        arrived = threading.Event()
        with self.lock:
            if key in self.seen:
                arrived.set()
            else:
                self.waiting[key] = arrived
        return arrived

    def wait_for(self, total: int, timeout_s: float = 300.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.count < total and time.monotonic() < deadline:
            time.sleep(0.01)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.ws.close()


def _bodies(doc: dict, site: str, n: int, per_body: int, t0: float) -> list[list[dict]]:
    reports = [uwb_report(doc, f"{site}-t{j % 50}", 1 + (j % 80) / 10, 1 + (j % 70) / 10, timestamp=t0 + j * 0.01)
               for j in range(n)]
    return [reports[i:i + per_body] for i in range(0, n, per_body)]


def _post_all(base: str, headers: dict, bodies: list, clients: int) -> None:
    chunks = [bodies[k::clients] for k in range(clients)]

    def run(chunk):
        with httpx.Client(base_url=base, headers=headers, timeout=60) as c:
            for body in chunk:
                c.post("/api/v1/measurements/uwb", json=body).raise_for_status()

    with ThreadPoolExecutor(clients) as pool:
        list(pool.map(run, chunks))


def throughput(server: BenchServer, doc: dict, site: str, counter: FixCounter, *, reports: int, per_body: int,
               clients: int, t0: float) -> float:
    bodies = _bodies(doc, site, reports, per_body, t0)
    if per_body == 1:
        bodies = [b[0] for b in bodies]
    before = counter.count
    started, cpu_before = time.perf_counter(), cpu_s(server.pid)
    _post_all(server.base_url, server.headers, bodies, clients)
    counter.wait_for(before + reports)
    done = counter.count - before
    return (round(done / (time.perf_counter() - started), 1),
            round(1000 * (cpu_s(server.pid) - cpu_before) / max(done, 1), 3))


def _background_flow(base_url: str, headers: dict, doc: dict, site: str, rate: float, t0: float,
                     ws_url: str, idle_readers: int, ready, stop) -> None:
    """The load of a latency phase, in a process of its own (as gateways and dashboards are
    other machines, their work never shares the probe's interpreter): ``rate`` reports/s in
    20-report bodies from 50 tags, and ``idle_readers`` websocket clients that subscribe to the
    site and never read (they never ping either: a ping they cannot answer would only end them
    early). The websockets library reads 16 frames ahead for each and then stops, so the
    server's buffers for them fill as a stalled dashboard's would."""
    import socket
    import struct

    idle = [_idle_reader(ws_url) for _ in range(idle_readers)]
    ready.set()
    per_body = 20
    with httpx.Client(base_url=base_url, headers=headers, timeout=60) as c:
        j, next_at = 0, time.perf_counter()
        while not stop.is_set():
            body = [uwb_report(doc, f"{site}-bg{(j + k) % 50}", 1 + ((j + k) % 80) / 10, 2.0,
                               timestamp=t0 + (j + k) * 0.001) for k in range(per_body)]
            c.post("/api/v1/measurements/uwb", json=body)
            j += per_body
            next_at += per_body / rate
            time.sleep(max(0.0, next_at - time.perf_counter()))
    for sock in idle:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        sock.close()


def _idle_reader(ws_url: str):
    """A websocket that completes its handshake and then never reads: a raw socket, so no
    library thread drains it behind the bench's back."""
    import base64
    import socket
    from urllib.parse import urlsplit

    url = urlsplit(ws_url)
    sock = socket.create_connection((url.hostname, url.port), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET {url.path}?{url.query} HTTP/1.1\r\nHost: {url.hostname}:{url.port}\r\n"
                  f"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                  "Sec-WebSocket-Version: 13\r\n\r\n").encode())
    answer = b""
    while b"\r\n\r\n" not in answer:
        answer += sock.recv(4096)
    if not answer.startswith(b"HTTP/1.1 101"):
        raise RuntimeError(f"websocket refused: {answer[:80]!r}")
    return sock


def latency(server: BenchServer, doc: dict, site: str, counter: FixCounter, *, rate: float, seconds: float,
            t0: float, idle_readers: int = 0) -> dict:
    """p50/p95/p99 of POST -> fix on the websocket for probe reports, while ``rate`` reports/s
    of background traffic flow (and ``idle_readers`` stalled clients wait) from another
    process."""
    import multiprocessing

    spawn = multiprocessing.get_context("spawn")
    ready, stop = spawn.Event(), spawn.Event()
    ws_url = f"ws://127.0.0.1:{server.port}/api/v1/stream?site_id={site}&token={server.key}"
    flow = spawn.Process(target=_background_flow, args=(server.base_url, server.headers, doc, site, rate, t0, ws_url,
                                                        idle_readers, ready, stop), daemon=True)
    flow.start()
    if not ready.wait(60):
        raise RuntimeError("the background load did not start")
    samples = []
    with httpx.Client(base_url=server.base_url, headers=server.headers, timeout=60) as c:
        deadline = time.perf_counter() + seconds
        i = 0
        while time.perf_counter() < deadline:
            ts = t0 + 10_000 + i
            arrived = counter.expect(f"{site}-probe@{ts}")
            started = time.perf_counter()
            c.post("/api/v1/measurements/uwb", json=uwb_report(doc, f"{site}-probe", 3.0 + i % 4, 4.0, timestamp=ts))
            if arrived.wait(5):
                samples.append((counter.seen[f"{site}-probe@{ts}"] - started) * 1000)
            i += 1
            time.sleep(0.02)
    stop.set()
    flow.join(timeout=30)
    ms = np.array(samples)
    return {"p50": round(float(np.percentile(ms, 50)), 2), "p95": round(float(np.percentile(ms, 95)), 2),
            "p99": round(float(np.percentile(ms, 99)), 2), "samples": int(ms.size), "at_reports_per_s": rate}


def health_per_s(server: BenchServer, clients: int = 8, n: int = 2000) -> tuple[float, float]:
    def run(_):
        with httpx.Client(base_url=server.base_url, headers=server.headers, timeout=30) as c:
            for _ in range(n // clients):
                c.get("/api/v1/health")

    started, cpu_before = time.perf_counter(), cpu_s(server.pid)
    with ThreadPoolExecutor(clients) as pool:
        list(pool.map(run, range(clients)))
    return round(n / (time.perf_counter() - started), 1), round(1000 * (cpu_s(server.pid) - cpu_before) / n, 3)


def one_database(database_url: str | None, args) -> dict:
    env = {}
    if args.workers > 1:
        env = {"LOCUS_REDIS_URL": args.redis_url, "LOCUS_NAMESPACE": f"bench{os.getpid()}x{time.time_ns() % 10**6}"}
    with BenchServer(database_url, workers=args.workers, env=env) as server:
        site = f"bench-{int(time.time())}"
        doc = square_room_deployment(site, tag_ids=())
        httpx.put(f"{server.base_url}/api/v1/sites/{site}/deployment", json=doc, headers=server.headers,
                  timeout=30).raise_for_status()
        ws_url = f"ws://127.0.0.1:{server.port}/api/v1/stream?site_id={site}&token={server.key}"
        counter = FixCounter(ws_url)
        start_rss = rss_mb(server.pid)
        out = {"database": (database_url or "sqlite").split(":")[0].split("+")[0]}
        out["workers"] = args.workers
        batched, batched_cpu = throughput(server, doc, site, counter, reports=args.reports, per_body=200, clients=4,
                                          t0=1_000.0)
        out["batched"] = {"reports_per_s": batched, "per_post": 200, "clients": 4}
        single, single_cpu = throughput(server, doc, site, counter, reports=args.single_reports, per_body=1, clients=8,
                                        t0=100_000.0)
        out["single"] = {"reports_per_s": single, "per_post": 1, "clients": 8}
        out["health_requests_per_s"], health_cpu = health_per_s(server)
        out["server_cpu_ms"] = {"per_batched_report": batched_cpu, "per_single_report": single_cpu,
                                "per_health_request": health_cpu}
        out["latency_ms"] = latency(server, doc, site, counter, rate=args.rate, seconds=args.seconds, t0=200_000.0)
        fanned = latency(server, doc, site, counter, rate=args.rate, seconds=args.seconds, t0=400_000.0,
                         idle_readers=args.fanout)
        out["fanout"] = {"clients": args.fanout, "p50_ms": fanned["p50"], "p99_ms": fanned["p99"]}
        out["rss_mb"] = {"start": start_rss, "end": rss_mb(server.pid)}
        counter.close()
        return out


def median_of(runs: list[dict]) -> dict:
    """The runs' figures, each number the median over the runs (``repeats`` says how many)."""
    def merge(values):
        first = values[0]
        if isinstance(first, dict):
            return {k: merge([v[k] for v in values]) for k in first}
        if isinstance(first, (int, float)) and not isinstance(first, bool):
            return round(statistics.median(values), 3)
        return first

    return {**merge(runs), "repeats": len(runs)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--postgres-url", default=POSTGRES_URL)
    parser.add_argument("--reports", type=int, default=20_000, help="batched phase")
    parser.add_argument("--single-reports", type=int, default=3_000, help="one-per-POST phase")
    parser.add_argument("--rate", type=float, default=1000.0, help="background reports/s during the latency phases")
    parser.add_argument("--seconds", type=float, default=8.0, help="length of each latency phase")
    parser.add_argument("--fanout", type=int, default=100, help="extra websocket clients in the fan-out phase")
    parser.add_argument("--only", choices=("sqlite", "postgresql"), default=None)
    parser.add_argument("--workers", type=int, default=1, help="server worker processes (more than 1: Redis fan-out)")
    parser.add_argument("--redis-url", default="redis://127.0.0.1:6379/0")
    parser.add_argument("--repeats", type=int, default=3, help="runs per database; every figure is their median")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results = {}
    if args.only != "postgresql":
        results["sqlite"] = median_of([one_database(None, args) for _ in range(args.repeats)])
    if args.only != "sqlite":
        try:
            urls = [fresh_postgres_schema(args.postgres_url) for _ in range(args.repeats)]
        except Exception as exc:  # no PostgreSQL here: say so, keep the SQLite figures
            results["postgresql"] = {"skipped": f"{type(exc).__name__}: {exc}"}
        else:
            results["postgresql"] = median_of([one_database(url, args) for url in urls])
    print(json.dumps(results) if args.json else json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
