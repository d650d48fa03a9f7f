"""How a batch of fixes reaches every worker's hub: directly, or through Redis pub/sub.

With one worker the locator hands fixes to the local hub. With several (``LOCUS_REDIS_URL``
set), each worker publishes its fixes to a Redis channel and every worker relays the channel
to its own websocket clients, so a browser sees all tags whichever worker it is connected to.
"""

from __future__ import annotations

import asyncio
import json
import logging

from app.streaming.hub import Hub

log = logging.getLogger("locus.stream")


def channel_for(namespace: str) -> str:
    """The Redis channel of one installation (LOCUS_NAMESPACE)."""
    return f"{namespace}:positions"


class LocalBus:
    def __init__(self, hub: Hub):
        self.hub = hub

    async def start(self) -> None:
        return None

    async def publish(self, positions: list[dict], events: list[dict]) -> None:
        self.hub.publish(positions, events)

    async def problem(self) -> str | None:
        return None

    async def close(self) -> None:
        return None


class RedisBus:
    def __init__(self, hub: Hub, url: str, *, channel: str = channel_for("locus")):
        import redis.asyncio as redis

        self.hub = hub
        self.channel = channel
        self._redis = redis.from_url(url)
        self._task: asyncio.Task | None = None
        self._ready = asyncio.Event()

    async def start(self) -> None:
        self._task = asyncio.create_task(self._relay(), name="locus-redis-relay")
        await asyncio.wait_for(self._ready.wait(), timeout=10)

    async def _relay(self) -> None:
        while True:
            try:
                async with self._redis.pubsub() as pubsub:
                    await pubsub.subscribe(self.channel)
                    self._ready.set()
                    async for message in pubsub.listen():
                        if message.get("type") != "message":
                            continue
                        batch = json.loads(message["data"])
                        self.hub.publish(batch["positions"], batch["events"])
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # a broker restart must not end the stream for good
                log.warning("redis relay lost (%s); reconnecting", exc)
                await asyncio.sleep(1.0)

    async def publish(self, positions: list[dict], events: list[dict]) -> None:
        await self._redis.publish(self.channel, json.dumps({"positions": positions, "events": events}))

    async def problem(self) -> str | None:
        """Why Redis is not usable now, or None."""
        try:
            await asyncio.wait_for(self._redis.ping(), timeout=2.0)
        except Exception as error:
            return f"redis: {type(error).__name__}: {error}"[:200]
        return None

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
        await self._redis.aclose()
