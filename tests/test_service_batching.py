"""Cross-request micro-batching over real HTTP (``service.batching``, ``PLANNER_BATCHING``): one uvicorn
process (Town03, models/default) with batching on; concurrent /plan requests answered from one batched
rollout give the candidates each request gets alone."""

from __future__ import annotations

import asyncio
import json

import httpx
import numpy as np
import pytest

from tests.test_service import EXAMPLE, TEST_LIMITS, running

pytestmark = pytest.mark.maps

CLIENTS = 4
# a long window and a batch that closes when full: the concurrent requests meet in one batch even on a
# loaded machine, where their routing and packing may be spread over a second
ENV = {**TEST_LIMITS, "PLANNER_BATCHING": "true", "PLANNER_BATCH_WINDOW_MS": "1000",
       "PLANNER_MAX_BATCH": str(CLIENTS), "PLANNER_MAX_CONCURRENT_PLANS": str(CLIENTS), "PLANNER_ACCESS_LOG": "false"}


@pytest.fixture(scope="module")
def server():
    with running(ENV) as srv:
        yield srv


def bodies() -> list[dict]:
    """The example scene with ``CLIENTS`` seeds, the policy's samples only, every candidate returned."""
    out = []
    for seed in range(CLIENTS):
        b = json.loads(EXAMPLE.read_text())
        b["options"].update(planner="learned", num_samples=16, horizon_s=4.0, seed=seed, return_candidates="all")
        out.append(b)
    return out


def by_sample(resp: dict) -> dict[int, np.ndarray]:
    """sample index -> (T + 1, 3) [x, y, heading] of the learned candidates."""
    return {c["sample_index"]: np.array([c["trajectory"][k] for k in ("x", "y", "heading")]).T
            for c in resp["candidates"] if c["source"] == "learned"}


def metric(text: str, name: str) -> float:
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.rsplit(" ", 1)[1])
    raise AssertionError(f"{name} not in /metrics")


def test_concurrent_plans_share_a_batch_and_equal_their_plans_alone(server):
    with httpx.Client(base_url=server.url, timeout=300.0) as c:
        manifest = c.get("/model").json()
        alone = []
        for b in bodies():                 # one at a time: each rollout a batch of one (the one-scene graph)
            r = c.post("/plan", json=b)
            assert r.status_code == 200, r.text
            alone.append(r.json())
        before = c.get("/metrics").text

    async def together() -> list[httpx.Response]:
        limits = httpx.Limits(max_connections=CLIENTS + 1, max_keepalive_connections=CLIENTS + 1)
        async with httpx.AsyncClient(base_url=server.url, timeout=300.0, limits=limits) as ac:
            await asyncio.gather(*(ac.get("/healthz") for _ in range(CLIENTS)))
            return await asyncio.gather(*(ac.post("/plan", json=b) for b in bodies()))

    answers = asyncio.run(together())
    with httpx.Client(base_url=server.url, timeout=60.0) as c:
        after = c.get("/metrics").text
    batches = metric(after, "planner_batch_size_count") - metric(before, "planner_batch_size_count")
    rollouts = metric(after, "planner_batch_size_sum") - metric(before, "planner_batch_size_sum")
    assert rollouts == CLIENTS and batches < CLIENTS, (batches, rollouts)      # some rollouts shared a call
    assert "batched" in manifest["files"]                                      # the model has the batched graph
    for ref, r in zip(alone, answers, strict=True):
        assert r.status_code == 200, r.text
        got, want = by_sample(r.json()), by_sample(ref)
        assert sorted(got) == sorted(want) == list(range(16))
        for i in want:                     # answers are rounded to 1 mm / 0.1 mrad: equal up to that rounding
            np.testing.assert_allclose(got[i], want[i], atol=1.01e-3, rtol=0)
    first, second = (by_sample(a.json())[0] for a in answers[:2])
    assert np.abs(first - second).max() > 0.01                                 # seeds differ: samples do
