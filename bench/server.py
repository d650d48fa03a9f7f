"""End-to-end server figures: POST -> websocket latency and located fixes per second.

Starts a real server (uvicorn, SQLite or --database-url) in this process's child, imports a
4-anchor room, and measures in the same run:
- latency: one report posted, time until its fix arrives on the websocket (median, p95);
- throughput: reports posted in arrays of --batch, fixes/s until all arrive on the websocket;
- the HTTP floor: GET /api/v1/health requests/s on the same server and client, so the
  throughput reads as a ratio against what the server does for an empty request.
Prints one JSON object.

    python bench/server.py --json [--database-url URL] [--reports 20000] [--batch 200]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.factories import square_room_deployment, uwb_report  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_healthy(url: str) -> None:
    for _ in range(300):
        try:
            if httpx.get(f"{url}/api/v1/health", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError("server did not start")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--database-url", default=None)
    parser.add_argument("--reports", type=int, default=20_000)
    parser.add_argument("--batch", type=int, default=200)
    parser.add_argument("--latency-samples", type=int, default=200)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    tmp = tempfile.mkdtemp()
    url_db = args.database_url or f"sqlite:///{tmp}/bench.db"
    port = free_port()
    env = {**os.environ, "LOCUS_DATABASE_URL": url_db, "LOCUS_LOG_LEVEL": "warning"}
    # As deployed: keys on, an admin key for the bench's own requests.
    key = subprocess.run([sys.executable, "-m", "app.cli", "auth", "create-key", "--name", f"bench-{port}",
                          "--scope", "admin"], env=env, capture_output=True, text=True, check=True).stdout.strip()
    server = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(base)
        site = f"bench-{int(time.time())}"
        doc = square_room_deployment(site)
        client = httpx.Client(base_url=base, timeout=30, headers={"Authorization": f"Bearer {key}"})
        client.put(f"/api/v1/sites/{site}/deployment", json=doc).raise_for_status()
        ws = connect(f"ws://127.0.0.1:{port}/api/v1/stream?site_id={site}&token={key}", max_size=None, legacy=True)
        ws.recv(timeout=5)

        latencies_ms = []
        for i in range(args.latency_samples):
            started = time.perf_counter()
            client.post("/api/v1/measurements/uwb",
                        json=uwb_report(doc, f"{site}-lat", 2 + (i % 6), 3.0, timestamp=1000.0 + i))
            while True:
                frame = json.loads(ws.recv(timeout=5))
                if frame["type"] == "positions":
                    break
            latencies_ms.append((time.perf_counter() - started) * 1000)

        bodies = []
        for start in range(0, args.reports, args.batch):
            bodies.append([uwb_report(doc, f"{site}-t{j % 50}", 1 + (j % 80) / 10, 1 + (j % 70) / 10,
                                      timestamp=5000.0 + j) for j in range(start, min(start + args.batch, args.reports))])
        received = 0
        done = threading.Event()

        dropped = 0

        def count() -> None:
            nonlocal received, dropped
            try:
                while received + dropped < args.reports:
                    frame = json.loads(ws.recv(timeout=30))
                    dropped = max(dropped, frame.get("superseded_fixes", 0))
                    if frame["type"] == "positions":
                        received += len(frame["positions"])
            finally:
                done.set()

        counter = threading.Thread(target=count, daemon=True)
        started = time.perf_counter()
        counter.start()
        for body in bodies:
            client.post("/api/v1/measurements/uwb", json=body).raise_for_status()
        done.wait(timeout=300)
        elapsed = time.perf_counter() - started
        fixes_per_s = received / elapsed

        started = time.perf_counter()
        n_health = 500
        for _ in range(n_health):
            client.get("/api/v1/health")
        health_per_s = n_health / (time.perf_counter() - started)
        requests_per_s = len(bodies) / elapsed
        out = {
            "database": url_db.split(":")[0],
            "latency_ms": {"median": round(statistics.median(latencies_ms), 2),
                           "p95": round(sorted(latencies_ms)[int(0.95 * len(latencies_ms)) - 1], 2)},
            "throughput": {"reports": args.reports, "fixes_received": received, "fixes_superseded": dropped, "batch": args.batch, "fixes_per_s": round(fixes_per_s, 1),
                           "ingest_requests_per_s": round(requests_per_s, 1),
                           "health_requests_per_s": round(health_per_s, 1),
                           "ingest_request_cost_vs_health": round(health_per_s / requests_per_s, 2)},
        }
        print(json.dumps(out) if args.json else json.dumps(out, indent=2))
    finally:
        server.terminate()
        server.wait(timeout=20)


if __name__ == "__main__":
    main()
