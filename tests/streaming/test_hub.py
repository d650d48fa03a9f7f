"""The hub's bounded buffers: a slow client sheds superseded fixes and old events, never blocks."""

from __future__ import annotations

import asyncio

from app.streaming.hub import Hub


def fix(i, site="s", tag="t"):
    return {"site_id": site, "floor": "f0", "tag_id": tag, "timestamp": float(i)}


def event(i, tag="t"):
    return {"type": "zone_event", "site_id": "s", "floor": "f0", "tag_id": tag, "timestamp": float(i)}


def test_fixes_waiting_share_frames_and_a_keeping_up_client_loses_nothing():
    async def scenario():
        hub = Hub(queue_frames=4, max_fixes_per_frame=2, max_pending_fixes=100)
        sub = hub.subscribe(site_id="s")
        for i in range(10):
            hub.publish([fix(i, tag=f"t{i}")], [])
        frames = [await sub.next_frame() for _ in range(sub.pending_frames)]
        assert [len(f["positions"]) for f in frames] == [2] * 5
        assert "superseded_fixes" not in frames[0]

    asyncio.run(scenario())


def test_slow_client_keeps_the_newest_fix_per_tag():
    async def scenario():
        hub = Hub(max_pending_fixes=4, max_fixes_per_frame=100)
        slow = hub.subscribe()
        for i in range(12):
            hub.publish([fix(i, tag=f"t{i % 3}")], [])
        frame = await slow.next_frame()
        stamps = {p["timestamp"] for p in frame["positions"]}
        assert {9.0, 10.0, 11.0} <= stamps and len(stamps) <= 4  # the newest of each tag survives
        assert frame["superseded_fixes"] == 12 - len(stamps)

    asyncio.run(scenario())


def test_event_flood_drops_oldest_events_but_not_positions():
    async def scenario():
        hub = Hub(queue_frames=3)
        slow = hub.subscribe()
        hub.publish([fix(1)], [event(i) for i in range(10)])
        frames = [await slow.next_frame() for _ in range(slow.pending_frames)]
        assert frames[0]["type"] == "positions"
        assert [f["timestamp"] for f in frames[1:]] == [7.0, 8.0, 9.0]
        assert frames[-1]["dropped_events"] == 7

    asyncio.run(scenario())


def test_filters_apply_and_unsubscribe():
    async def scenario():
        hub = Hub()
        mine = hub.subscribe(tag_id="a")
        hub.publish([fix(1, tag="a"), fix(2, tag="b")], [event(5, tag="b")])
        frame = await mine.next_frame()
        assert [p["tag_id"] for p in frame["positions"]] == ["a"] and mine.pending_frames == 0
        hub.unsubscribe(mine)
        assert not hub.subscriptions

    asyncio.run(scenario())


def test_a_waiting_client_wakes_on_publish():
    async def scenario():
        hub = Hub()
        sub = hub.subscribe()
        waiter = asyncio.create_task(sub.next_frame())
        await asyncio.sleep(0)
        hub.publish([fix(1)], [])
        frame = await asyncio.wait_for(waiter, timeout=1)
        assert frame["positions"][0]["timestamp"] == 1.0

    asyncio.run(scenario())


def test_a_published_fix_is_encoded_once_however_many_subscribers(monkeypatch):
    import app.streaming.hub as hub_module

    encoded = []
    real = hub_module.encode
    monkeypatch.setattr(hub_module, "encode", lambda item: encoded.append(item) or real(item))

    async def scenario():
        hub = Hub()
        subs = [hub.subscribe(site_id="s") for _ in range(50)]
        hub.publish([fix(1, tag="a"), fix(2, tag="b")], [event(3)])
        frames = [[await s.next_frame() for _ in range(s.pending_frames)] for s in subs]
        assert len(encoded) == 3
        for got in frames:
            assert got == [{"type": "positions", "positions": [fix(1, tag="a"), fix(2, tag="b")]}, event(3)]

    asyncio.run(scenario())


def test_replies_go_first_and_a_flood_of_them_is_bounded():
    async def scenario():
        hub = Hub()
        sub = hub.subscribe()
        hub.publish([fix(1)], [])
        kept = [sub.reply({"type": "pong", "n": i}) for i in range(20)]
        assert kept == [True] * 16 + [False] * 4
        frames = [await sub.next_frame() for _ in range(sub.pending_frames)]
        assert [f["type"] for f in frames] == ["pong"] * 16 + ["positions"]

    asyncio.run(scenario())
