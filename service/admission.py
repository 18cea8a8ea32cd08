"""Back-pressure for ``POST /plan``: a bounded number of admitted plans, per-request deadlines, metrics.

* **Admission** (``AdmissionMiddleware``, pure ASGI, on the event loop): a ``/plan`` request is *admitted*
  from the moment the middleware sees it until its answer is sent; at most ``PLANNER_MAX_ADMITTED_PLANS``
  are admitted at once (computing + waiting for one of the ``PLANNER_MAX_CONCURRENT_PLANS`` compute
  slots). One more is answered at once, before its body is read, with **503** ``overloaded`` and a
  ``Retry-After`` header (whole seconds, at least 1: when it is likely to be admitted, after the plans
  queued now and the clients refused before it; ``Admission.retry_after_s``).
  It runs on the event loop, not in the thread pool the plans run in, so a refusal never waits behind a
  plan; it sits inside access control and the quota (an unauthenticated or over-quota request never takes
  a place) and outside the body limit.
* **Deadline** (``options.deadline_ms``, from admission): a plan still waiting for a compute slot when its
  deadline passes is dropped without being computed, and one whose computation ends after it is not
  answered with a late plan: both are **504** ``deadline_exceeded`` (the request could not be served in the
  time the client gave; gRPC's DEADLINE_EXCEEDED and Google's API guidelines map to 504 as well; it is not
  a 503, which says "overloaded, retry after", nor a 408, which is the client being slow to send).
* **Metrics**: ``planner_admission_{admitted,rejected,expired}_total``, the in-flight and computing gauges,
  the wait for a compute slot (``service.core.metrics``).

Each uvicorn worker (and each Ray Serve replica) has its own limit: the service's is workers x the setting.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from starlette.types import ASGIApp, Receive, Scope, Send

from service.api.errors import DeadlineExceededHTTP
from service.core.metrics import Metrics

PLAN_PATH = "/plan"
RETRY_AFTER_MAX_S = 60
EWMA_WEIGHT = 0.2               # of the latest plan in the running mean of the compute time


class Admission:
    """The admitted plans of one process: a counter under a lock (admit / release, non-blocking) and the
    compute slots (a semaphore the plan's thread waits on, at most until its deadline)."""

    def __init__(self, max_admitted: int, max_concurrent: int, metrics: Metrics,
                 clock: Callable[[], float] = time.monotonic):
        if max_admitted < max_concurrent:
            raise ValueError(f"max_admitted ({max_admitted}) must be >= max_concurrent ({max_concurrent})")
        self.max_admitted, self.max_concurrent = max_admitted, max_concurrent
        self.metrics, self.clock = metrics, clock
        self.slots = threading.BoundedSemaphore(max_concurrent)
        self._lock = threading.Lock()
        self.admitted = 0              # in the service: waiting for a slot or computing
        self.computing = 0
        self.mean_plan_s: float | None = None
        self._next_retry_s = -math.inf        # the retry time told to the last refused request (clock)

    # ---- on the event loop
    def try_admit(self) -> bool:
        with self._lock:
            if self.admitted >= self.max_admitted:
                ok = False
            else:
                self.admitted += 1
                ok = True
        if ok:
            self.metrics.admitted.inc()
            self.metrics.in_flight.inc()
        else:
            self.metrics.rejected.inc()
        return ok

    def release(self) -> None:
        with self._lock:
            self.admitted -= 1
        self.metrics.in_flight.dec()

    def retry_after_s(self) -> int:
        """Whole seconds until this refused request is likely to be admitted: a virtual queue of retries.
        The first refused client is told when the plans waiting now (and one more) are done, at the
        running mean compute time over the compute slots (1 s per plan before any plan); each refused
        after it is told one service time (mean / slots) later than the one before, so a burst refused
        together does not come back together. At least 1 s, at most ``RETRY_AFTER_MAX_S``."""
        now = self.clock()
        with self._lock:
            waiting = max(0, self.admitted - self.computing)
            per_slot_s = (self.mean_plan_s if self.mean_plan_s is not None else 1.0) / self.max_concurrent
            self._next_retry_s = min(now + RETRY_AFTER_MAX_S,
                                     max(now + (waiting + 1) * per_slot_s, self._next_retry_s + per_slot_s))
            wait_s = self._next_retry_s - now
        return int(min(RETRY_AFTER_MAX_S, max(1, math.ceil(wait_s))))

    def load(self) -> dict:
        with self._lock:
            return {"admitted": self.admitted, "computing": self.computing, "max_admitted": self.max_admitted,
                    "max_concurrent": self.max_concurrent}

    # ---- in the plan's thread
    def remaining_s(self, admitted_s: float, deadline_ms: float | None) -> float | None:
        return None if deadline_ms is None else admitted_s + deadline_ms / 1e3 - self.clock()

    @contextmanager
    def compute_slot(self, admitted_s: float, deadline_ms: float | None) -> Iterator[None]:
        """Hold a compute slot for the block; wait for it at most until the deadline, then raise
        ``DeadlineExceededHTTP`` (the plan is not computed). After the block, a plan that ended past its
        deadline raises it too (its answer would be late)."""
        t_wait = self.clock()
        remaining = self.remaining_s(admitted_s, deadline_ms)
        got = self.slots.acquire(timeout=max(0.0, remaining)) if remaining is not None else self.slots.acquire()
        self.metrics.admission_wait.observe(self.clock() - t_wait)
        if not got:
            self.metrics.expired.labels("queued").inc()
            raise DeadlineExceededHTTP(f"deadline of {deadline_ms:g} ms passed while the plan waited for a "
                                       f"compute slot ({self.load()['admitted']} plans admitted); not computed")
        with self._lock:
            self.computing += 1
        self.metrics.computing.inc()
        t0 = self.clock()
        try:
            yield
        finally:
            took = self.clock() - t0
            with self._lock:
                self.computing -= 1
                self.mean_plan_s = took if self.mean_plan_s is None else (
                    (1 - EWMA_WEIGHT) * self.mean_plan_s + EWMA_WEIGHT * took)
            self.metrics.computing.dec()
            self.slots.release()
        late = self.remaining_s(admitted_s, deadline_ms)
        if late is not None and late < 0:
            self.metrics.expired.labels("computing").inc()
            raise DeadlineExceededHTTP(f"deadline of {deadline_ms:g} ms passed while the plan was computed "
                                       f"({1e3 * (self.clock() - admitted_s):.0f} ms since admission); the late "
                                       f"plan is not returned")


class AdmissionMiddleware:
    """Admits ``POST /plan`` requests (``Admission.try_admit``) or answers 503 + ``Retry-After`` at once;
    the admission time goes into ``scope["state"]["admitted_s"]`` (the deadline's origin)."""

    def __init__(self, app: ASGIApp, admission: Admission):
        self.app = app
        self.admission = admission

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "POST" or scope["path"] != PLAN_PATH:
            await self.app(scope, receive, send)
            return
        adm = self.admission
        if not adm.try_admit():
            retry = adm.retry_after_s()
            body = json.dumps({"error": {
                "code": "overloaded",
                "message": f"overloaded: {adm.max_admitted} plans are admitted already (the limit, "
                           f"PLANNER_MAX_ADMITTED_PLANS); retry in {retry} s"}}).encode()
            await send({"type": "http.response.start", "status": 503,
                        "headers": [(b"content-type", b"application/json"),
                                    (b"content-length", str(len(body)).encode()),
                                    (b"retry-after", str(retry).encode())]})
            await send({"type": "http.response.body", "body": body})
            return
        scope.setdefault("state", {})["admitted_s"] = adm.clock()
        try:
            await self.app(scope, receive, send)
        finally:
            adm.release()
