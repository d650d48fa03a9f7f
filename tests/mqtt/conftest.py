"""MQTT tests run against the machine's Mosquitto (127.0.0.1:1883), each under a topic prefix
and namespace of its own so that parallel runs never see each other's messages."""

from __future__ import annotations

import json
import os
import queue
import shutil
import socket
import subprocess
import time
import uuid

import paho.mqtt.client as mqtt
import pytest

from tests.conftest import free_port

BROKER = ("127.0.0.1", 1883)


def broker_reachable(host: str = BROKER[0], port: int = BROKER[1]) -> bool:
    try:
        with socket.create_connection((host, port), timeout=2):
            return True
    except OSError:
        return False


@pytest.fixture
def broker():
    if not broker_reachable():
        if os.environ.get("CI"):
            pytest.fail("Mosquitto unreachable at 127.0.0.1:1883")
        pytest.skip("Mosquitto unreachable at 127.0.0.1:1883")
    return BROKER


@pytest.fixture
def prefix() -> str:
    return f"locus-test-{uuid.uuid4().hex[:8]}"


class Listener:
    """A test's own MQTT client: subscribes, collects messages, publishes with QoS 1."""

    def __init__(self, host: str, port: int):
        self.messages: queue.Queue = queue.Queue()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"test-{uuid.uuid4().hex[:8]}")
        self.client.on_message = lambda c, u, m: self.messages.put((m.topic, json.loads(m.payload)))
        self.client.connect(host, port)
        self.client.loop_start()

    def subscribe(self, *patterns: str) -> None:
        for pattern in patterns:
            result, mid = self.client.subscribe(pattern, qos=1)
            assert result == mqtt.MQTT_ERR_SUCCESS
        time.sleep(0.3)  # let the SUBACKs come back

    def publish(self, topic: str, payload) -> None:
        body = payload if isinstance(payload, (bytes, str)) else json.dumps(payload)
        self.client.publish(topic, body, qos=1).wait_for_publish(timeout=10)

    def collect(self, predicate, timeout_s: float = 15.0) -> list[tuple[str, dict]]:
        seen = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                seen.append(self.messages.get(timeout=max(0.05, deadline - time.monotonic())))
            except queue.Empty:
                break
            if predicate(seen):
                return seen
        raise AssertionError(f"condition not met; got {seen}")

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


@pytest.fixture
def listener(broker):
    client = Listener(*broker)
    yield client
    client.close()


class OwnMosquitto:
    """A Mosquitto of the test's own on a free port, to stop and start again."""

    def __init__(self, tmp_path):
        binary = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
        if not os.path.exists(binary):
            pytest.skip("mosquitto is not installed")
        self.binary = binary
        self.port = free_port()
        self.config = tmp_path / "mosquitto.conf"
        self.config.write_text(f"listener {self.port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
        self.process = None

    def start(self) -> None:
        self.process = subprocess.Popen([self.binary, "-c", str(self.config)], stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not broker_reachable("127.0.0.1", self.port):
            time.sleep(0.05)

    def stop(self) -> None:
        if self.process is not None:
            self.process.terminate()
            self.process.wait(timeout=10)
            self.process = None


@pytest.fixture
def own_mosquitto(tmp_path):
    broker = OwnMosquitto(tmp_path)
    broker.start()
    yield broker
    broker.stop()
