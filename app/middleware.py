"""What every HTTP answer goes through: a request id, body limits, security headers and a
JSON 500 for the unexpected.

One pure ASGI middleware (no per-request task or body copy, unlike ``BaseHTTPMiddleware``):

- **Request id.** ``X-Request-ID`` from a proxy when it is sane, else a new one; on every
  answer, in every log line of the request (:class:`RequestIdFilter`) and in a 500's body.
- **Body limits before parsing.** A ``Content-Length`` over the route's limit is answered 413
  without reading a byte; a chunked body is counted as it arrives and cut off at the limit.
  Either way the answer says ``Connection: close``, since the rest of the body is unread.
- **Security headers.** ``nosniff``, a CSP (strict for the API, the dashboard's own for its
  pages), ``frame-ancestors 'none'``, no referrer, no caching of API answers.
- **The unexpected.** An exception that escapes the application is logged once with its
  traceback and request id and answered as a JSON 500 carrying the id; the connection stays
  usable (Starlette's own handler re-raises, and uvicorn then drops the connection).
"""

from __future__ import annotations

import contextvars
import json
import logging
import re
import secrets
from collections.abc import Callable

log = logging.getLogger("locus.http")
REQUEST_ID: contextvars.ContextVar[str | None] = contextvars.ContextVar("locus_request_id", default=None)
_SANE_ID = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")

API_CSP = "default-src 'none'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'; sandbox"
DASHBOARD_CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
                 "connect-src 'self'; font-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; "
                 "frame-ancestors 'none'")
# The interactive docs (local Swagger UI / ReDoc files) start from an inline script.
DOCS_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
            "img-src 'self' data:; connect-src 'self'; worker-src 'self' blob:; frame-ancestors 'none'")


def _csp_for(path: str) -> str:
    if path == "/" or path.startswith("/static/"):
        return DASHBOARD_CSP
    if path in ("/docs", "/redoc", "/docs/oauth2-redirect"):
        return DOCS_CSP
    return API_CSP


def _json_answer(status: int, body: dict, *, request_id: str, close: bool = False) -> tuple[dict, dict]:
    payload = json.dumps(body).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode())]
    if close:
        headers.append((b"connection", b"close"))
    headers += _security_headers("/api", request_id, [])
    return ({"type": "http.response.start", "status": status, "headers": headers},
            {"type": "http.response.body", "body": payload})


def _security_headers(path: str, request_id: str, existing: list[tuple[bytes, bytes]]) -> list[tuple[bytes, bytes]]:
    present = {name.lower() for name, _ in existing}
    out = [
        (b"x-request-id", request_id.encode()),
        (b"x-content-type-options", b"nosniff"),
        (b"x-frame-options", b"DENY"),
        (b"referrer-policy", b"no-referrer"),
    ]
    if b"content-security-policy" not in present:
        out.append((b"content-security-policy", _csp_for(path).encode()))
    if path.startswith("/api/") and b"cache-control" not in present:
        out.append((b"cache-control", b"no-store"))
    return out


class RequestContext:
    """The middleware described in the module docstring. ``body_limit(method, path)`` gives the
    largest body, in bytes, a route takes."""

    def __init__(self, app, *, body_limit: Callable[[str, str], int]):
        self.app = app
        self.body_limit = body_limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path = scope.get("path", "")
        headers = dict(scope.get("headers") or [])
        given = headers.get(b"x-request-id", b"").decode("latin-1")
        request_id = given if _SANE_ID.match(given) else secrets.token_hex(8)
        token = REQUEST_ID.set(request_id)
        try:
            await self._handle(scope, receive, send, path, headers, request_id)
        finally:
            REQUEST_ID.reset(token)

    async def _handle(self, scope, receive, send, path, headers, request_id):
        limit = self.body_limit(scope.get("method", "GET"), path)
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                declared_bytes = int(declared)
            except ValueError:
                await self._send_error(send, 400, "body", "Content-Length is not a number", request_id, close=True)
                return
            if declared_bytes > limit:
                await self._send_error(send, 413, "body", f"body of {declared_bytes} bytes exceeds the limit of "
                                       f"{limit} bytes for this route", request_id, close=True)
                return

        received = 0
        too_large = False
        started = False
        swallowing = False

        async def counted_receive():
            nonlocal received, too_large
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    too_large = True
                    # The application sees the client go away and stops reading.
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message):
            nonlocal started, swallowing
            if swallowing:
                return
            if message["type"] == "http.response.start":
                _count_answer(scope, message["status"] if not too_large else 413)
                if too_large:
                    swallowing = True
                    started = True
                    await self._send_error(send, 413, "body", f"body exceeds the limit of {limit} bytes for this "
                                           "route", request_id, close=True)
                    return
                started = True
                message = {**message, "headers": [*message.get("headers", []),
                                                  *_security_headers(path, request_id, message.get("headers", []))]}
            await send(message)

        try:
            await self.app(scope, counted_receive, guarded_send)
        except Exception:
            if too_large and not started:
                await self._send_error(send, 413, "body", f"body exceeds the limit of {limit} bytes for this route",
                                       request_id, close=True)
                return
            log.exception("unexpected error answering %s %s (request %s)", scope.get("method"), path, request_id)
            if not started:
                _count_answer(scope, 500)
                start, body = _json_answer(500, {
                    "detail": f"internal error; the server's log has the details under request id {request_id}",
                    "errors": [], "request_id": request_id}, request_id=request_id)
                await send(start)
                await send(body)
            return
        if too_large and not started:
            await self._send_error(send, 413, "body", f"body exceeds the limit of {limit} bytes for this route",
                                   request_id, close=True)

    @staticmethod
    async def _send_error(send, status: int, field: str, message: str, request_id: str, *, close: bool) -> None:
        start, body = _json_answer(status, {"detail": f"{field}: {message}", "errors": [
            {"field": field, "message": message}]}, request_id=request_id, close=close)
        await send(start)
        await send(body)


def _count_answer(scope, status: int) -> None:
    from app import metrics

    route = scope.get("route")
    template = getattr(route, "path", None) or ("/static" if scope.get("path", "").startswith("/static/") else "other")
    metrics.http_requests.labels(template, f"{status // 100}xx").inc()


class RequestIdFilter(logging.Filter):
    """Adds ``request_id`` to every record (``-`` outside a request)."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = REQUEST_ID.get() or "-"
        return True


_SECRET_IN_QUERY = re.compile(r"(?i)(token|key|secret)=[^&\s\"]+")


class RedactSecrets(logging.Filter):
    """Masks ``token=...`` in logged URLs (the websocket's ``?token=``, in uvicorn's access log)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple) and record.args:
            record.args = tuple(_SECRET_IN_QUERY.sub(r"\1=***", a) if isinstance(a, str) else a for a in record.args)
        if isinstance(record.msg, str) and "=" in record.msg:
            record.msg = _SECRET_IN_QUERY.sub(r"\1=***", record.msg)
        return True


def install_log_filters() -> None:
    """Redact secrets in uvicorn's access and error logs and tag Locus' records with the
    request id. Idempotent."""
    for name in ("uvicorn.access", "uvicorn.error", "uvicorn", "locus"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactSecrets) for f in logger.filters):
            logger.addFilter(RedactSecrets())
    for handler in logging.getLogger().handlers:
        if not any(isinstance(f, RequestIdFilter) for f in handler.filters):
            handler.addFilter(RequestIdFilter())
