"""Errors as JSON with a precise ``detail`` string (and the field-level list beside it), and
as a page with a sentence and a way back where a browser asked for a page (``wants_html``).

The OpenAPI schema states every status the app answers with: FastAPI's own 422 entry
describes ``detail`` as a list, which is not what this app sends, so ``install`` replaces it
with ``ValidationErrorOut``, and adds 401/403 to every operation behind the login.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from typing import Any

from fastapi import FastAPI, Request, Response
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.routing import APIRoute
from pydantic import BaseModel, Field
from sqlalchemy.exc import DataError
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.services.errors import ServiceError


class ErrorOut(BaseModel):
    detail: str


class FieldError(BaseModel):
    loc: list[str | int]
    msg: str
    type: str | None = None
    input: str | None = Field(None, description="repr of the rejected value, cut to 80 chars")
    message: str | None = Field(
        None, description="the problem as a sentence for a person, naming the field and its range"
    )


class ValidationErrorOut(BaseModel):
    detail: str = Field(description="every problem in one line: 'field: message (got value)'")
    errors: list[FieldError] = Field(
        default_factory=list,
        description="one item per field; absent when the check was not on a single field",
    )


NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorOut, "description": "not found"}}
CONFLICT: dict[int | str, dict[str, Any]] = {409: {"model": ErrorOut, "description": "conflict"}}
INVALID: dict[int | str, dict[str, Any]] = {
    422: {"model": ValidationErrorOut, "description": "the request is not valid"}
}
TOO_LARGE: dict[int | str, dict[str, Any]] = {
    413: {"model": ErrorOut, "description": "the request body is too large"}
}
AUTH: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorOut, "description": "not logged in"},
    403: {
        "model": ErrorOut,
        "description": "CSRF token missing or wrong, role not allowed, not a member of the "
        "study (or a role too low in it), or published data (read-only)",
    },
}


def _loc(loc: tuple[Any, ...]) -> str:
    return ".".join(str(x) for x in loc if x != "body") or "body"


SMALL_BODY_BYTES = 1024 * 1024  # JSON and form bodies; uploads have their own limit

# One plain sentence per status for the error page; the precise detail follows it.
HEADLINES: dict[int, str] = {
    400: "The request could not be read.",
    401: "You are not logged in.",
    403: "You may not do that here.",
    404: "There is nothing at this address.",
    405: "This address does not take that kind of request.",
    409: "That cannot be done in the current state.",
    413: "What was sent is too large.",
    422: "Something in the request is not valid.",
    429: "Too many requests at once: wait a little and try again.",
}


def wants_html(request: Request) -> bool:
    """A page request from a browser: not the JSON API, and the client asked for HTML."""
    path = request.url.path
    if path.startswith("/api/") or path in ("/openapi.json", "/docs"):
        return False
    return "text/html" in request.headers.get("accept", "")


def _sentence(text: str) -> str:
    text = text.strip()
    text = text[:1].upper() + text[1:]
    return text if text.endswith((".", "!", "?")) else text + "."


def in_words(e: Mapping[str, Any], label: str | None = None) -> str:
    """One Pydantic validation error as a sentence that names the field (``label``, else the
    last part of its location) and what it allows, in place of Pydantic's own phrases
    ("Input should be greater than 0"). A validator's own message (a ``ValueError`` the model
    raises, already in words) is kept, without Pydantic's "Value error, " prefix."""
    loc = [str(x) for x in e.get("loc", ()) if x not in ("body", "query", "path", "form")]
    name = label or (loc[-1].replace("_", " ") if loc else "the request")
    got = e.get("input")
    kind = str(e.get("type") or "")
    ctx = e.get("ctx") or {}
    shown = f"“{got}”" if isinstance(got, str | int | float) and not isinstance(got, bool) else ""
    is_text = isinstance(got, str) and kind.startswith("string_")
    if kind in ("value_error", "assertion_error"):
        return _sentence(str(e.get("msg", "")).removeprefix("Value error, ").removeprefix(
            "Assertion failed, "))  # fmt: skip
    if kind.startswith("int_") or kind == "int_parsing":
        return _sentence(f"{name}: {shown or 'the value'} is not a whole number")
    if kind.startswith("float_"):
        return _sentence(f"{name}: {shown or 'the value'} is not a number")
    if kind == "missing":
        return _sentence(f"{name} is required")
    if kind == "greater_than":
        return _sentence(
            f"{name} must be more than {ctx.get('gt')}" + (f", not {got}" if shown else "")
        )
    if kind == "greater_than_equal":
        return _sentence(
            f"{name} must be {ctx.get('ge')} or more" + (f", not {got}" if shown else "")
        )
    if kind == "less_than":
        return _sentence(
            f"{name} must be less than {ctx.get('lt')}" + (f", not {got}" if shown else "")
        )
    if kind == "less_than_equal":
        return _sentence(
            f"{name} must be {ctx.get('le')} or less" + (f", not {got}" if shown else "")
        )
    if kind == "string_too_short" or (kind == "too_short" and is_text):
        n = ctx.get("min_length", 1)
        return _sentence(f"{name} is empty" if n == 1 else f"{name} needs at least {n} characters")
    if kind == "string_too_long":
        return _sentence(f"{name} is longer than {ctx.get('max_length')} characters")
    if kind == "too_short":
        return _sentence(f"{name}: give at least {ctx.get('min_length', 1)} value(s)")
    if kind == "too_long":
        return _sentence(f"{name}: give at most {ctx.get('max_length')} value(s)")
    if kind in ("literal_error", "enum"):
        return _sentence(
            f"{name} must be one of {ctx.get('expected')}" + (f", not {shown}" if shown else "")
        )
    if kind == "extra_forbidden":
        return _sentence(f"{name} is not a field this takes")
    if kind == "bool_parsing":
        return _sentence(f"{name}: {shown or 'the value'} is not yes or no (true or false)")
    return _sentence(f"{name}: {e.get('msg', 'not valid')}")


