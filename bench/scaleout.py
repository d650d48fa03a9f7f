"""Scale-out figures (issue 14): reports/s located with 1 and 2 locator processes on one
PostgreSQL and NATS JetStream, and the measurement-to-websocket latency.

For each locator count: one ingestion process (`locus serve --role ingest`) and N locators
(`locus locate`) of a fresh installation (its own namespace and PostgreSQL schema). Throughput:
--reports reports of 64 tags posted in arrays of 200 by 4 client threads; reports/s until every
fix has come back on a websocket of the ingestion process. Latency: then, with 200 reports/s
flowing, single reports posted one at a time and timed to their fix on the websocket (p50, p95,
p99). Every process shares this machine's cores with the others and with the clients, so the
figures say how far it scales here, not on a machine with a core per process.

    python bench/scaleout.py --json --database-url postgresql+psycopg://postgres@127.0.0.1:5432/test
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
import uuid
from contextlib import ExitStack
from pathlib import Path

import httpx
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._server import BenchLocator, BenchServer, fresh_postgres_schema  # noqa: E402
from tests.factories import ranges_for, square_room_deployment  # noqa: E402

TAGS = 64


def reports(doc: dict, n: int, start: int) -> list[dict]:
    site = doc["site"]["id"]
    return [{"tag_id": f"{site}-t{i % TAGS}", "site_id": site, "timestamp": time.time(), "gateway_id": "gw-scale",
             "seq": start + i, "ranges": ranges_for(doc, 1 + (i % 80) / 10, 1 + (i % 70) / 10)} for i in range(n)]


def measure(database_url: str, nats_url: str, locators: int, n: int) -> dict:
    env = {"LOCUS_BROKER_URL": nats_url, "LOCUS_NAMESPACE": f"bench{uuid.uuid4().hex[:8]}", "LOCUS_PARTITIONS": "16"}
    url = fresh_postgres_schema(database_url)
    with ExitStack() as stack:
        server = stack.enter_context(BenchServer(url, env=env, role="ingest"))
        for _ in range(locators):
            stack.enter_context(BenchLocator(url, env))
        time.sleep(3)  # partitions shared out
        site = f"scale-{uuid.uuid4().hex[:6]}"
        doc = square_room_deployment(site, tag_ids=tuple(f"{site}-t{i}" for i in range(TAGS)))
        httpx.put(f"{server.base_url}/api/v1/sites/{site}/deployment", json=doc, headers=server.headers,
                  timeout=30).raise_for_status()
        ws = connect(f"ws://127.0.0.1:{server.port}/api/v1/stream?site_id={site}&token={server.key}", max_size=None,
                     legacy=True)
        ws.recv(timeout=10)
        received = [0]
        done = threading.Event()
        arrivals: dict[str, float] = {}

        def count() -> None:
            while not done.is_set():
                try:
                    frame = json.loads(ws.recv(timeout=1))
                except TimeoutError:
                    continue
                except Exception:  # closed at the end of the run
                    return
                for fix in frame.get("positions", []):
                    received[0] += 1
                    if fix["tag_id"].endswith("-probe"):
                        arrivals[f"{fix['timestamp']}"] = time.perf_counter()

        counter = threading.Thread(target=count, daemon=True)
        counter.start()
        bodies = [reports(doc, 200, k) for k in range(0, n, 200)]
        started = time.perf_counter()

        def post(part: list) -> None:
            with httpx.Client(base_url=server.base_url, headers=server.headers, timeout=60) as c:
                for body in part:
                    c.post("/api/v1/measurements/uwb", json=body).raise_for_status()

        threads = [threading.Thread(target=post, args=(bodies[k::4],)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        while received[0] < n and time.perf_counter() - started < 300:
            time.sleep(0.02)
        elapsed = time.perf_counter() - started
        throughput = received[0] / elapsed

        # Latency under a steady 200 reports/s.
        steady = threading.Event()

        def background() -> None:
            seq = 10 ** 9
            with httpx.Client(base_url=server.base_url, headers=server.headers, timeout=60) as c:
                while not steady.is_set():
                    c.post("/api/v1/measurements/uwb", json=reports(doc, 20, seq))
                    seq += 20
                    time.sleep(0.1)

        loader = threading.Thread(target=background, daemon=True)
        loader.start()
        latencies = []
        with httpx.Client(base_url=server.base_url, headers=server.headers, timeout=60) as c:
            for i in range(100):
                t_s = 2e9 + i
                sent = time.perf_counter()
                c.post("/api/v1/measurements/uwb", json={"tag_id": f"{site}-probe", "site_id": site, "timestamp": t_s,
                                                         "ranges": ranges_for(doc, 5, 5)}).raise_for_status()
                while f"{t_s}" not in arrivals and time.perf_counter() - sent < 10:
                    time.sleep(0.0005)
                if f"{t_s}" in arrivals:
                    latencies.append((arrivals[f"{t_s}"] - sent) * 1000)
                time.sleep(0.02)
        steady.set()
        done.set()
        ws.close()
    latencies.sort()
    pick = lambda q: round(latencies[min(len(latencies) - 1, int(q * len(latencies)))], 2)  # noqa: E731
    return {"locators": locators, "reports": n, "fixes_received": received[0],
            "reports_per_s": round(throughput, 1),
            "latency_ms": {"p50": round(statistics.median(latencies), 2), "p95": pick(0.95), "p99": pick(0.99),
                           "at_reports_per_s": 200}}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--database-url", default="postgresql+psycopg://postgres@127.0.0.1:5432/test")
    parser.add_argument("--nats-url", default="nats://127.0.0.1:4222")
    parser.add_argument("--reports", type=int, default=20_000)
    parser.add_argument("--locators", default="1,2")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results = [measure(args.database_url, args.nats_url, int(k), args.reports) for k in args.locators.split(",")]
    out = {"runs": results, "scaling": round(results[-1]["reports_per_s"] / results[0]["reports_per_s"], 2)}
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
