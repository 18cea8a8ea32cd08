"""Cross-request micro-batching of the policy's rollouts (Triton's dynamic batcher, for this model).

A plan's worker thread hands its rollout to the batcher (``Batcher.rollout``, blocking) instead of calling
the runtime. On the event loop, one collector task takes the oldest waiting rollout and waits until
``window_s`` after its arrival, or until ``max_batch`` are waiting, for more of the same model, samples and
horizon (``RolloutRequest.key``); that batch runs as one onnxruntime call
(``PolicyRuntime.rollout_batch``: the batched graph, B scenes x S samples) on the batcher's executor
thread, and every waiting thread gets its own scene's result: the same numbers as its rollout alone
(``tests/test_batching.py``). While a batch runs the next one gathers, so under load batches grow by
themselves and an idle service adds at most the window to one plan.

It sits between the routes and the runtime, inside ``service.admission``: a plan holds its compute slot
while it waits here, so batches hold at most ``PLANNER_MAX_CONCURRENT_PLANS`` rollouts (the setting to raise
with batching on), and a deadline counts the wait. Metrics: ``planner_batch_size`` (rollouts per call),
``planner_batch_queue_wait_seconds`` (arrival to the start of its batch), ``planner_batch_rollout_seconds``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from export.runtime import RolloutRequest, RolloutResult
from service.core.metrics import Metrics

log = logging.getLogger("service.batching")


class BatcherStopped(RuntimeError):
    """A rollout handed to a batcher that is not running (before start or after stop)."""


@dataclass
class _Waiting:
    runtime: Any
    request: RolloutRequest
    arrived_s: float
    future: concurrent.futures.Future = field(default_factory=concurrent.futures.Future)

    @property
    def key(self) -> tuple:
        return id(self.runtime), *self.request.key


class Batcher:
    """``window_s``: how long the oldest waiting rollout waits for others (0: batches only what is waiting
    already); ``max_batch``: rollouts per onnxruntime call."""

    def __init__(self, window_s: float, max_batch: int, metrics: Metrics | None = None):
        if window_s < 0 or max_batch < 1:
            raise ValueError(f"need window_s >= 0 and max_batch >= 1, got {window_s}, {max_batch}")
        self.window_s, self.max_batch, self.metrics = window_s, max_batch, metrics
        self._waiting: deque[_Waiting] = deque()
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task | None = None
        self._closing = False
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="batch")

    # ---- lifecycle (on the event loop)
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._task = asyncio.create_task(self._collect(), name="batcher")

    async def stop(self) -> None:
        """Run what is waiting, then stop; later rollouts raise ``BatcherStopped``."""
        if self._task is None:
            return
        self._closing = True
        assert self._wake is not None
        self._wake.set()
        await self._task
        self._task = None
        self._executor.shutdown(wait=True)

    # ---- from a plan's thread
    def rollout(self, runtime: Any, request: RolloutRequest) -> RolloutResult:
        """The rollout of ``request`` on ``runtime``, run in a batch; blocks until it is done."""
        return self._submit(runtime, request).result()

    async def submit(self, runtime: Any, request: RolloutRequest) -> RolloutResult:
        """The same from a coroutine on the batcher's loop."""
        return await asyncio.wrap_future(self._submit(runtime, request))

    def _submit(self, runtime: Any, request: RolloutRequest) -> concurrent.futures.Future:
        loop = self._loop
        if loop is None or self._closing:
            raise BatcherStopped("the rollout batcher is not running")
        item = _Waiting(runtime, request, time.monotonic())
        with self._lock:
            self._waiting.append(item)
        loop.call_soon_threadsafe(self._wake_up)
        return item.future

    def _wake_up(self) -> None:
        assert self._wake is not None
        self._wake.set()

    # ---- the collector (on the event loop)
    async def _collect(self) -> None:
        assert self._wake is not None and self._loop is not None
        while True:
            await self._wake.wait()
            self._wake.clear()
            with self._lock:
                if not self._waiting:
                    if self._closing:
                        return
                    continue
                oldest = self._waiting[0]
            while not self._closing and self._count(oldest.key) < self.max_batch:
                remaining = oldest.arrived_s + self.window_s - time.monotonic()
                if remaining <= 0:
                    break
                try:
                    await asyncio.wait_for(self._wake.wait(), remaining)
                except TimeoutError:
                    break
                self._wake.clear()
            batch = self._take(oldest.key)
            try:
                await self._loop.run_in_executor(self._executor, self._run, batch)
            except Exception as exc:             # never leave a plan's thread waiting, nor the collector dead
                log.exception("rollout batch of %d failed outside the runtime", len(batch))
                for w in batch:
                    if not w.future.done():
                        w.future.set_exception(exc)
            self._wake.set()                     # whatever arrived meanwhile is the next batch

    def _count(self, key: tuple) -> int:
        with self._lock:
            return sum(1 for w in self._waiting if w.key == key)

    def _take(self, key: tuple) -> list[_Waiting]:
        """Up to ``max_batch`` waiting rollouts of ``key``, oldest first; the others keep their places."""
        with self._lock:
            batch: list[_Waiting] = []
            rest: deque[_Waiting] = deque()
            for w in self._waiting:
                (batch if w.key == key and len(batch) < self.max_batch else rest).append(w)
            self._waiting = rest
        return batch

    # ---- the executor thread
    def _run(self, batch: list[_Waiting]) -> None:
        t0 = time.monotonic()
        if self.metrics is not None:
            self.metrics.batch_size.observe(len(batch))
            for w in batch:
                self.metrics.batch_queue_wait.observe(t0 - w.arrived_s)
        try:
            results = batch[0].runtime.rollout_batch([w.request for w in batch])
        except Exception as exc:                        # one bad request must not fail the others: alone
            if len(batch) == 1:
                batch[0].future.set_exception(exc)
                return
            log.warning("a batch of %d rollouts failed; running them one by one", len(batch), exc_info=True)
            for w in batch:
                self._run([w])
            return
        finally:
            if self.metrics is not None:
                self.metrics.batch_rollout.observe(time.monotonic() - t0)
        wait_ms = {id(w): 1e3 * (t0 - w.arrived_s) for w in batch}
        for w, r in zip(batch, results, strict=True):
            w.future.set_result(RolloutResult(r.poses, r.actions, r.log_probs,
                                              {**r.timing_ms, "batch_wait": wait_ms[id(w)]}))