def _field_sentence(e: dict[str, Any]) -> str:
    """One validation problem in words (no Pydantic jargon), for the error page."""
    return in_words(e)


def _back(request: Request) -> tuple[str, str]:
    """Where the error page's link leads: the page a form came from, else the study list."""
    path = request.url.path.rstrip("/")
    if request.method == "POST" and path.endswith("/new"):
        return path, "Back to the form"
    if path.startswith("/sessions/") or path.startswith("/studies/"):
        return "/", "Back to the studies"
    if path.startswith("/bc"):
        return "/bc", "Back to the BC models"
    return "/", "Back to the studies"


def error_page(request: Request, status: int, sentences: list[str]) -> HTMLResponse:
    from app.web.pages import templates

    href, label = _back(request)
    return templates.TemplateResponse(
        request,
        "error.html",
        {
            "status": status,
            "headline": HEADLINES.get(status, "Something went wrong."),
            "sentences": [s for s in sentences if s],
            "back_href": href,
            "back_label": label,
        },
        status_code=status,
    )


def install(app: FastAPI) -> None:
    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == 413 and exc.detail == "Content Too Large":
            # Starlette's body limit: say which limit, so a client knows what to send.
            limit = request.scope.get("starlette.max_body_size")
            detail = f"request body larger than the limit of {limit} bytes for this route"
            if wants_html(request):
                return error_page(request, 413, [detail])
            return JSONResponse({"detail": detail}, status_code=413)
        if wants_html(request) and exc.status_code >= 400:
            detail = exc.detail if isinstance(exc.detail, str) else ""
            if exc.status_code == 404 and detail == "Not Found":
                detail = f"{request.url.path} is not a page of this app."
            return error_page(request, exc.status_code, [detail])
        return await http_exception_handler(request, exc)

    app.openapi = lambda: document(app)  # type: ignore[method-assign]

    @app.exception_handler(OverflowError)
    @app.exception_handler(DataError)
    async def _out_of_range(_request: Request, exc: Exception) -> JSONResponse:
        # An id or count past the 64-bit column range (SQLite's driver raises OverflowError,
        # PostgreSQL a DataError) names nothing that can exist: the request is invalid.
        text = str(getattr(exc, "orig", exc))
        if isinstance(exc, OverflowError) and "SQLite INTEGER" not in text:
            raise exc
        if isinstance(exc, DataError) and "out of range" not in text:
            raise exc
        return JSONResponse(
            status_code=422,
            content={"detail": f"a number is outside the range the database can store: {text}"},
        )

    @app.exception_handler(ServiceError)
    async def _refused(request: Request, exc: ServiceError) -> Response:
        # The one place a service's refusal becomes an HTTP answer: its kind names the status.
        if wants_html(request):
            return error_page(request, exc.status, [str(exc.detail).splitlines()[0]])
        return JSONResponse(status_code=exc.status, content={"detail": exc.detail})

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> Response:
        if wants_html(request):
            found = [dict(e) for e in exc.errors()]
            status = 422
            if any(e.get("loc", ("",))[0] == "path" for e in found):
                # /studies/abc names nothing that can exist: no such page.
                status = 404
            return error_page(request, status, [_field_sentence(e) for e in found])
        errors = []
        for e in exc.errors():
            # A validator's own message is already words: Pydantic's prefix is not.
            msg = str(e.get("msg", "")).removeprefix("Value error, ")
            item = {"loc": list(e.get("loc", ())), "msg": msg, "type": e.get("type"),
                    "message": in_words(e)}  # fmt: skip
            if "input" in e:
                item["input"] = repr(e["input"])[:80]
            errors.append(item)
        detail = "; ".join(
            f"{_loc(tuple(e['loc']))}: {e['msg']}"
            + (f" (got {e['input']})" if "input" in e else "")
            for e in errors
        )
        return JSONResponse(status_code=422, content={"detail": detail, "errors": errors})


