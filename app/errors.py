"""One error type that carries its HTTP status, rendered by one handler."""

from __future__ import annotations

from collections.abc import Sequence

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException


class LocusError(Exception):
    """An error a client can act on: ``status`` is the HTTP status, ``field`` the offending input."""

    def __init__(
        self,
        message: str,
        *,
        status: int = 422,
        field: str | None = None,
        errors: list[dict] | None = None,
        headers: dict[str, str] | None = None,
    ):
        super().__init__(message)
        self.message = message
        self.status = status
        self.field = field
        self.headers = headers
        self.errors = errors if errors is not None else (
            [{"field": field, "message": message}] if field else []
        )

    @classmethod
    def from_errors(cls, errors: list[dict], *, status: int = 422) -> LocusError:
        """One error for several problems, each ``{"field": ..., "message": ...}``."""
        return cls(join_errors(errors), status=status, errors=errors)

    def response(self) -> JSONResponse:
        return JSONResponse(status_code=self.status, content=self.to_dict(), headers=self.headers)

    def to_dict(self) -> dict:
        detail = f"{self.field}: {self.message}" if self.field else self.message
        return {"detail": detail, "errors": self.errors}


class NotFound(LocusError):
    def __init__(self, message: str, *, field: str | None = None):
        super().__init__(message, status=404, field=field)


class Conflict(LocusError):
    def __init__(self, message: str, *, field: str | None = None):
        super().__init__(message, status=409, field=field)


class TooLarge(LocusError):
    def __init__(self, message: str, *, field: str | None = None):
        super().__init__(message, status=413, field=field)


def format_loc(loc: Sequence[str | int]) -> str:
    """``("body", 0, "ranges", 1, "distance_m")`` -> ``"[0].ranges[1].distance_m"``."""
    out = ""
    for part in loc:
        if part in ("body", "query", "path") and not out:
            continue
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out or "body"


def validation_errors(errors: Sequence[dict], *, prefix: Sequence[str | int] = ()) -> list[dict]:
    """Pydantic's error list in Locus' shape, with readable field paths."""
    rendered = []
    for error in errors:
        loc = [*prefix, *error.get("loc", ())]
        # Union and tagged-model wrappers put type names in the path; they name no field.
        loc = [p for p in loc if not (isinstance(p, str) and ("[" in p or p.startswith("function-")))]
        message = error.get("msg", "invalid")
        if error.get("type") == "extra_forbidden":
            message = "unknown field"
        rendered.append({"field": format_loc(loc), "message": message})
    return rendered


def join_errors(errors: list[dict]) -> str:
    detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors[:10])
    if len(errors) > 10:
        detail += f"; and {len(errors) - 10} more"
    return detail


def unprocessable(errors: list[dict]) -> JSONResponse:
    return JSONResponse(status_code=422, content={"detail": join_errors(errors), "errors": errors})


def install_error_handlers(app: FastAPI) -> None:
    """LocusError renders itself; request validation is a 422 naming the fields; a stray
    HTTPException (FastAPI's own, such as 405) keeps the error shape. Anything else is caught
    by :class:`app.middleware.RequestContext` as a JSON 500 with a request id."""

    @app.exception_handler(LocusError)
    async def _locus_error(_: Request, exc: LocusError) -> JSONResponse:
        return exc.response()

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        return unprocessable(validation_errors(exc.errors()))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else "request refused"
        return JSONResponse(status_code=exc.status_code, content={"detail": detail, "errors": []},
                            headers=getattr(exc, "headers", None))
