"""GET /metrics (CONTRACT §9): Prometheus text, locus_ names, behind a read key, and the
installation's totals however many worker processes serve it."""

from __future__ import annotations

import time

import httpx
from prometheus_client.parser import text_string_to_metric_families

from tests.conftest import ServerProcess, make_key, start_server
from tests.factories import ranges_for, square_room_deployment, uwb_report


def samples(text: str) -> dict[tuple[str, tuple], float]:
    out = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            out[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return out


def value(metrics: dict, name: str, **labels) -> float:
    return metrics.get((name, tuple(sorted(labels.items()))), 0.0)


def test_metrics_need_a_read_key_and_count_what_happened(client, live_server, site_id):
    assert httpx.get(f"{live_server.base_url}/metrics").status_code == 401
    assert httpx.get(f"{live_server.base_url}/metrics",
                     headers={"Authorization": f"Bearer {live_server.key('ingest')}"}).status_code == 403
    doc = square_room_deployment(site_id)
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    before = samples(client.get("/metrics").text)
    tag = f"{site_id}-t1"
    good = [uwb_report(doc, tag, 2 + i, 3, timestamp=10.0 + i) for i in range(5)]
    assert client.post("/api/v1/measurements/uwb", json=good).status_code == 202
    bad = {**good[0], "ranges": [{"anchor_id": "A1", "distance_m": -1.0}]}
    assert client.post("/api/v1/measurements/uwb", json=bad).status_code == 422
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        after = samples(client.get("/metrics").text)
        if value(after, "locus_fixes_total", method="uwb") - value(before, "locus_fixes_total", method="uwb") >= 5:
            break
        time.sleep(0.1)
    assert all(name.startswith("locus_") or name.startswith(("python_", "process_")) for name, _ in after)
    delta = lambda name, **labels: value(after, name, **labels) - value(before, name, **labels)  # noqa: E731
    assert delta("locus_reports_received_total", kind="uwb", transport="http") == 5
    assert delta("locus_reports_refused_total", kind="uwb", transport="http", reason="invalid") == 1
    assert delta("locus_fixes_total", method="uwb") == 5
    assert delta("locus_reports_located_total") >= 5
    assert delta("locus_measurement_to_fix_seconds_count") >= 1
    assert delta("locus_http_requests_total", route="/api/v1/measurements/uwb", status="2xx") == 1
    assert delta("locus_http_requests_total", route="/api/v1/measurements/uwb", status="4xx") == 1


def test_metrics_can_be_public(database_url):
    server, thread, live = start_server(database_url, metrics_public=True)
    try:
        r = httpx.get(f"{live.base_url}/metrics")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
        assert "locus_reports_received_total" in r.text or "locus_reports_received" in r.text
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_two_workers_answer_for_the_whole_installation(postgres_schema_url, tmp_path):
    """Requests land on either worker; /metrics and /api/v1/health count both."""
    key = make_key(postgres_schema_url, scope="admin")
    server = ServerProcess(postgres_schema_url, tmp_path / "server.log", workers=2).start()
    headers = {"Authorization": f"Bearer {key}"}
    try:
        site = f"workers-{int(time.time())}"
        doc = square_room_deployment(site, tag_ids=(f"{site}-t",))
        assert httpx.put(f"{server.base_url}/api/v1/sites/{site}/deployment", json=doc, headers=headers,
                         timeout=30).status_code == 200
        n = 40
        for i in range(n):  # a new connection each: the kernel spreads them over the workers
            report = {"tag_id": f"{site}-t", "site_id": site, "timestamp": 100.0 + i,
                      "ranges": ranges_for(doc, 2 + (i % 6), 3)}
            assert httpx.post(f"{server.base_url}/api/v1/measurements/uwb", json=report, headers=headers,
                              timeout=30).status_code == 202
        deadline = time.monotonic() + 30
        health = {}
        while time.monotonic() < deadline:
            health = httpx.get(f"{server.base_url}/api/v1/health", timeout=10).json()
            if health["reports_located"] >= n:
                break
            time.sleep(0.2)
        assert health["reports_located"] == n and health["fixes"] == n
        for _ in range(6):  # whichever worker answers
            scraped = samples(httpx.get(f"{server.base_url}/metrics", headers=headers, timeout=10).text)
            assert value(scraped, "locus_reports_received_total", kind="uwb", transport="http") == n
            assert value(scraped, "locus_fixes_total", method="uwb") == n
    finally:
        server.stop()
    pids = {line.split("[")[1].split("]")[0] for line in server.log.splitlines() if "Started server process" in line}
    assert len(pids) == 2, server.log[-2000:]
