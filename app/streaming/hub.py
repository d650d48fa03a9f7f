"""Fan-out of fixes to websocket subscribers, each behind its own bounded buffer.

A slow client never holds up the locator or the other clients. What it cannot take in time
is shed where it matters least: fixes waiting to be sent are coalesced to the newest per tag
once more than ``max_pending_fixes`` wait (a newer fix supersedes an older one), and zone
events beyond ``queue_frames`` drop the oldest. Frames say how much was shed.

Each fix and event is encoded to JSON once, when published; a subscriber's frame is those
texts joined, so a hundred subscribers cost a hundred sends, not a hundred encodings.
"""

from __future__ import annotations

import asyncio
import json
from collections import deque
from dataclasses import dataclass, field

from app import metrics


def encode(item: dict) -> str:
    """JSON as the websocket sends it (Starlette's ``send_json`` form)."""
    return json.dumps(item, separators=(",", ":"), ensure_ascii=False)


@dataclass(eq=False)
class Subscription:
    """One websocket client's buffers: fixes and events as (item, its JSON text), and the
    replies to its own messages (sent first)."""

    site_id: str | None
    floor: str | None
    tag_id: str | None
    max_events: int
    max_pending_fixes: int
    max_fixes_per_frame: int
    max_replies: int = 16
    fixes: list[tuple[dict, str]] = field(default_factory=list)
    events: deque[tuple[dict, str]] = field(default_factory=deque)
    replies: deque[dict] = field(default_factory=deque)
    superseded_fixes: int = 0
    dropped_events: int = 0
    _ready: asyncio.Event = field(default_factory=asyncio.Event)

    def wants(self, item: dict) -> bool:
        return (
            (self.site_id is None or item.get("site_id") == self.site_id)
            and (self.floor is None or item.get("floor") == self.floor)
            and (self.tag_id is None or item.get("tag_id") == self.tag_id)
        )

    def offer(self, fixes: list[tuple[dict, str]], events: list[tuple[dict, str]]) -> None:
        if fixes:
            self.fixes.extend(fixes)
            if len(self.fixes) > self.max_pending_fixes:
                newest = {f["tag_id"]: (f, text) for f, text in self.fixes}
                self.superseded_fixes += len(self.fixes) - len(newest)
                metrics.stream_shed.labels("fixes_coalesced").inc(len(self.fixes) - len(newest))
                self.fixes = list(newest.values())[-self.max_pending_fixes :]
        for event in events:
            if len(self.events) >= self.max_events:
                self.events.popleft()
                self.dropped_events += 1
                metrics.stream_shed.labels("zone_events_dropped").inc()
            self.events.append(event)
        if self.fixes or self.events:
            self._ready.set()

    def reply(self, message: dict) -> bool:
        """Queue a reply to the client's own message; False (dropped) when ``max_replies``
        wait already: a client flooding us loses replies, never memory."""
        if len(self.replies) >= self.max_replies:
            return False
        self.replies.append(message)
        self._ready.set()
        return True

    @property
    def pending_frames(self) -> int:
        return -(-len(self.fixes) // self.max_fixes_per_frame) + len(self.events) + len(self.replies)

    async def next_frame_text(self) -> str:
        """The next frame to send, as JSON text: replies first, then waiting fixes (several
        per frame), then events."""
        while not (self.replies or self.fixes or self.events):
            self._ready.clear()
            await self._ready.wait()
        if self.replies:
            return encode(self.replies.popleft())
        if self.fixes:
            batch, self.fixes = self.fixes[: self.max_fixes_per_frame], self.fixes[self.max_fixes_per_frame :]
            body = '{"type":"positions","positions":[' + ",".join(text for _, text in batch) + "]"
        else:
            body = self.events.popleft()[1][:-1]  # the event itself is the frame
        if self.superseded_fixes or self.dropped_events:
            body += f',"superseded_fixes":{self.superseded_fixes},"dropped_events":{self.dropped_events}'
        return body + "}"

    async def next_frame(self) -> dict:
        """:meth:`next_frame_text`, decoded."""
        return json.loads(await self.next_frame_text())


@dataclass
class Hub:
    queue_frames: int = 256
    max_fixes_per_frame: int = 500
    max_pending_fixes: int = 5000
    subscriptions: set[Subscription] = field(default_factory=set)

    def subscribe(self, *, site_id: str | None = None, floor: str | None = None, tag_id: str | None = None) -> Subscription:
        subscription = Subscription(site_id, floor, tag_id, max_events=self.queue_frames,
                                    max_pending_fixes=self.max_pending_fixes,
                                    max_fixes_per_frame=self.max_fixes_per_frame)
        self.subscriptions.add(subscription)
        metrics.stream_clients.set(len(self.subscriptions))
        return subscription

    def unsubscribe(self, subscription: Subscription) -> None:
        self.subscriptions.discard(subscription)
        metrics.stream_clients.set(len(self.subscriptions))

    def publish(self, positions: list[dict], events: list[dict]) -> None:
        """Deliver one batch (call on the event loop)."""
        if not self.subscriptions:
            return
        positions = [(p, encode(p)) for p in positions]
        events = [(e, encode(e)) for e in events]
        for subscription in list(self.subscriptions):
            subscription.offer([p for p in positions if subscription.wants(p[0])],
                               [e for e in events if subscription.wants(e[0])])
