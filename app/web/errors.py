"""Errors as JSON with a precise ``detail`` string (and the field-level list beside it)."""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel


class ErrorOut(BaseModel):
    detail: str


class ValidationErrorOut(BaseModel):
    detail: str
    errors: list[dict]


def _loc(loc: tuple) -> str:
    return ".".join(str(x) for x in loc if x != "body") or "body"


def install(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = []
        for e in exc.errors():
            item = {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type")}
            if "input" in e:
                item["input"] = repr(e["input"])[:80]
            errors.append(item)
        detail = "; ".join(
            f"{_loc(tuple(e['loc']))}: {e['msg']}"
            + (f" (got {e['input']})" if "input" in e else "")
            for e in errors
        )
        return JSONResponse(status_code=422, content={"detail": detail, "errors": errors})
