"""Post simulated tags to a running Locus server, in real time.

``run_simulation`` walks tags around a deployment (:class:`~app.simulation.walker.Walker`),
simulates a UWB ranging round per tick to the PRIMARY anchors
(:class:`~app.simulation.channel.UwbChannel`) and a WiFi scan every ``wifi_every`` ticks
(:class:`~app.simulation.channel.WifiChannel`), and POSTs them as CONTRACT §3 payloads:

- ``POST {base_url}/api/v1/measurements/uwb``: a JSON array, one report per tag per tick
  (``tag_id``, ``site_id``, ``timestamp`` = ``time.time()``, ``gateway_id`` (default
  "sim-gw-" plus the start time, so a rerun against the same database is not taken for
  repeats), increasing ``seq``, ``ranges`` with ``rx_power_dbm``/``fp_power_dbm``);
- ``POST {base_url}/api/v1/measurements/wifi``: a JSON array of ``{tag_id, site_id,
  timestamp, rss}``.

A server that is down or answering errors does not stop it: the tick's data is dropped,
one log line is written when the trouble starts (and one when it ends), and the next tick
tries again.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import httpx
import numpy as np

from app.simulation.channel import UwbChannel, WifiChannel
from app.simulation.walker import Walker

__all__ = ["run_simulation", "build_uwb_reports", "build_wifi_scans"]

log = logging.getLogger("locus.simulation")

UWB_PATH = "/api/v1/measurements/uwb"
WIFI_PATH = "/api/v1/measurements/wifi"


def _primary_anchors(deployment: dict, floor: str) -> list[dict]:
    return sorted((a for a in deployment.get("anchors", [])
                   if a.get("floor") == floor and a.get("role", "primary") == "primary"),
                  key=lambda a: a["index"])


def _walls(deployment: dict, floor: str) -> list[dict]:
    for f in deployment.get("floors", []):
        if f["id"] == floor:
            return f.get("walls") or []
    return []


def build_uwb_reports(deployment: dict, tag_ids: list[str], positions_m: np.ndarray, *, floor: str,
                      channel: UwbChannel, rng: np.random.Generator, timestamp: float,
                      seq_start: int, gateway_id: str = "sim-gw") -> list[dict]:
    """One CONTRACT §3 UWB report per tag that measured at least one range."""
    anchors = _primary_anchors(deployment, floor)
    if not anchors:
        return []
    xyz = np.array([[a["x_m"], a["y_m"], a.get("z_m", 2.0)] for a in anchors], float)
    obs = channel.simulate(positions_m, xyz, _walls(deployment, floor), rng=rng)
    reports = []
    seq = seq_start
    for k, tag in enumerate(tag_ids):
        ranges = [
            {"anchor_id": a["id"], "distance_m": round(float(obs.ranges_m[k, j]), 4),
             "rx_power_dbm": round(float(obs.rx_power_dbm[k, j]), 2),
             "fp_power_dbm": round(float(obs.fp_power_dbm[k, j]), 2)}
            for j, a in enumerate(anchors) if np.isfinite(obs.ranges_m[k, j])
        ]
        if ranges:
            reports.append({"tag_id": tag, "site_id": deployment["site"]["id"], "timestamp": timestamp,
                            "gateway_id": gateway_id, "seq": seq, "ranges": ranges})
            seq += 1
    return reports


def build_wifi_scans(deployment: dict, tag_ids: list[str], positions_m: np.ndarray, *, floor: str,
                     channel: WifiChannel, rng: np.random.Generator, timestamp: float,
                     device_offsets_db: np.ndarray) -> list[dict]:
    """One CONTRACT §3 WiFi scan per tag that heard at least one AP."""
    aps = [a for a in deployment.get("wifi_aps", []) if a.get("floor") == floor and "x_m" in a]
    if not aps:
        return []
    xyz = np.array([[a["x_m"], a["y_m"], a.get("z_m", 2.5)] for a in aps], float)
    scans = []
    for k, tag in enumerate(tag_ids):
        rss = channel.simulate(positions_m[k:k + 1], xyz, _walls(deployment, floor), rng=rng,
                               device_offset_db=float(device_offsets_db[k]))[0]
        heard = {a["bssid"]: round(float(v), 1) for a, v in zip(aps, rss) if np.isfinite(v)}
        if heard:
            scans.append({"tag_id": tag, "site_id": deployment["site"]["id"], "timestamp": timestamp,
                          "rss": heard})
    return scans


class _Poster:
    """POSTs with one log line per outage instead of one per failed request."""

    def __init__(self, client: httpx.Client, on_error: Callable[[str, Exception | httpx.Response], None] | None):
        self.client = client
        self.on_error = on_error
        self.failing = False
        self.ok = 0
        self.failed = 0

    def post(self, path: str, payload: list[dict]) -> bool:
        try:
            resp = self.client.post(path, json=payload)
        except httpx.HTTPError as exc:
            return self._fail(path, exc, f"{type(exc).__name__}: {exc}")
        if resp.status_code >= 300:
            return self._fail(path, resp, f"HTTP {resp.status_code}: {resp.text[:200]}")
        if self.failing:
            log.info("simulation: server accepts measurements again")
            self.failing = False
        self.ok += 1
        return True

    def _fail(self, path: str, err: Exception | httpx.Response, text: str) -> bool:
        self.failed += 1
        if not self.failing:
            log.warning("simulation: POST %s failed (%s); dropping ticks and retrying", path, text)
            self.failing = True
        if self.on_error is not None:
            self.on_error(path, err)
        return False


def run_simulation(
    deployment: dict,
    base_url: str,
    *,
    n_tags: int = 3,
    rate_hz: float = 5.0,
    duration_s: float | None = None,
    wifi_every: int = 5,
    seed: int = 0,
    stop_event: threading.Event | None = None,
    on_error: Callable[[str, Exception | httpx.Response], None] | None = None,
    channel: UwbChannel | None = None,
    wifi_channel: WifiChannel | None = None,
    max_ticks: int | None = None,
    timeout_s: float = 2.0,
    client: httpx.Client | None = None,
    put_deployment: bool = False,
    gateway_id: str | None = None,
    api_key: str | None = None,
) -> dict[str, int]:
    """Walk ``n_tags`` simulated tags and post their measurements to a server, paced in
    real time at ``rate_hz`` ticks per second.

    Stops after ``duration_s`` seconds, ``max_ticks`` ticks, or when ``stop_event`` is set
    (whichever comes first; with none of them it runs until the event or Ctrl-C). Tag ids
    are the deployment's first ``n_tags`` tags when it lists enough, else ``sim-1``...
    ``on_error(path, exception_or_response)`` is called for every failed POST (the run
    goes on). ``put_deployment`` first PUTs the deployment to
    ``/api/v1/sites/{site_id}/deployment``. ``api_key`` is sent as the bearer token (an
    ``ingest`` key posts; PUTting the deployment needs ``admin``).

    Returns counts: ``ticks``, ``uwb_reports``, ``wifi_scans`` (posted and accepted),
    ``posts_ok``, ``posts_failed``.
    """
    if rate_hz <= 0:
        raise ValueError(f"Expected rate_hz > 0, got {rate_hz}")
    if n_tags < 1:
        raise ValueError(f"Expected n_tags >= 1, got {n_tags}")
    rng = np.random.default_rng(seed)
    channel = channel or UwbChannel()
    wifi_channel = wifi_channel or WifiChannel()
    listed = [t["id"] for t in deployment.get("tags") or []]
    tag_ids = listed[:n_tags] if len(listed) >= n_tags else [f"sim-{i + 1}" for i in range(n_tags)]
    walker = Walker(deployment, n_tags=n_tags, rng=rng, tag_ids=tag_ids)
    floor = walker.floor
    offsets = np.array([wifi_channel.draw_device_offset(rng) for _ in tag_ids])
    stop_event = stop_event or threading.Event()
    dt_s = 1.0 / rate_hz
    own_client = client is None
    headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
    client = client or httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout_s, headers=headers)
    poster = _Poster(client, on_error)
    counts = {"ticks": 0, "uwb_reports": 0, "wifi_scans": 0}
    seq = 0
    gateway_id = gateway_id or f"sim-gw-{int(time.time())}"
    try:
        if put_deployment:
            try:
                answer = client.put(f"/api/v1/sites/{deployment['site']['id']}/deployment", json=deployment)
                if answer.status_code >= 300:
                    log.warning("simulation: the server refused the deployment (HTTP %d: %s)", answer.status_code,
                                answer.text[:200])
            except httpx.HTTPError as exc:
                log.warning("simulation: could not PUT the deployment (%s)", exc)
        start = time.monotonic()
        tick = 0
        while not stop_event.is_set():
            if max_ticks is not None and tick >= max_ticks:
                break
            if duration_s is not None and time.monotonic() - start >= duration_s:
                break
            positions = walker.step(dt_s if tick else 0.0)
            now = time.time()
            reports = build_uwb_reports(deployment, tag_ids, positions, floor=floor, channel=channel, rng=rng,
                                        timestamp=now, seq_start=seq, gateway_id=gateway_id)
            seq += len(reports)
            if reports and poster.post(UWB_PATH, reports):
                counts["uwb_reports"] += len(reports)
            if wifi_every and tick % wifi_every == 0:
                scans = build_wifi_scans(deployment, tag_ids, positions, floor=floor, channel=wifi_channel,
                                         rng=rng, timestamp=now, device_offsets_db=offsets)
                if scans and poster.post(WIFI_PATH, scans):
                    counts["wifi_scans"] += len(scans)
            tick += 1
            counts["ticks"] = tick
            # Pace on the schedule start + tick * dt; after a stall, skip ahead rather
            # than bursting to catch up.
            wait_s = start + tick * dt_s - time.monotonic()
            if wait_s < -dt_s:
                start = time.monotonic() - tick * dt_s
                wait_s = 0.0
            if wait_s > 0:
                stop_event.wait(wait_s)
    finally:
        if own_client:
            client.close()
    counts["posts_ok"] = poster.ok
    counts["posts_failed"] = poster.failed
    return counts
