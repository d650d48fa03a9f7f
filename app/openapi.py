"""The OpenAPI schema, complete: bodies the routes read themselves, every error answer and its
shape, the security scheme.

Routes that read their body themselves (for the media-type check, the size limit and one-pass
JSON validation, see :mod:`app.bodies`) declare it with :func:`body_of`; their models are
added to the schema's components here, since FastAPI only lists models it parses itself.
"""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel, Field

from app.bodies import JSON, JSON_LINES

REF = "#/components/schemas/{model}"


class FieldError(BaseModel):
    field: str | None = Field(description="The offending input: a JSON path into the body (`[2].ranges[0].distance_m`), "
                                           "a query parameter or header name.")
    message: str


class ErrorBody(BaseModel):
    """Every error answer (4xx and 5xx) has this shape."""

    detail: str = Field(description="Every problem in one line: `field: message; ...`.")
    errors: list[FieldError] = Field(default_factory=list)
    request_id: str | None = Field(default=None, description="On a 500: the id under which the server logged it.")


_DESCRIPTIONS = {
    400: "The body is not valid JSON (or JSON Lines).",
    401: "No API key, or one this server does not know.",
    403: "The key's scope or site does not allow this.",
    404: "No such site, item or position.",
    409: "It exists already.",
    412: "If-Match names an older version of the site: reload, re-apply your edit, and send it again.",
    413: "Too large: the body, or a count past a limit (reports, APs, tags, walls, zones); the message names the setting.",
    415: "The body's Content-Type is not one this route takes.",
    422: "Invalid input; each problem is named by its field.",
    500: "An unexpected error; its request id is in the server's log.",
    503: "The database (or broker) cannot be reached; retry after Retry-After seconds.",
}
_HEADERS = {
    401: {"WWW-Authenticate": {"description": "`Bearer`", "schema": {"type": "string"}}},
    503: {"Retry-After": {"description": "Seconds to wait before retrying.", "schema": {"type": "integer"}}},
}
_registered: dict[str, type[BaseModel]] = {}


def errors_for(*statuses: int) -> dict:
    """``responses=`` for a route: each status with the error shape (and its headers)."""
    return {status: {"model": ErrorBody, "description": _DESCRIPTIONS[status],
                     **({"headers": _HEADERS[status]} if status in _HEADERS else {})} for status in statuses}


def body_of(model: type[BaseModel] | tuple[type[BaseModel], ...] | None, *, array: bool = False,
            array_only: bool = False, media_types: tuple[str, ...] = (JSON,), json_lines: bool = False,
            description: str | None = None) -> dict:
    """``openapi_extra=`` declaring the body a route reads itself: ``model`` (or any of several),
    or an array of them (``array``: one or an array; ``array_only``), optionally also as JSON
    Lines."""
    if model is None:
        schema: dict = {"type": "object"}
    else:
        models = model if isinstance(model, tuple) else (model,)
        refs = []
        for each in models:
            _registered[each.__name__] = each
            refs.append({"$ref": REF.format(model=each.__name__)})
        schema = refs[0] if len(refs) == 1 else {"oneOf": refs}
    if array_only:
        schema = {"type": "array", "items": schema, "minItems": 1}
    elif array:
        schema = {"oneOf": [schema, {"type": "array", "items": schema, "minItems": 1}]}
    content = {media: {"schema": schema} for media in media_types}
    if json_lines:
        for media in JSON_LINES[:1]:
            content[media] = {"schema": {"type": "string", "description": "one JSON object per line"}}
    body = {"required": True, "content": content}
    if description:
        body["description"] = description
    return {"requestBody": body}


def install_openapi(app: FastAPI) -> None:
    def openapi() -> dict:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, summary=app.summary,
                             description=app.description, routes=app.routes)
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        for name, model in _registered.items():
            model_schema = model.model_json_schema(ref_template=REF)
            for def_name, definition in model_schema.pop("$defs", {}).items():
                components.setdefault(def_name, definition)
            components.setdefault(name, model_schema)
        for name, model in (("ErrorBody", ErrorBody), ("FieldError", FieldError)):
            model_schema = model.model_json_schema(ref_template=REF)
            model_schema.pop("$defs", None)
            components.setdefault(name, model_schema)
        _complete_answers(schema)
        for name in ("HTTPValidationError", "ValidationError"):
            components.pop(name, None)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi


_OPEN = {"/api/v1/health", "/api/v1/ready"}


def _complete_answers(schema: dict) -> None:
    """Every operation lists the errors it can answer, all in the ``ErrorBody`` shape: FastAPI's
    own 422 schema is replaced (Locus renders validation errors its own way), every keyed
    route can answer 401/403 and 503, every route 500, and every route with a body 413/415."""
    error_ref = {"$ref": REF.format(model="ErrorBody")}
    for path, operations in schema.get("paths", {}).items():
        for operation in operations.values():
            if not isinstance(operation, dict) or "responses" not in operation:
                continue
            responses = operation["responses"]
            wanted = [500] + ([] if path in _OPEN else [401, 403, 422, 503])
            if "requestBody" in operation:
                wanted += [400, 413, 415, 422]
            for status in wanted:
                responses.setdefault(str(status), {"description": _DESCRIPTIONS[status],
                                                   **({"headers": _HEADERS[status]} if status in _HEADERS else {})})
            for status, answer in responses.items():
                if status.isdigit() and int(status) >= 400 and not (path in _OPEN and status == "503"):
                    answer["content"] = {"application/json": {"schema": error_ref}}
            if path not in _OPEN:
                operation.setdefault("security", [{"ApiKey": []}])
    schemes = schema.setdefault("components", {}).setdefault("securitySchemes", {})
    schemes.setdefault("ApiKey", {"type": "http", "scheme": "bearer",
                                  "description": "An API key: `Authorization: Bearer locus_...`."})
