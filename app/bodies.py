"""Request bodies: the media type checked (415), the size bounded (by the middleware), the JSON
parsed and validated in one pass by pydantic's own parser.

Parsing with ``TypeAdapter.validate_json`` instead of ``json.loads`` + validation is faster and
safer: nesting past pydantic's recursion limit, integers too long to convert and invalid UTF-8
are clean "not valid JSON" answers (400) instead of exceptions, and no intermediate Python
objects are built for a body that is refused.
"""

from __future__ import annotations

from collections.abc import Iterable

from fastapi import Request
from pydantic import TypeAdapter, ValidationError

from app.errors import LocusError, validation_errors

JSON = "application/json"
JSON_LINES = ("application/x-ndjson", "application/jsonl", "application/jsonlines", "application/x-jsonlines")


def media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def require_media_type(request: Request, allowed: Iterable[str] = (JSON,)) -> str:
    """The body's media type, or a 415 naming what the route takes. A write with any other type
    is refused, so a page on a foreign origin (which can only send form and text/plain bodies
    without asking first) cannot post."""
    allowed = tuple(allowed)
    given = media_type(request)
    if given not in allowed:
        raise LocusError(f"Content-Type must be {' or '.join(allowed)}, got {given or 'none'!r}",
                         status=415, field="content-type")
    return given


def parse_json(body: bytes, adapter: TypeAdapter, *, strip_index: bool = False):
    """``body`` validated by ``adapter``: 400 when it is not JSON, 422 naming each bad field.
    ``strip_index`` drops the leading ``[0]`` of field paths (a single object validated as a
    list of one)."""
    if not body.strip():
        raise LocusError("empty body", field="body")
    try:
        return adapter.validate_json(body)
    except ValidationError as exc:
        errors = exc.errors()
        broken = next((e for e in errors if e.get("type") == "json_invalid"), None)
        if broken is not None:
            raise LocusError(f"body is not valid JSON ({broken.get('msg', 'invalid')})", status=400,
                             field="body") from None
        rendered = validation_errors(errors)
        if strip_index:
            for error in rendered:
                error["field"] = error["field"].removeprefix("[0]").removeprefix(".") or "body"
        raise LocusError.from_errors(rendered) from None


async def read_json(request: Request, adapter: TypeAdapter):
    """The request's JSON body validated by ``adapter`` (media type checked first)."""
    require_media_type(request)
    return parse_json(await request.body(), adapter)
