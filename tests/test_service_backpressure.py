"""Back-pressure over real HTTP (``service.admission``): one uvicorn process (Town03) computing one plan at a
time with three admitted places; bursts of concurrent httpx clients above that, deadlines, /readyz and
/metrics under load, and SIGTERM with admitted plans in flight."""

from __future__ import annotations

import asyncio
import copy
import json
import signal
import time

import httpx
import pytest
from pydantic import ValidationError

from service.core.config import Settings
from tests.test_service import EXAMPLE, TEST_LIMITS, Server, error_of, running

pytestmark = pytest.mark.maps

MAX_ADMITTED = 3
ENV = {**TEST_LIMITS, "PLANNER_MAX_CONCURRENT_PLANS": "1", "PLANNER_MAX_ADMITTED_PLANS": str(MAX_ADMITTED),
       "PLANNER_ACCESS_LOG": "false"}


@pytest.fixture(scope="module")
def server():
    with running(ENV) as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=120.0) as c:
        yield c


def heavy_body(**options) -> dict:
    """The example scene, the policy's 64 samples over 9 s: a plan of a few hundred ms on 2 cores."""
    b = json.loads(EXAMPLE.read_text())
    b["options"].update(planner="learned", num_samples=64, horizon_s=9.0, return_candidates="selected", **options)
    return b


def metric(text: str, name: str, label: str = "") -> float:
    for line in text.splitlines():
        if line.startswith(name + label + " ") or (label == "" and line.startswith(name + " ")):
            return float(line.rsplit(" ", 1)[1])
    raise AssertionError(f"{name}{label} not in /metrics")


async def burst(url: str, n: int, body: dict, poll_path: str | None = "/readyz") -> tuple[list, list]:
    """``n`` concurrent POST /plan (one connection each) and, while they run, /readyz polled: returns
    [(status, seconds, headers, json)] per plan and [(status, seconds, json)] per poll."""
    limits = httpx.Limits(max_connections=n + 2, max_keepalive_connections=n + 2)
    async with httpx.AsyncClient(base_url=url, timeout=120.0, limits=limits) as c:
        # open every connection first, so the burst's requests arrive together
        await asyncio.gather(*(c.get("/healthz") for _ in range(n)))

        async def one() -> tuple:
            t0 = time.perf_counter()
            r = await c.post("/plan", json=body)
            return r.status_code, time.perf_counter() - t0, r.headers, r.json()

        polls: list = []
        done = asyncio.Event()

        async def poll() -> None:
            while not done.is_set():
                t0 = time.perf_counter()
                r = await c.get(poll_path or "/readyz")
                polls.append((r.status_code, time.perf_counter() - t0, r.json()))
                await asyncio.sleep(0.02)

        poller = asyncio.create_task(poll()) if poll_path else None
        plans = await asyncio.gather(*(one() for _ in range(n)))
        done.set()
        if poller is not None:
            await poller
    return list(plans), polls


def test_a_burst_over_the_limit_gets_503_with_retry_after_at_once_and_the_admitted_succeed(server, client):
    before = client.get("/metrics").text
    plans, polls = asyncio.run(burst(server.url, 16, heavy_body()))
    statuses = [p[0] for p in plans]
    assert set(statuses) <= {200, 503}, statuses                    # never a 500, never a client timeout
    ok = [p for p in plans if p[0] == 200]
    refused = [p for p in plans if p[0] == 503]
    assert len(ok) >= MAX_ADMITTED and refused, statuses
    for _, _, headers, body in refused:
        assert body["error"]["code"] == "overloaded" and "PLANNER_MAX_ADMITTED_PLANS" in body["error"]["message"]
        assert int(headers["retry-after"]) >= 1
    for _, _, _, body in ok:
        assert body["planner"] == "learned" and len(body["candidates"]) == 1
    # a refusal does not wait for a plan: every 503 came back before the first admitted plan finished
    assert max(p[1] for p in refused) < min(p[1] for p in ok), ([p[1] for p in refused], [p[1] for p in ok])
    # /readyz answered all along, ready, and never saw more admitted than the limit
    assert polls and all(s == 200 and j["status"] == "ready" for s, _, j in polls), polls[:3]
    loads = [j["load"] for _, _, j in polls]
    assert all(0 <= x["admitted"] <= MAX_ADMITTED and x["computing"] <= 1 for x in loads), loads
    assert any(x["admitted"] == MAX_ADMITTED for x in loads), loads
    after = client.get("/metrics").text
    assert metric(after, "planner_admission_rejected_total") - metric(before, "planner_admission_rejected_total") \
        == len(refused)
    assert metric(after, "planner_admission_admitted_total") - metric(before, "planner_admission_admitted_total") \
        == len(ok)
    assert metric(after, "planner_admission_in_flight") == 0


