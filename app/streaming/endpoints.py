"""WS /api/v1/stream: position frames and zone events, filtered by site, floor and tag.

Opening it: a browser's Origin must be allowed (else the handshake is refused with 403); the
key comes as ``?token=`` or as a first message ``{"type": "auth", "token": ...}`` within 5 s
(close 4401 without one, 4403 for a key without ``read`` or for another site). Filters are
checked like any other input: a bad one closes with 4400 and names it. After that the client
need not send anything; a ``{"type": "ping"}`` is answered with ``{"type": "pong"}``, and any
other message with an ``error`` frame naming the problem (the stream goes on).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from app.auth.dependencies import WS_BAD_REQUEST, WS_FORBIDDEN, authenticate_websocket, origin_allowed
from app.dependencies import ServicesDep
from app.deployment.schemas import ENTITY_ID_PATTERN

router = APIRouter(prefix="/api/v1", tags=["stream"])
_ENTITY = re.compile(ENTITY_ID_PATTERN)
FILTERS = ("site_id", "floor", "tag_id")
MAX_CLIENT_MESSAGE_BYTES = 4096


def filter_errors(params) -> list[str]:
    """Problems with the query string: unknown parameters, ids that are not ids."""
    problems = []
    for name, value in params.multi_items():
        if name not in (*FILTERS, "token"):
            problems.append(f"{name}: unknown parameter (expected {', '.join(FILTERS)} or token)")
        elif name != "token" and not (len(value) <= 64 and _ENTITY.match(value)):
            problems.append(f"{name}: not an id (letters, digits and ._:@+- only, at most 64)")
    for name in (*FILTERS, "token"):
        if len(params.getlist(name)) > 1:
            problems.append(f"{name}: given more than once")
    return problems


def _reply_to(text: str) -> dict:
    if len(text) > MAX_CLIENT_MESSAGE_BYTES:
        return {"type": "error", "field": "message", "message": f"longer than {MAX_CLIENT_MESSAGE_BYTES} bytes"}
    try:
        message = json.loads(text)
    except ValueError:
        return {"type": "error", "field": "message", "message": "not JSON"}
    if not isinstance(message, dict) or not isinstance(message.get("type"), str):
        return {"type": "error", "field": "type", "message": "expected an object with a 'type'"}
    if message["type"] == "ping":
        return {"type": "pong"}
    if message["type"] == "auth":
        return {"type": "error", "field": "type", "message": "already authenticated"}
    return {"type": "error", "field": "type", "message": f"unknown message type {message['type'][:40]!r} "
                                                         "(expected ping)"}


@router.websocket("/stream")
async def stream(websocket: WebSocket, services: ServicesDep):
    settings = services.settings
    if not origin_allowed(websocket.headers.get("origin"), websocket.headers.get("host"), settings.origins()):
        await websocket.close(code=WS_FORBIDDEN, reason="origin not allowed (LOCUS_ALLOWED_ORIGINS)")
        return
    await websocket.accept()
    problems = filter_errors(websocket.query_params)
    if problems:
        await websocket.close(code=WS_BAD_REQUEST, reason="; ".join(problems)[:120])
        return
    params = websocket.query_params
    site_id, floor, tag_id = (params.get(name) for name in FILTERS)
    principal = await authenticate_websocket(websocket, services, params.get("token"))
    if principal is None:
        return
    if principal.site_id is not None:
        if site_id is not None and site_id != principal.site_id:
            await websocket.close(code=WS_FORBIDDEN, reason=f"key {principal.name!r} works on site "
                                                            f"{principal.site_id!r} only")
            return
        site_id = principal.site_id
    subscription = services.hub.subscribe(site_id=site_id, floor=floor, tag_id=tag_id)

    async def send() -> None:
        await websocket.send_json({"type": "hello", "filters": {"site_id": site_id, "floor": floor, "tag_id": tag_id}})
        while True:
            await websocket.send_text(await subscription.next_frame_text())

    async def receive() -> None:
        with contextlib.suppress(WebSocketDisconnect):
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                text = message.get("text")
                subscription.reply(_reply_to(text) if text is not None else {
                    "type": "error", "field": "message", "message": "binary messages are not understood"})

    tasks = [asyncio.create_task(send()), asyncio.create_task(receive())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        services.hub.unsubscribe(subscription)
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
