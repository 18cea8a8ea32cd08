"""Locust users for the planning service, for those who prefer locust's UI and ramp-up to ``planner loadtest``.

    pip install locust        # (the dev extra has it)
    PLANNER_LOCUST_DATA=data/full locust -f bench/locustfile.py --host http://127.0.0.1:8000
    locust -f bench/locustfile.py --host http://127.0.0.1:8000 --headless -u 4 -r 2 -t 60s   # no UI

Each user posts real test-set snapshots (the same bodies ``planner loadtest`` sends:
``service.loadtest.load_snapshots``) to ``POST /plan`` back to back, and fails a request whose answer has no
candidates or no selected plan. Without a dataset (``PLANNER_LOCUST_DATA`` unset) it sends
``examples/plan_request.json``. Environment: PLANNER_LOCUST_DATA (dataset root), PLANNER_LOCUST_TEST_SET
(default unbiased), PLANNER_LOCUST_LIMIT (distinct snapshots, default 50), PLANNER_LOCUST_WAIT_S (think
time per user, default 0). Plan quality (ADE/FDE, replayed collisions) is ``planner loadtest``'s job.
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path

from locust import FastHttpUser, between, task

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "plan_request.json"


def _bodies() -> list[bytes]:
    data = os.environ.get("PLANNER_LOCUST_DATA")
    if not data:
        return [EXAMPLE.read_bytes()]
    from service.loadtest import load_snapshots

    snaps = load_snapshots(data, os.environ.get("PLANNER_LOCUST_TEST_SET", "unbiased"),
                           int(os.environ.get("PLANNER_LOCUST_LIMIT", "50")))
    if not snaps:
        raise SystemExit(f"no snapshots in {data}")
    return [s.body for s in snaps]


BODIES = _bodies()
_NEXT = itertools.count()       # shared by the users of this process: the snapshots go round in order
_WAIT_S = float(os.environ.get("PLANNER_LOCUST_WAIT_S", "0"))


class PlannerUser(FastHttpUser):
    wait_time = between(_WAIT_S, _WAIT_S)

    @task
    def plan(self) -> None:
        body = BODIES[next(_NEXT) % len(BODIES)]
        with self.client.post("/plan", data=body, headers={"Content-Type": "application/json"}, name="/plan",
                              catch_response=True) as r:
            if r.status_code != 200:
                r.failure(f"HTTP {r.status_code}")
                return
            try:
                answer = r.json()
                ok = bool(answer["candidates"]) and answer["selected_index"] is not None
            except (ValueError, KeyError, TypeError):
                ok = False
            if ok:
                r.success()
            else:
                r.failure("no candidates or no selected plan")
