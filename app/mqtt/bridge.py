"""Locus on an MQTT broker (CONTRACT §8), with paho-mqtt.

- **In.** One process of an installation (the holder of a :class:`~app.storage.db.SingletonLock`)
  subscribes with QoS 1 to ``<prefix>/+/uwb`` and ``<prefix>/+/wifi`` under a fixed client id and
  a persistent session, and acknowledges each message only once its reports are stored (or it
  was refused and the refusal published). A message that arrived but was not acknowledged when
  the process died is redelivered by the broker to the next holder, under the same session;
  ``(gateway_id, seq)`` deduplication makes that harmless. While the database is unreachable,
  messages wait unacknowledged (the broker holds its in-flight window) and are stored when it
  returns.
- **Out.** Every locating process publishes its fixes to ``<prefix>/<site>/positions/<tag>``
  and zone events to ``<prefix>/<site>/zones/<zone>/events``; refusals go to
  ``<prefix>/<site>/errors``.
- Connections come back by themselves, with backoff (paho's own, 1 to 30 s).
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass
from urllib.parse import unquote, urlsplit

import paho.mqtt.client as mqtt

from app import metrics
from app.mqtt import topics
from app.mqtt.service import handle_message
from app.storage.db import DatabaseUnavailable, SingletonLock

log = logging.getLogger("locus.mqtt")
KEEPALIVE_S = 30


@dataclass(frozen=True)
class BrokerAddress:
    host: str
    port: int
    tls: bool
    username: str | None
    password: str | None

    @classmethod
    def parse(cls, url: str) -> BrokerAddress:
        parts = urlsplit(url)
        if parts.scheme not in ("mqtt", "mqtts") or not parts.hostname:
            raise ValueError(f"LOCUS_MQTT_URL must look like mqtt://[user:password@]host:1883, got {url!r}")
        tls = parts.scheme == "mqtts"
        return cls(host=parts.hostname, port=parts.port or (8883 if tls else 1883), tls=tls,
                   username=unquote(parts.username) if parts.username else None,
                   password=unquote(parts.password) if parts.password else None)


def _client(address: BrokerAddress, client_id: str, *, persistent: bool) -> mqtt.Client:
    client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id, clean_session=not persistent,
                         protocol=mqtt.MQTTv311, manual_ack=persistent)
    if address.username:
        client.username_pw_set(address.username, address.password)
    if address.tls:
        client.tls_set()
    client.reconnect_delay_set(min_delay=1, max_delay=30)
    return client


class MqttPublisher:
    """Fixes and zone events out (any process that locates has one)."""

    def __init__(self, address: BrokerAddress, *, prefix: str, client_id: str, positions_qos: int = 0):
        self.prefix = prefix
        self.positions_qos = positions_qos
        self.connected = threading.Event()
        self.client = _client(address, client_id, persistent=False)
        self.client.on_connect = lambda c, u, f, reason, p: self.connected.set() if not reason.is_failure else None
        self.client.on_disconnect = lambda c, u, f, reason, p: self.connected.clear()
        self._address = address

    def start(self) -> None:
        self.client.connect_async(self._address.host, self._address.port, keepalive=KEEPALIVE_S)
        self.client.loop_start()

    def publish(self, positions: list[dict], events: list[dict]) -> None:
        """Queue the fixes and events for the broker (never blocks: paho sends them from its thread)."""
        for fix in positions:
            self.client.publish(topics.position(self.prefix, fix["site_id"], fix["tag_id"]),
                                json.dumps(fix, separators=(",", ":")), qos=self.positions_qos)
        for event in events:
            self.client.publish(topics.zone_events(self.prefix, event["site_id"], event["zone_id"]),
                                json.dumps(event, separators=(",", ":")), qos=1)

    def publish_refusal(self, site_id: str, refusal: dict) -> None:
        self.client.publish(topics.errors(self.prefix, site_id), json.dumps(refusal), qos=1)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


class MqttIngest:
    """Reports in: the persistent subscription, and a worker that stores each message before
    acknowledging it (the network thread stays free for keepalives)."""

    def __init__(self, services, address: BrokerAddress, *, prefix: str, client_id: str, publisher: MqttPublisher,
                 loop: asyncio.AbstractEventLoop):
        self.services = services
        self.prefix = prefix
        self.publisher = publisher
        self.loop = loop
        self.client = _client(address, client_id, persistent=True)
        self.client.on_connect = self._on_connect
        self.client.on_message = self._on_message
        self.client.on_disconnect = lambda c, u, f, reason, p: self.connected.clear()
        self.connected = threading.Event()
        self._address = address
        self._messages: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._work, name="locus-mqtt-ingest", daemon=True)
        self.stored = 0
        self.refused = 0

    def start(self) -> None:
        self._worker.start()
        self.client.connect_async(self._address.host, self._address.port, keepalive=KEEPALIVE_S)
        self.client.loop_start()

    def _on_connect(self, client, _userdata, flags, reason, _properties) -> None:
        if reason.is_failure:
            log.warning("MQTT broker refused the connection: %s", reason)
            return
        self.connected.set()
        log.info("MQTT connected to %s:%d (session %s)", self._address.host, self._address.port,
                 "resumed" if flags.session_present else "new")
        client.subscribe([(topic, 1) for topic in topics.subscriptions(self.prefix)])

    def _on_message(self, _client, _userdata, message) -> None:
        self._messages.put(message)

    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                message = self._messages.get(timeout=0.5)
            except queue.Empty:
                continue
            self._handle(message)

    def _handle(self, message) -> None:
        where = topics.parse_ingest(self.prefix, message.topic)
        if where is None:  # not one of ours (a wildcard match with extra levels): nothing to store
            self.client.ack(message.mid, message.qos)
            return
        site_id, kind = where
        delay_s = 0.5
        while not self._stop.is_set():
            try:
                outcome = handle_message(self.services, message.topic, site_id, kind, message.payload)
                break
            except DatabaseUnavailable as error:
                # Not acknowledged: the message stays the broker's until it is stored.
                log.warning("MQTT message on %s waits for the database (%s)", message.topic, error.reason)
                self._stop.wait(delay_s)
                delay_s = min(delay_s * 2, 10.0)
            except Exception:
                log.exception("MQTT message on %s could not be handled; it is acknowledged and dropped",
                              message.topic)
                self.client.ack(message.mid, message.qos)
                return
        else:
            return  # stopping: leave it unacknowledged, the broker delivers it again
        if outcome.refusal is not None:
            self.refused += 1
            metrics.mqtt_messages.labels("refused").inc()
            metrics.reports_refused.labels(kind, "mqtt", metrics.refusal_reason(outcome.status)).inc()
            self.publisher.publish_refusal(site_id, outcome.refusal)
        elif outcome.reports or outcome.duplicates:
            metrics.mqtt_messages.labels("stored").inc()
            metrics.reports_received.labels(kind, "mqtt").inc(len(outcome.reports))
            if outcome.duplicates:
                metrics.reports_duplicate.labels(kind, "mqtt").inc(outcome.duplicates)
        if outcome.reports:
            self.stored += len(outcome.reports)
            future = asyncio.run_coroutine_threadsafe(self.services.dispatch(outcome.reports), self.loop)
            try:
                future.result(timeout=60)  # back-pressure: the broker's window waits while the locator catches up
            except Exception as error:  # stored already: the recovery sweep locates them
                log.warning("MQTT reports stored but not queued for locating (%s)", error)
        self.client.ack(message.mid, message.qos)

    def close(self) -> None:
        self._stop.set()
        self.client.disconnect()
        self.client.loop_stop()
        self._worker.join(timeout=10)


class MqttBridge:
    """Both directions for one process: the publisher always, the subscription while this
    process holds the installation's MQTT lock (checked every few seconds, so another process
    takes over when the holder dies)."""

    def __init__(self, services, *, ingest: bool = True):
        """``ingest``: also take reports (in a process of a role that ingests)."""
        settings = services.settings
        self._ingest_enabled = ingest
        self.services = services
        self.address = BrokerAddress.parse(settings.mqtt_url)
        self.prefix = settings.mqtt_topic_prefix
        self.client_id = f"{settings.namespace}-ingest"
        self.publisher = MqttPublisher(self.address, prefix=self.prefix, positions_qos=settings.mqtt_positions_qos,
                                       client_id=f"{settings.namespace}-publish-{os.getpid()}-{time.monotonic_ns()}")
        self.ingest: MqttIngest | None = None
        self._lock = SingletonLock(services.db, f"mqtt-{settings.namespace}")
        self._stop = threading.Event()
        self._supervisor: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self.publisher.start()
        if self._ingest_enabled:
            self._supervisor = threading.Thread(target=self._supervise, name="locus-mqtt-lock", daemon=True)
            self._supervisor.start()

    def _supervise(self) -> None:
        while not self._stop.is_set():
            if self.ingest is None:
                if self._lock.try_acquire():
                    log.info("this process takes MQTT reports (client id %s)", self.client_id)
                    self.ingest = MqttIngest(self.services, self.address, prefix=self.prefix, client_id=self.client_id,
                                             publisher=self.publisher, loop=self._loop)
                    self.ingest.start()
            elif not self._lock.still_held():
                log.warning("lost the MQTT lock; another process takes MQTT reports")
                self.ingest.close()
                self.ingest = None
            self._stop.wait(2.0)

    def publish(self, positions: list[dict], events: list[dict]) -> None:
        self.publisher.publish(positions, events)

    def problem(self) -> str | None:
        if not self.publisher.connected.is_set():
            return f"mqtt: not connected to {self.address.host}:{self.address.port}"
        return None

    def close(self) -> None:
        self._stop.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=10)
        if self.ingest is not None:
            self.ingest.close()
        self._lock.release()
        self.publisher.close()