def test_the_retry_after_is_honest_retrying_then_gets_a_plan(server, client):
    plans, _ = asyncio.run(burst(server.url, 8, heavy_body(), poll_path=None))
    wait_s = max(int(p[2]["retry-after"]) for p in plans if p[0] == 503)
    time.sleep(wait_s)
    assert client.post("/plan", json=heavy_body()).status_code == 200


def test_a_deadline_that_passes_while_queued_is_504_and_never_computed(server, client):
    before = client.get("/metrics").text

    async def run() -> tuple[httpx.Response, httpx.Response]:
        async with httpx.AsyncClient(base_url=server.url, timeout=120.0) as c:
            long_plan = asyncio.create_task(c.post("/plan", json=heavy_body()))
            await asyncio.sleep(0.05)                                        # it holds the one compute slot
            hurried = await c.post("/plan", json=heavy_body(deadline_ms=20))
            return await long_plan, hurried

    long_r, hurried = asyncio.run(run())
    assert long_r.status_code == 200
    err = error_of(hurried, 504, "deadline_exceeded")
    assert "20 ms" in err["message"]
    after = client.get("/metrics").text
    queued = 'planner_admission_expired_total{stage="queued"}'
    computing = 'planner_admission_expired_total{stage="computing"}'
    assert metric(after, queued) + metric(after, computing) == metric(before, queued) + metric(before, computing) + 1


def test_a_tiny_deadline_is_504_a_generous_one_is_a_plan(client):
    err = error_of(client.post("/plan", json=heavy_body(deadline_ms=1)), 504, "deadline_exceeded")
    assert "1 ms" in err["message"]
    r = client.post("/plan", json=heavy_body(deadline_ms=60_000))
    assert r.status_code == 200, r.text


@pytest.mark.parametrize("bad", [0, -5, 60_001, 1.5, "100", True])
def test_a_bad_deadline_is_422(client, bad):
    error_of(client.post("/plan", json=heavy_body(deadline_ms=bad)), 422, "validation_error")


def test_the_contract_documents_503_retry_after_504_and_the_deadline(client):
    spec = client.get("/openapi.json").json()
    answers = spec["paths"]["/plan"]["post"]["responses"]
    assert "Retry-After" in answers["503"]["headers"] and "504" in answers
    deadline = spec["components"]["schemas"]["PlanOptions"]["properties"]["deadline_ms"]
    assert deadline["anyOf"][0]["minimum"] == 1 and deadline["anyOf"][0]["maximum"] == 60_000


def test_admitted_below_concurrent_is_refused_naming_both():
    with pytest.raises(ValidationError, match=r"PLANNER_MAX_ADMITTED_PLANS.*PLANNER_MAX_CONCURRENT_PLANS"):
        Settings(max_admitted_plans=2, max_concurrent_plans=4)


def test_sigterm_with_admitted_plans_in_flight_answers_every_one():
    srv = Server(ENV)
    try:
        srv.wait_ready()

        async def run() -> list[httpx.Response]:
            async with httpx.AsyncClient(base_url=srv.url, timeout=120.0) as c:
                tasks = [asyncio.create_task(c.post("/plan", json=copy.deepcopy(heavy_body())))
                         for _ in range(MAX_ADMITTED)]
                for _ in range(200):                       # every plan admitted (one computing, two queued)
                    if (await c.get("/readyz")).json()["load"]["admitted"] == MAX_ADMITTED:
                        break
                    await asyncio.sleep(0.01)
                else:
                    pytest.fail("the plans were never all admitted")
                srv.proc.send_signal(signal.SIGTERM)
                return list(await asyncio.gather(*tasks))

        answers = asyncio.run(run())
        assert [r.status_code for r in answers] == [200] * MAX_ADMITTED, [r.text[:200] for r in answers]
        # uvicorn shuts down gracefully (the answers above), then re-raises the signal: killed by SIGTERM
        assert srv.wait_exit(60) in (0, -signal.SIGTERM)
        assert "Traceback" not in srv.output(), srv.output()[-3000:]
    finally:
        srv.stop()
