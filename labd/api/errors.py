"""Every failure answers with a 4xx and a JSON body ``{"message": …, "detail": …}`` naming the cause."""

from __future__ import annotations

import json
import logging
import math
from typing import Any

from fastapi import FastAPI, Request, status
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from labd.api.bodies import short_errors
from labd.api.daemon import RunConflict, RunNotFound
from labd.core.errors import ConfigError, HardwareError, LabError, LifecycleError, LogError, SafetyFault
from labd.state.db import StateError
from labd.state.users import UserError, UserExists, UserNotFound

log = logging.getLogger("labd.api")


class SafeJSONResponse(JSONResponse):
    """JSON with every non-ASCII character escaped: text holding a lone surrogate still encodes."""

    def render(self, content: Any) -> bytes:
        return json.dumps(content, ensure_ascii=True, allow_nan=False, separators=(",", ":")).encode("ascii")


def _body(
    message: str, detail: Any = None, code: int = 400, headers: dict[str, str] | None = None
) -> JSONResponse:
    return SafeJSONResponse(
        {"message": message, "detail": _json_safe(jsonable_encoder(detail))},
        status_code=code,
        headers=headers,
    )


def _json_safe(value: Any) -> Any:
    """Echoed input may hold NaN or ±inf, which JSON cannot carry: send those as strings."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


def describe_validation_errors(errors: list[Any]) -> str:
    """``rate_hz: Input should be less than or equal to 20000 (got 30000)`` — field, limit, value."""
    parts = []
    for e in errors:
        loc = [str(p) for p in e.get("loc", ()) if p != "body"]
        # a discriminated union puts the kind's tag in the path: body.trajectory.rate_hz → rate_hz
        if len(loc) > 1 and loc[0] in _KIND_TAGS:
            loc = loc[1:]
        where = ".".join(loc) or "body"
        msg = e.get("msg", "invalid")
        if e.get("type") == "extra_forbidden":
            msg = "unknown field"
        got = e.get("got")
        tail = "" if e.get("type") in ("missing", "extra_forbidden") or got is None else f" (got {got})"
        parts.append(f"{where}: {msg}{tail}")
    return "; ".join(parts) or "invalid request"


_KIND_TAGS: set[str] = set()


def install_error_handlers(app: FastAPI, kind_names: set[str]) -> None:
    _KIND_TAGS.update(kind_names)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = list(exc.errors())
        if any("input" in e for e in errors):  # FastAPI's own (path, query): drop the echoed input
            errors = short_errors(errors)
        return _body(describe_validation_errors(errors), errors, status.HTTP_422_UNPROCESSABLE_CONTENT)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(exc.headers) if exc.headers else None
        return _body(str(exc.detail), exc.detail, exc.status_code, headers)

    @app.exception_handler(ConfigError)
    async def _config(request: Request, exc: ConfigError) -> JSONResponse:
        detail = [{"loc": ["body"], "msg": str(exc), "type": type(exc).__name__}]
        return _body(str(exc), detail, status.HTTP_422_UNPROCESSABLE_CONTENT)

    @app.exception_handler(RunConflict)
    async def _conflict(request: Request, exc: RunConflict) -> JSONResponse:
        return _body(str(exc), None, status.HTTP_409_CONFLICT)

    @app.exception_handler(RunNotFound)
    async def _not_found(request: Request, exc: RunNotFound) -> JSONResponse:
        return _body(str(exc), None, status.HTTP_404_NOT_FOUND)

    @app.exception_handler(UserError)
    async def _user(request: Request, exc: UserError) -> JSONResponse:
        if isinstance(exc, UserNotFound):
            return _body(str(exc), None, status.HTTP_404_NOT_FOUND)
        if isinstance(exc, UserExists):
            return _body(str(exc), None, status.HTTP_409_CONFLICT)
        return _body(str(exc), None, status.HTTP_422_UNPROCESSABLE_CONTENT)

    @app.exception_handler(StateError)
    async def _state(request: Request, exc: StateError) -> JSONResponse:
        log.error("state database on %s %s: %s", request.method, request.url.path, exc)
        detail = {"database": str(exc.path or ""), "problem": exc.problem}
        return _body(str(exc), detail, status.HTTP_503_SERVICE_UNAVAILABLE)

    @app.exception_handler(LabError)
    async def _lab(request: Request, exc: LabError) -> JSONResponse:
        if isinstance(exc, SafetyFault | LifecycleError):
            return _body(str(exc), None, status.HTTP_409_CONFLICT)
        if isinstance(exc, LogError):
            log.error("log error on %s %s: %s", request.method, request.url.path, exc)
            return _body(f"the run log cannot be written: {exc}", None, status.HTTP_503_SERVICE_UNAVAILABLE)
        if isinstance(exc, HardwareError):
            log.error("rig error on %s %s: %s", request.method, request.url.path, exc)
            return _body(f"the rig is not available: {exc}", None, status.HTTP_503_SERVICE_UNAVAILABLE)
        return _body(str(exc), None, status.HTTP_400_BAD_REQUEST)
