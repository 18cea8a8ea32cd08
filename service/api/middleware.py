"""Pure ASGI middleware: a streaming request-body limit with a content-type check, and request metrics.

The body limit never reads a body to measure it: a declared ``Content-Length`` over the limit is refused
before the app runs, and a chunked (or lying) body is counted message by message as the app receives it,
refused with 413 as soon as the count passes the limit. Both checks apply only to the operations that take
a JSON body (``json_routes``): any other method or path goes on to the router, which answers 405 (with
``Allow``) or 404 -- an undeclared ``PUT /model`` is a wrong method, not a wrong content type.
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.core.logging import request_id_var

BODY_METHODS = frozenset({"POST", "PUT", "PATCH"})


class BodyTooLarge(HTTPException):
    """An HTTPException, so FastAPI's body reader passes it on (it turns other errors into 400)."""

    def __init__(self, limit: int):
        self.limit = limit
        super().__init__(413, f"request body larger than the limit of {limit} bytes")


async def _send_error(send: Send, status: int, code: str, message: str) -> None:
    body = json.dumps({"error": {"code": code, "message": message}}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, max_body_bytes: int, json_routes: frozenset[tuple[str, str]]):
        self.app = app
        self.limit = max_body_bytes
        self.json_routes = json_routes          # (method, path) of the operations with a JSON body

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (scope["type"] != "http" or scope["method"] not in BODY_METHODS
                or (scope["method"], scope["path"]) not in self.json_routes):
            await self.app(scope, receive, send)
            return
        headers = {k.lower(): v for k, v in scope["headers"]}
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                n = int(declared)
            except ValueError:
                await _send_error(send, 400, "bad_request", "Content-Length is not a number")
                return
            if n > self.limit:
                await _send_error(send, 413, "body_too_large",
                                  f"request body of {n} bytes is over the limit of {self.limit} bytes")
                return
        ctype = headers.get(b"content-type", b"").split(b";")[0].strip().lower()
        if ctype != b"application/json":
            shown = ctype.decode("latin-1") or "none"
            await _send_error(send, 415, "unsupported_media_type",
                              f"the body must be application/json, got content type {shown}")
            return
        received = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.limit:
                    raise BodyTooLarge(self.limit)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLarge as exc:
            if started:
                raise
            await _send_error(send, 413, "body_too_large", str(exc.detail))


class MetricsMiddleware:
    """Counts requests and times them per endpoint (the route's path template, so ids in paths do not
    explode the label set; unknown paths are 'other')."""

    def __init__(self, app: ASGIApp, metrics, known_paths: frozenset[str] = frozenset()):
        self.app = app
        self.metrics = metrics
        self.known_paths = known_paths        # requests refused before routing (413, 415) keep their path

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500

        async def tracking_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        finally:
            route = scope.get("route")
            endpoint = getattr(route, "path", None) or (scope["path"] if scope["path"] in self.known_paths else "other")
            method = scope["method"]
            self.metrics.requests.labels(endpoint, method, str(status)).inc()
            self.metrics.latency.labels(endpoint, method).observe(time.perf_counter() - t0)


REQUEST_ID_HEADER = b"x-request-id"
_REQUEST_ID_OK = re.compile(rb"^[A-Za-z0-9._:\-]{1,128}$")
access_log = logging.getLogger("service.access")


class RequestContextMiddleware:
    """The outermost layer: a request id (the client's ``X-Request-ID`` if it is 1-128 characters of
    ``[A-Za-z0-9._:-]``, else a new one) in the context of everything the request runs, in the response's
    ``X-Request-ID`` header, and one access-log line per request: method, path, route, status, latency,
    client, API-key name and, for plans, the model, fallback and number of valid candidates (which the
    route puts in ``scope["state"]["access"]``)."""

    def __init__(self, app: ASGIApp, enabled: bool = True):
        self.app = app
        self.enabled = enabled

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = dict(scope["headers"]).get(REQUEST_ID_HEADER)
        rid = given.decode() if given and _REQUEST_ID_OK.match(given) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        token = request_id_var.set(rid)
        t0 = time.perf_counter()
        status = 500

        async def with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != REQUEST_ID_HEADER]
                message = {**message, "headers": [*headers, (REQUEST_ID_HEADER, rid.encode())]}
            await send(message)

        try:
            await self.app(scope, receive, with_id)
        finally:
            if self.enabled:
                state = scope.get("state", {})
                route = scope.get("route")
                client = scope.get("client")
                fields = {"method": scope["method"], "path": scope["path"],
                          "route": getattr(route, "path", None), "status": status,
                          "latency_ms": round(1e3 * (time.perf_counter() - t0), 3),
                          "client": client[0] if client else None, "key": state.get("api_key"),
                          **state.get("access", {})}
                access_log.info("%s %s %d", scope["method"], scope["path"], status, extra={"fields": fields})
            request_id_var.reset(token)
