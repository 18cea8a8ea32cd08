"""Access control, off by default: API keys (``PLANNER_API_KEYS``) and a per-key token-bucket quota
(``PLANNER_QUOTA_RPS`` / ``PLANNER_QUOTA_BURST``, or a key's own ``:RPS:BURST``).

* Keys are stored hashed: the setting holds each key's sha256 (``planner api-key`` makes a key and its
  entry), a presented key is hashed and compared in constant time against every entry. A key comes in
  ``X-API-Key: KEY`` or ``Authorization: Bearer KEY``.
* No key: 401 (``WWW-Authenticate: Bearer``); a key that matches no entry: 403. ``/healthz`` and ``/readyz``
  (orchestrators' probes) and the contract itself (``/openapi.json``, ``/docs``, ``/redoc``) stay open.
* Quota: a token bucket per key name (per client address when there are no keys) holding ``burst``
  tokens, refilled at ``rps`` per second; a request takes one or is answered 429 with ``Retry-After``
  (whole seconds until a token is back). Buckets live in the process: with several workers each has its
  own, so the effective quota is workers x the setting.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import time
from dataclasses import dataclass

from starlette.types import ASGIApp, Receive, Scope, Send

from service.core.config import ApiKey

OPEN_PATHS = frozenset({"/healthz", "/readyz", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"})
MAX_BUCKETS = 100_000          # per-address buckets without keys: forget the idle ones beyond this


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


@dataclass
class TokenBucket:
    rate_per_s: float
    capacity: int
    tokens: float
    updated: float

    def take(self, now: float) -> float:
        """0 if a token was taken, else the seconds until one is back."""
        self.tokens = min(self.capacity, self.tokens + (now - self.updated) * self.rate_per_s)
        self.updated = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return 0.0
        return (1.0 - self.tokens) / self.rate_per_s


class AccessControlMiddleware:
    def __init__(self, app: ASGIApp, keys: tuple[ApiKey, ...] = (), quota_rps: float | None = None,
                 quota_burst: int = 10, clock=time.monotonic):
        self.app = app
        self.keys = keys
        self.quota_rps, self.quota_burst = quota_rps, quota_burst
        self.clock = clock
        self.buckets: dict[str, TokenBucket] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in OPEN_PATHS or scope["method"] == "OPTIONS":
            await self.app(scope, receive, send)
            return
        who = None
        key: ApiKey | None = None
        if self.keys:
            presented = _presented_key(scope)
            if presented is None:
                await _deny(send, 401, "unauthorized", "an API key is required: send X-API-Key: KEY or "
                            "Authorization: Bearer KEY", {b"www-authenticate": b"Bearer"})
                return
            key = self._match(presented)
            if key is None:
                await _deny(send, 403, "forbidden", "this API key is not allowed")
                return
            who = key.name
            scope.setdefault("state", {})["api_key"] = key.name
        rps = key.quota_rps if key is not None and key.quota_rps is not None else self.quota_rps
        if rps is not None:
            burst = key.quota_burst if key is not None and key.quota_burst is not None else self.quota_burst
            client = scope.get("client")
            wait_s = self._take(who or f"addr:{client[0] if client else '?'}", rps, int(burst or 1))
            if wait_s > 0:
                retry = max(1, math.ceil(wait_s))
                await _deny(send, 429, "too_many_requests",
                            f"over the quota of {rps:g} requests/s (burst {burst}); retry in {retry} s",
                            {b"retry-after": str(retry).encode()})
                return
        await self.app(scope, receive, send)

    def _match(self, presented: str) -> ApiKey | None:
        digest = hash_key(presented)
        found = None
        for k in self.keys:                     # every entry, so the time does not tell which one matched
            if hmac.compare_digest(digest, k.sha256):
                found = k
        return found

    def _take(self, who: str, rps: float, burst: int) -> float:
        now = self.clock()
        bucket = self.buckets.get(who)
        if bucket is None:
            if len(self.buckets) >= MAX_BUCKETS:
                self.buckets = {k: b for k, b in self.buckets.items() if now - b.updated < 3600}
            bucket = self.buckets[who] = TokenBucket(rps, burst, float(burst), now)
        return bucket.take(now)


def _presented_key(scope: Scope) -> str | None:
    headers = dict(scope["headers"])
    raw = headers.get(b"x-api-key")
    if raw is None:
        auth = headers.get(b"authorization", b"")
        scheme, _, token = auth.partition(b" ")
        raw = token.strip() if scheme.lower() == b"bearer" else None
    if not raw:
        return None
    return raw.decode("latin-1")


async def _deny(send: Send, status: int, code: str, message: str, headers: dict[bytes, bytes] | None = None) -> None:
    body = json.dumps({"error": {"code": code, "message": message}}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            *(headers or {}).items()]})
    await send({"type": "http.response.body", "body": body})