def _api_routes(app: FastAPI) -> list[Any]:
    """The operations with their effective dependencies (those of include_router too)."""
    from fastapi import routing

    iter_contexts = getattr(routing, "iter_route_contexts", None)
    if iter_contexts is None:  # FastAPI before included routers were kept lazily
        return [r for r in app.routes if isinstance(r, APIRoute)]
    return [c for c in iter_contexts(app.routes) if isinstance(c.original_route, APIRoute)]


def _needs_login(route: Any) -> bool:
    from app.web import auth

    guards = {auth.require_user, auth.require_admin}
    stack = [route.dependant]
    while stack:
        d = stack.pop()
        if d.call in guards:
            return True
        stack.extend(d.dependencies)
    return False


_REF = re.compile(r"#/components/schemas/([A-Za-z0-9_.-]+)")


def _ref(name: str) -> dict[str, str]:
    return {"$ref": f"#/components/schemas/{name}"}


def _error(description: str) -> dict[str, Any]:
    return {
        "description": description,
        "content": {"application/json": {"schema": _ref("ErrorOut")}},
    }


def document(app: FastAPI) -> dict[str, Any]:
    """The OpenAPI schema with the error answers this app really gives."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(
        title=app.title,
        version=app.version,
        description=app.description,
        routes=app.routes,
    )
    schemas = schema.setdefault("components", {}).setdefault("schemas", {})
    for model in (ErrorOut, ValidationErrorOut):
        js = model.model_json_schema(ref_template="#/components/schemas/{model}")
        for name, sub in js.pop("$defs", {}).items():
            schemas.setdefault(name, sub)
        schemas.setdefault(model.__name__, js)
    guarded = {
        (route.path_format, method.lower())
        for route in _api_routes(app)
        if route.include_in_schema and _needs_login(route)
        for method in route.methods
    }
    for path, ops in schema.get("paths", {}).items():
        for method, op in ops.items():
            responses = op.setdefault("responses", {})
            default_422 = responses.get("422", {}).get("content", {}).get("application/json", {})
            if default_422.get("schema") == _ref("HTTPValidationError"):
                responses["422"] = {
                    "description": "the request is not valid",
                    "content": {"application/json": {"schema": _ref("ValidationErrorOut")}},
                }
            # FastAPI answers 400 for a body it cannot decode (not JSON, not UTF-8).
            if "requestBody" in op:
                responses.setdefault("400", _error("the body could not be parsed"))
            if any(p.get("in") == "path" for p in op.get("parameters", [])):
                responses.setdefault("404", _error("not found"))
            if (path, method) in guarded:
                for code, spec in AUTH.items():
                    responses.setdefault(str(code), _error(spec["description"]))
    # FastAPI's own validation models are left unused by the replacement above.
    for name in ("HTTPValidationError", "ValidationError"):
        in_use = set(_REF.findall(json.dumps({"p": schema["paths"], "c": schemas})))
        if name not in in_use:
            schemas.pop(name, None)
    app.openapi_schema = schema
    return schema


class JsonTooLarge:
    """Starlette's body limit answers some oversized requests itself, in plain text ("Content
    Too Large") before any handler runs; this outermost layer words that answer as every
    other error is: JSON with a ``detail`` that names the limit."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rewriting = False

        async def send_json(message: Any) -> None:
            nonlocal rewriting
            if message["type"] == "http.response.start" and message["status"] == 413:
                headers = dict(message.get("headers") or [])
                if headers.get(b"content-type", b"").startswith(b"text/plain"):
                    rewriting = True
                    return
            if rewriting and message["type"] == "http.response.body":
                limit = scope.get("starlette.max_body_size")
                detail = f"request body larger than the limit of {limit} bytes for this route"
                body = json.dumps({"detail": detail}).encode()
                await send(
                    {
                        "type": "http.response.start",
                        "status": 413,
                        "headers": [
                            (b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                        ],
                    }
                )
                await send({"type": "http.response.body", "body": body})
                rewriting = False
                return
            await send(message)

        await self.app(scope, receive, send_json)
