"""Every error is JSON ``{"error": {"code", "message"[, "details"]}}``; a client's mistake is never a 500.

* malformed JSON 400 (``malformed_json``); a schema violation 422 (``validation_error``, with details:
  NaN/Infinity, mismatched array lengths, sizes over a limit, ...);
* ``core.errors``: unknown map 404, pose/goal off the map 422 (``off_map``), no route 422 (``no_route``,
  with the router's reason), any other ``PlannerError`` 422; an unknown ``options.model`` 404
  (``unknown_model``, the served names in the message and ``details``);
* HTTP errors keep their status (404 unknown path, 405, 413 body too large, 415, 503 not ready);
* back-pressure (``service.admission``): 503 ``overloaded`` with ``Retry-After`` beyond the admitted plans,
  504 ``deadline_exceeded`` when ``options.deadline_ms`` passes before the plan is answered;
* anything else is a bug: 500 ``internal_error`` (logged with its traceback, not shown to the client).
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from core.errors import NoRouteError, OffMapError, PlannerError, UnknownMapError

log = logging.getLogger("service")

HTTP_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
              405: "method_not_allowed", 406: "not_acceptable", 413: "body_too_large",
              415: "unsupported_media_type", 422: "validation_error", 429: "too_many_requests",
              503: "not_ready", 504: "deadline_exceeded"}


class ServiceNotReady(StarletteHTTPException):
    def __init__(self, message: str):
        super().__init__(503, message)


class DeadlineExceededHTTP(StarletteHTTPException):
    """``options.deadline_ms`` passed before the plan could be answered: 504 ``deadline_exceeded``."""

    code = "deadline_exceeded"

    def __init__(self, message: str):
        super().__init__(504, message)


class UnknownMapHTTP(StarletteHTTPException):
    def __init__(self, message: str):
        super().__init__(404, message)


class UnknownModelHTTP(StarletteHTTPException):
    """``options.model`` names no served model: 404 ``unknown_model``, the served names in the message and
    in ``details``."""

    code = "unknown_model"

    def __init__(self, name: str, served: list[str], default: str):
        super().__init__(404, f"unknown model {name!r}; this service serves: {', '.join(served)} "
                              f"(the default: {default}; GET /models lists them)")
        self.details = [{"loc": "options.model", "available": list(served), "default": default}]


def error_response(status: int, code: str, message: str, details: list | None = None,
                   headers: dict | None = None) -> JSONResponse:
    body: dict = {"code": code, "message": message}
    if details is not None:
        body["details"] = details
    return JSONResponse({"error": body}, status_code=status, headers=headers)


def _loc(loc) -> str:
    return ".".join(str(p) for p in loc if p != "body") or "body"


async def validation_handler(request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = exc.errors()
    if any(e.get("type") == "json_invalid" for e in errors):
        e = next(e for e in errors if e.get("type") == "json_invalid")
        return error_response(400, "malformed_json", f"the body is not valid JSON: {e.get('ctx', {}).get('error', '')}")
    # Inputs can hold NaN (not JSON) and be large: report where and what, not the value.
    details = [{"loc": _loc(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
               for e in errors[:20]]
    summary = "; ".join(f"{d['loc']}: {d['msg']}" for d in details[:3])
    more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
    return error_response(422, "validation_error", f"invalid request: {summary}{more}", details)


async def http_handler(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    code = getattr(exc, "code", None) or HTTP_CODES.get(exc.status_code, f"http_{exc.status_code}")
    message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    if exc.status_code == 404 and message == "Not Found":
        message = f"no such endpoint: {request.method} {request.url.path}"
    return error_response(exc.status_code, code, message, getattr(exc, "details", None),
                          headers=getattr(exc, "headers", None))


async def planner_handler(request: Request, exc: PlannerError) -> JSONResponse:
    if isinstance(exc, UnknownMapError):
        return error_response(404, exc.code, str(exc))
    if isinstance(exc, OffMapError | NoRouteError):
        return error_response(422, exc.code, str(exc))
    return error_response(422, getattr(exc, "code", "planner_error"), str(exc))


async def internal_handler(request: Request, exc: Exception) -> JSONResponse:
    log.exception("internal error on %s %s", request.method, request.url.path, exc_info=exc)
    return error_response(500, "internal_error", "internal error (logged on the server)")


def install(app: FastAPI) -> None:
    app.add_exception_handler(RequestValidationError, validation_handler)       # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, http_handler)             # type: ignore[arg-type]
    app.add_exception_handler(PlannerError, planner_handler)                    # type: ignore[arg-type]
    app.add_exception_handler(Exception, internal_handler)
