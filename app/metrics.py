"""Prometheus metrics (CONTRACT §9), correct across several worker processes.

With ``locus serve --workers N`` every worker writes its samples to files in one directory
(prometheus-client's multiprocess mode, set up by the CLI through ``PROMETHEUS_MULTIPROC_DIR``
before any worker imports this module), and ``/metrics``, ``/api/v1/health`` and
``/api/v1/ready`` read the installation's sum, whichever worker answers. One process runs
with the ordinary in-memory registry.

Names start with ``locus_``; units are in the names (``_seconds``, ``_total``).
"""

from __future__ import annotations

import os

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client import REGISTRY as DEFAULT_REGISTRY

MULTIPROCESS = bool(os.environ.get("PROMETHEUS_MULTIPROC_DIR"))
LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2048, 5000)

reports_received = Counter("locus_reports_received", "Reports stored, by kind and transport",
                           ["kind", "transport"])
reports_duplicate = Counter("locus_reports_duplicate", "Reports already stored (a repeated gateway_id and seq)",
                            ["kind", "transport"])
reports_refused = Counter("locus_reports_refused", "Requests or messages refused, by reason",
                          ["kind", "transport", "reason"])
fixes = Counter("locus_fixes", "Fixes stored, by the method that produced them", ["method"])
unfixed = Counter("locus_reports_unfixed", "Reports located without a fix, by why not", ["reason"])
reports_located = Counter("locus_reports_located", "Reports the locator has processed")
reports_recovered = Counter("locus_reports_recovered", "Reports located after a crash or an outage left them unlocated")
measurement_to_fix = Histogram("locus_measurement_to_fix_seconds",
                               "From a request's reports being stored to their fixes being stored",
                               buckets=LATENCY_BUCKETS_S)
fix_to_publish = Histogram("locus_fix_to_publish_seconds", "From fixes stored to fixes handed to every output",
                           buckets=LATENCY_BUCKETS_S)
batch_size = Histogram("locus_locator_batch_size", "Reports per locator batch", buckets=BATCH_BUCKETS)
queue_depth = Gauge("locus_locator_queue_reports", "Reports waiting for the locator", multiprocess_mode="livesum")
locator_lag = Gauge("locus_locator_lag_seconds", "How long the oldest waiting report has waited",
                    multiprocess_mode="livemax")
stream_clients = Gauge("locus_stream_clients", "Websocket clients connected", multiprocess_mode="livesum")
stream_shed = Counter("locus_stream_shed", "Fixes coalesced or zone events dropped for slow websocket clients",
                      ["what"])
database_errors = Counter("locus_database_errors", "Database calls that failed because it was unreachable or slow",
                          ["kind"])
http_requests = Counter("locus_http_requests", "HTTP answers, by route and status class", ["route", "status"])
mqtt_messages = Counter("locus_mqtt_messages", "MQTT messages taken, by outcome", ["outcome"])
retention_deleted = Counter("locus_retention_deleted_rows", "Rows deleted for being older than the retention",
                            ["table"])


_REASONS = {400: "bad_json", 401: "unauthenticated", 403: "forbidden", 404: "not_found", 409: "conflict",
            413: "too_large", 415: "media_type", 422: "invalid", 503: "unavailable"}


def refusal_reason(status: int) -> str:
    """A refusal's label from its HTTP status (the same labels for HTTP and MQTT)."""
    return _REASONS.get(status, str(status))


def _registry() -> CollectorRegistry:
    if not MULTIPROCESS:
        return DEFAULT_REGISTRY
    from prometheus_client import multiprocess

    registry = CollectorRegistry()
    multiprocess.MultiProcessCollector(registry)
    return registry


def exposition() -> tuple[bytes, str]:
    """The installation's metrics in Prometheus' text format, and its media type."""
    return generate_latest(_registry()), CONTENT_TYPE_LATEST


def total(name: str, **labels: str) -> float:
    """The installation's sum of one metric's samples (for health and readiness): counters by
    their ``_total`` sample, gauges by value, with every given label matching.

    One process reads just that metric (a registry-wide collect also samples the process
    collector's /proc files: most of a health request's time). Several workers must read every
    worker's files; that read is shared by the calls of the next :data:`SHARED_READ_S`."""
    if MULTIPROCESS:
        families = _multiprocess_families()
    else:
        families = _METRICS[name].collect() if name in _METRICS else []
    value = 0.0
    for family in families:
        for sample in family.samples:
            if sample.name in (name, f"{name}_total") and all(sample.labels.get(k) == v for k, v in labels.items()):
                value += sample.value
    return value


SHARED_READ_S = 0.2
_METRICS = {m._name: m for m in list(globals().values()) if isinstance(m, (Counter, Gauge, Histogram))}
_shared_read: tuple[float, list] = (float("-inf"), [])


def _multiprocess_families() -> list:
    global _shared_read
    import time

    at, families = _shared_read
    now = time.monotonic()
    if now - at >= SHARED_READ_S:
        families = list(_registry().collect())
        _shared_read = (now, families)
    return families


def reset_process_files() -> None:
    """Called once by the parent before workers start: a fresh directory for this run."""
    directory = os.environ.get("PROMETHEUS_MULTIPROC_DIR")
    if directory and os.path.isdir(directory):
        for name in os.listdir(directory):
            if name.endswith(".db"):
                os.remove(os.path.join(directory, name))


def mark_process_dead(pid: int) -> None:
    if MULTIPROCESS:
        from prometheus_client import multiprocess

        multiprocess.mark_process_dead(pid)


def forget_dead_processes() -> None:
    """Drop the live-gauge files of worker processes that are gone (a worker restarted by the
    server keeps its old files otherwise, and ``livesum`` would count them twice)."""
    directory = os.environ.get("PROMETHEUS_MULTIPROC_DIR")
    if not (MULTIPROCESS and directory and os.path.isdir(directory)):
        return
    for name in os.listdir(directory):
        stem = name.removesuffix(".db")
        pid_text = stem.rsplit("_", 1)[-1]
        if not pid_text.isdigit() or "live" not in stem:
            continue
        pid = int(pid_text)
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            mark_process_dead(pid)
        except PermissionError:
            pass
