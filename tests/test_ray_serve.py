"""``planner serve --ray --replicas 2`` on a local one-node Ray: the same app behind Ray Serve's proxy, two
replicas (each its own maps, model and admission) answering POST /plan over real HTTP."""

from __future__ import annotations

import asyncio
import json
import signal

import httpx
import pytest

from tests.test_service import EXAMPLE, TEST_LIMITS, Server

pytestmark = [pytest.mark.maps, pytest.mark.slow, pytest.mark.timeout(900)]


def test_two_ray_serve_replicas_answer_plan():
    env = {**TEST_LIMITS, "PLANNER_LOG_FORMAT": "text", "RAY_USAGE_STATS_ENABLED": "0"}
    srv = Server(env, maps=None, argv=["cli.main", "serve", "--ray", "--replicas", "2", "--replica-cpus", "0.5",
                                       "--host", "127.0.0.1", "--port", "{port}", "--maps", "carla_Town03"])
    try:
        srv.wait_ready(600)
        ready = httpx.get(srv.url + "/readyz", timeout=30).json()
        assert ready["maps"] == ["carla_Town03"] and ready["load"]["max_admitted"] == 16
        body = json.loads(EXAMPLE.read_text())
        body["options"].update(num_samples=8, horizon_s=2.0, return_candidates="selected")

        async def burst() -> list[httpx.Response]:
            async with httpx.AsyncClient(base_url=srv.url, timeout=120) as c:
                return list(await asyncio.gather(*(c.post("/plan", json=body) for _ in range(12))))

        seen: set[str] = set()
        for _ in range(5):                                  # Ray's router picks replicas; both serve a burst
            answers = asyncio.run(burst())
            assert [r.status_code for r in answers] == [200] * len(answers), [r.text[:300] for r in answers]
            assert all(r.json()["model"]["id"] == "default" and len(r.json()["candidates"]) == 1 for r in answers)
            seen |= {r.headers["x-planner-replica"] for r in answers}
            if len(seen) == 2:
                break
        assert len(seen) == 2, seen
        # the service's own errors pass through the proxy unchanged
        bad = httpx.post(srv.url + "/plan", json={**body, "map_id": "carla_Town99"}, timeout=60)
        assert bad.status_code == 404 and bad.json()["error"]["code"] == "not_found"
        srv.proc.send_signal(signal.SIGTERM)
        assert srv.wait_exit(120) == 0
    finally:
        srv.stop()
