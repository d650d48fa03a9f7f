"""Keys on the wire: ``Authorization: Bearer`` on HTTP, ``?token=`` or a first ``auth`` message
on the websocket, and the browser Origin check (CONTRACT §7)."""

from __future__ import annotations

import asyncio
import json
from typing import Annotated
from urllib.parse import urlsplit

from fastapi import Depends, Request, Security, WebSocket, WebSocketDisconnect
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from app.auth.service import OPEN, Principal, Unauthenticated

bearer = HTTPBearer(
    auto_error=False, scheme_name="ApiKey",
    description="An API key (`locus auth create-key`, or `POST /api/v1/keys`): `Authorization: Bearer locus_...`.",
)
WS_AUTH_TIMEOUT_S = 5.0
WS_UNAUTHENTICATED, WS_FORBIDDEN, WS_BAD_REQUEST, WS_TRY_AGAIN = 4401, 4403, 4400, 1013


async def principal_for(services, secret: str) -> Principal:
    """The key's principal, looked up off the event loop on a cache miss; 401 if unknown."""
    hit, principal = services.keys.cached(secret)
    if not hit:
        loop = asyncio.get_running_loop()
        principal = await loop.run_in_executor(services.keys.executor, services.keys.lookup, secret)
    if principal is None:
        raise Unauthenticated("unknown or revoked API key", invalid=True)
    return principal


def bearer_token(request: Request) -> str | None:
    """The key of ``Authorization: Bearer <key>`` (the scheme in any case), None without one
    (as FastAPI's ``HTTPBearer`` reads it)."""
    header = request.headers.get("authorization")
    if not header:
        return None
    scheme, _, token = header.partition(" ")
    return token if scheme.lower() == "bearer" and token else None


async def authorize(request: Request, scope: str, secret: str | None) -> Principal:
    """The caller's principal, refused unless it holds ``scope`` (and, on routes under
    ``/sites/{site_id}``, works on that site); ``secret``: the request's bearer key."""
    services = request.app.state.services
    if services.settings.auth == "off":
        return OPEN
    if secret is None:
        given = request.headers.get("authorization")
        raise Unauthenticated("missing API key: send 'Authorization: Bearer <key>'" if not given else
                              "the Authorization header must be 'Bearer <key>'")
    principal = await principal_for(services, secret)
    principal.require_scope(scope)
    site_id = request.path_params.get("site_id")
    if site_id is not None:
        principal.require_site(site_id)
    return principal


def require(scope: str):
    """A dependency: :func:`authorize` for ``scope``."""

    async def _principal(
        request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Security(bearer)]
    ) -> Principal:
        return await authorize(request, scope, None if credentials is None else credentials.credentials)

    _principal.__name__ = f"require_{scope}"
    return _principal


IngestKey = Annotated[Principal, Depends(require("ingest"))]
ReadKey = Annotated[Principal, Depends(require("read"))]
AdminKey = Annotated[Principal, Depends(require("admin"))]


def origin_allowed(origin: str | None, host: str | None, allowed: tuple[str, ...] | None) -> bool:
    """A browser's Origin against LOCUS_ALLOWED_ORIGINS (None: the server's own origin, i.e. the
    Host the browser connected to; ``*``: any). Clients that send no Origin are not browsers."""
    if origin is None:
        return True
    if allowed is not None:
        return "*" in allowed or origin.rstrip("/") in allowed
    return urlsplit(origin).netloc.lower() == (host or "").lower()


async def authenticate_websocket(websocket: WebSocket, services, token: str | None) -> Principal | None:
    """After ``accept``: the principal of ``?token=`` or of a first ``{"type": "auth", "token"}``
    message within 5 s; on failure the socket is closed (4401 no or unknown key, 4403 wrong
    scope, 1013 database unavailable) and None returned."""
    if services.settings.auth == "off":
        return OPEN
    from app.storage.db import DatabaseUnavailable

    if token is None:
        try:
            text = await asyncio.wait_for(websocket.receive_text(), timeout=WS_AUTH_TIMEOUT_S)
            message = json.loads(text)
            token = message.get("token") if isinstance(message, dict) and message.get("type") == "auth" else None
        except WebSocketDisconnect:
            return None
        except (asyncio.TimeoutError, ValueError, KeyError, RuntimeError):
            token = None
        if not isinstance(token, str) or not token:
            await websocket.close(code=WS_UNAUTHENTICATED, reason="send ?token=<key> or {\"type\": \"auth\", "
                                                                  "\"token\": <key>} within 5 s")
            return None
    try:
        principal = await asyncio.wait_for(principal_for(services, token), timeout=WS_AUTH_TIMEOUT_S)
    except Unauthenticated:
        await websocket.close(code=WS_UNAUTHENTICATED, reason="unknown or revoked API key")
        return None
    except (DatabaseUnavailable, asyncio.TimeoutError):
        await websocket.close(code=WS_TRY_AGAIN, reason="database unavailable; try again")
        return None
    if not principal.allows("read"):
        await websocket.close(code=WS_FORBIDDEN, reason=f"key {principal.name!r} has scope {principal.scope!r}; "
                                                        "the stream needs 'read'")
        return None
    return principal
