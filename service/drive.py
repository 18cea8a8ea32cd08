"""Closed-loop driving through the service (``planner eval --policy service --url URL``).

The AV of a test segment is driven by ``POST /plan``: at each replanning instant (every ``replan_steps``
steps, 3 = 5 Hz) the client sends what a car would have then (``service.snapshot.plan_request_from_segment``
of the rollout so far): the AV's own *simulated* history, the other agents' current states and histories
(on their log: they do not react), the lights' states now and the goal route's lanes (``goal="route"``; or
only its end, ``point`` / ``lane``, where the service then picks its own route to it). It
follows the selected plan's states until the next request; the simulator (``core.metrics``) then scores the
whole 9 s with the same metrics as every other policy. The service sees no agent's future: it extrapolates
them as ``options.agent_forecast`` says (constant velocity by default), as it would for a real car.

When a request is refused (e.g. 422: the AV has been driven off the map) the AV keeps following what is
left of its last plan, and stands still once that runs out; the refusals are counted.

Who answers is a callable ``body -> (status, answer)``: ``http_planner(url)`` over real HTTP, or
``in_process_planner(...)`` (the same pipeline called directly; the reference the HTTP drive is tested
against). numpy, httpx and core only: nothing here imports torch.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from core.scene import CURRENT_STEP, DT_S, RouteRef, Segment
from service.snapshot import plan_request_from_segment

REPLAN_STEPS_PER_S = 15
# 4 s of the AV's own history: a stop sign's standing second and the launch past its line (up to 3 m)
EGO_HISTORY_STEPS = 60
PlanFn = Callable[[dict], tuple[int, dict]]
SERVED_STATS = ("fallback_rate", "plans_per_s", "refused_rate", "rule_selected_rate", "learned_selected_rate")


def replan_steps(replan_hz: float) -> int:
    """Steps between requests at ``replan_hz`` (15 Hz simulation): 5 Hz -> 3."""
    if not 0 < replan_hz <= REPLAN_STEPS_PER_S:
        raise ValueError(f"replan_hz must be in (0, {REPLAN_STEPS_PER_S}], got {replan_hz}")
    return max(1, round(REPLAN_STEPS_PER_S / replan_hz))


def http_planner(url: str, timeout_s: float = 120.0, headers: dict[str, str] | None = None) -> tuple[PlanFn, Any]:
    """``POST {url}/plan`` with one keep-alive client; returns the plan function and the client (close it)."""
    import httpx

    client = httpx.Client(base_url=url.rstrip("/"), timeout=timeout_s, headers=headers)

    def plan(body: dict) -> tuple[int, dict]:
        r = client.post("/plan", json=body)
        try:
            return r.status_code, r.json()
        except ValueError:
            return r.status_code, {"error": {"code": "not_json", "message": r.text[:200]}}

    return plan, client


def in_process_planner(bundles: dict, runtime: Any) -> PlanFn:
    """The service's pipeline called directly (``bundles``: map id -> ``MapBundle``), errors as the HTTP
    layer would answer them (422 with the error body)."""
    from pydantic import ValidationError

    from core.errors import PlannerError
    from service.api.schemas import PlanRequest
    from service.planning.pipeline import plan as run_plan

    def plan(body: dict) -> tuple[int, dict]:
        try:
            req = PlanRequest.model_validate(body)
            return 200, run_plan(req, bundles[req.map_id], runtime)
        except (PlannerError, ValidationError) as exc:
            return 422, {"error": {"code": type(exc).__name__, "message": str(exc)}}

    return plan


@dataclasses.dataclass
class DriveLog:
    """What one served drive did: requests sent, answers per status, fallbacks, selected sources."""

    plans: int = 0
    refused: dict[str, int] = dataclasses.field(default_factory=dict)
    fallbacks: int = 0
    selected_sources: dict[str, int] = dataclasses.field(default_factory=dict)
    simulated_s: float = 0.0

    def stats(self) -> dict[str, float]:
        ok = self.plans - sum(self.refused.values())
        return {"fallback_rate": self.fallbacks / ok if ok else math.nan,
                "plans_per_s": self.plans / self.simulated_s if self.simulated_s else math.nan,
                "refused_rate": sum(self.refused.values()) / self.plans if self.plans else math.nan,
                "rule_selected_rate": self.selected_sources.get("rule", 0) / ok if ok else math.nan,
                "learned_selected_rate": self.selected_sources.get("learned", 0) / ok if ok else math.nan}


def drive_served(segment: Segment, route: RouteRef, plan_fn: PlanFn, planner: str | None = None,
                 replan: int = 3, num_samples: int = 32, horizon_s: float = 6.0, seed: int = 0,
                 history_steps: int = 11, goal: str = "route", agent_forecast: str | None = None,
                 ego_history_steps: int = EGO_HISTORY_STEPS) -> tuple[Segment, DriveLog]:
    """The segment with the AV's future replaced by a drive through ``plan_fn``; ``planner`` None: the
    service's default; request k's sampling seed is ``seed + k``. ``goal``: what the client sends of the
    goal route (``service.snapshot.plan_request_from_segment``): ``route``, its lanes (the route it is judged
    by), or ``point`` / ``lane``, its end (the service then chooses its own route to it). ``agent_forecast``:
    the requests' ``options.agent_forecast`` (None: the service's default). The AV's own history goes back
    ``ego_history_steps`` (the others' ``history_steps``): what the service needs to know it has stopped at a
    sign and may go (``core.planning.sign_memory``)."""
    conditioned = dataclasses.replace(segment, logged_route=route)     # the goal route, as the request sends it
    tr = segment.agents
    e, n_steps = segment.ego_index, tr.num_steps
    x, y, h, v = (np.array(getattr(tr, f), dtype=np.float64) for f in ("x", "y", "heading", "speed"))
    log = DriveLog(simulated_s=(n_steps - 1 - CURRENT_STEP) * DT_S)
    plan_states = np.zeros((0, 4))            # the states still to follow, one per step after "now"
    t = CURRENT_STEP
    while t < n_steps - 1:
        now = dataclasses.replace(conditioned, agents=dataclasses.replace(tr, x=x, y=y, heading=h, speed=v))
        body = plan_request_from_segment(now, step=t, history_steps=history_steps,
                                         ego_history_steps=ego_history_steps, num_samples=num_samples,
                                         horizon_s=horizon_s, seed=seed + log.plans, return_candidates="selected",
                                         goal=goal)
        if planner is not None:
            body["options"]["planner"] = planner
        if agent_forecast is not None:
            body["options"]["agent_forecast"] = agent_forecast
        status, answer = plan_fn(body)
        log.plans += 1
        if status == 200:
            cand = answer["candidates"][answer["selected_index"]]
            tj = cand["trajectory"]
            plan_states = np.stack([tj["x"], tj["y"], tj["heading"], tj["speed_mps"]], axis=-1)[1:]
            log.fallbacks += bool(answer["fallback"])
            src = cand.get("source", "fallback" if cand["fallback"] else "learned")
            log.selected_sources[src] = log.selected_sources.get(src, 0) + 1
        else:
            code = str(answer.get("error", {}).get("code", status)) if isinstance(answer, dict) else str(status)
            log.refused[code] = log.refused.get(code, 0) + 1
        k = min(replan, n_steps - 1 - t)
        for j in range(k):
            if len(plan_states):
                x[e, t + 1 + j], y[e, t + 1 + j], h[e, t + 1 + j], v[e, t + 1 + j] = plan_states[0]
                plan_states = plan_states[1:]
            else:                              # nothing left to follow: stand where it is
                x[e, t + 1 + j], y[e, t + 1 + j], h[e, t + 1 + j], v[e, t + 1 + j] = (
                    x[e, t + j], y[e, t + j], h[e, t + j], 0.0)
        t += k
    agents = dataclasses.replace(tr, x=x, y=y, heading=h, speed=v)
    return dataclasses.replace(segment, agents=agents), log


class ServedPolicy:
    """``drive_served`` as a ``core.evaluation`` policy; keeps each segment's ``DriveLog`` (in order) and
    seeds each segment's requests by its order (segment i: seeds 1000 i, 1000 i + 1, ...)."""

    def __init__(self, plan_fn: PlanFn, planner: str | None = None, replan_hz: float = 5.0, num_samples: int = 32,
                 horizon_s: float = 6.0, seed: int = 0, progress_every: int = 0, goal: str = "route",
                 agent_forecast: str | None = None):
        self.plan_fn, self.planner, self.progress_every, self.goal = plan_fn, planner, progress_every, goal
        self.agent_forecast = agent_forecast
        self.replan = replan_steps(replan_hz)
        self.num_samples, self.horizon_s, self.seed = num_samples, horizon_s, seed
        self.logs: list[tuple[str, DriveLog]] = []

    def __call__(self, segment: Segment, route: RouteRef) -> Segment:
        out, log = drive_served(segment, route, self.plan_fn, self.planner, self.replan, self.num_samples,
                                self.horizon_s, self.seed + 1000 * len(self.logs), goal=self.goal,
                                agent_forecast=self.agent_forecast)
        self.logs.append((segment.segment_id, log))
        if self.progress_every and len(self.logs) % self.progress_every == 0:
            print(f"served {self.planner or 'default'}: {len(self.logs)} segments", file=sys.stderr, flush=True)
        return out

    def summary(self) -> dict:
        """Per statistic: mean (%, plans/s unscaled) and 95 % half-width over the segments; totals."""
        out: dict[str, Any] = {}
        for name in SERVED_STATS:
            vals = np.array([lg.stats()[name] for _, lg in self.logs], dtype=np.float64)
            vals = vals[np.isfinite(vals)]
            scale = 1.0 if name == "plans_per_s" else 100.0
            n = len(vals)
            out[name] = {"mean": float(vals.mean()) * scale if n else None,
                         "ci95": 1.96 * float(vals.std(ddof=1)) / math.sqrt(n) * scale if n >= 2 else None, "n": n}
        refused: dict[str, int] = {}
        for _, lg in self.logs:
            for k, c in lg.refused.items():
                refused[k] = refused.get(k, 0) + c
        out["plans"] = sum(lg.plans for _, lg in self.logs)
        out["refused_by_code"] = refused
        return out


# ---------------------------------------------------------------------------------------------- report
TABLE_COLUMNS = (("success", "success %"), ("collision", "collision %"),
                 ("at_fault_collision", "AV-at-fault collision %"), ("offroad", "off-road %"), ("stall", "stall %"),
                 ("route_failure", "route failure %"), ("progress_ratio", "progress ratio %"))
SERVED_COLUMNS = (("fallback_rate", "fallback %"), ("plans_per_s", "plans / s"))


def _cell(m: dict | None, digits: int = 2) -> str:
    if not m or m.get("mean") is None:
        return "-"
    ci = m.get("ci95")
    return f"{m['mean']:.{digits}f}" + (f" ± {ci:.{digits}f}" if ci is not None else "")


def served_table(rows: list[tuple[str, dict]], title: str, command: str, notes: str = "") -> tuple[dict, str]:
    """One table of evaluation reports (``core.evaluation.evaluate``, served ones with their ``served``
    summary) of the same segments: the paper's metrics, AV-at-fault collisions, stall, fallback rate and
    plans per simulated second. ``rows``: (label, report). Refuses reports of different segment draws."""
    ref = rows[0][1]
    for label, r in rows[1:]:
        for k in ("test_set", "route", "n_segments", "cases_sha256"):
            if r.get(k) != ref.get(k):
                raise ValueError(f"row {label!r} differs in {k}: {r.get(k)!r} != {ref.get(k)!r}")
    cols = TABLE_COLUMNS + SERVED_COLUMNS
    lines = [f"# {title}", "", f"Command: `{command}`", "",
             f"Test set `{ref['test_set']}`, {ref['route']} route, {ref['n_segments']} segments of dataset "
             f"`{ref['dataset']['dataset_id']}` (segment draw `{ref['cases_sha256'][:12]}`, the same for every row; "
             f"segments per map {ref['segments_per_map']}); other agents on log playback; expert = "
             f"{ref['expert']}; mean ± 95 % CI.", "",
             "| method | " + " | ".join(c for _, c in cols) + " | seconds |", "|---" + "|---:" * (len(cols) + 1) + "|"]
    for label, r in rows:
        served = r.get("served") or {}
        cells = ([_cell(r["metrics"].get(k)) for k, _ in TABLE_COLUMNS]
                 + [_cell(served.get(k)) for k, _ in SERVED_COLUMNS])
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {r['seconds']:.0f} |")
    if notes:
        lines += ["", notes]
    lines += ["", "Rows and what made them:", ""]
    for label, r in rows:
        s = r.get("served")
        extra = (f": `POST /plan` at {s['url']}, planner {s['planner']}, {s['num_samples']} samples x "
                 f"{s['horizon_s']:g} s, replanning at {s['replan_hz']:g} Hz, model {s['model'].get('name')} "
                 f"{s['model'].get('version')}; "
                 f"{s['plans']} plans, refused {s['refused_by_code'] or 'none'}") if s else ""
        run = r.get("policy_run")
        lines.append(f"- {label} (`{r['policy']}`){extra}" + (f"; run {run['dir']} step {run['step']}" if run else ""))
    table = {"title": title, "command": command, "rows": [{"label": label, **r} for label, r in rows]}
    return table, "\n".join(lines) + "\n"
