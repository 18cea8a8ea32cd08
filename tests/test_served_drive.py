"""Hybrid /plan and closed-loop driving through the service (``service.drive``, ``planner eval --policy
service``): a real uvicorn process (Town03, models/default), real HTTP, a tiny Town03 dataset generated
here. The HTTP-driven drive is held equal to the same pipeline called in process; the new closed-loop
metrics (stall, AV-at-fault collision) are checked on hand-made scenes."""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from core.scene import DT_S

from .test_service import EXAMPLE, TEST_LIMITS, _wall_in_front, running

ROOT = Path(__file__).resolve().parents[1]
MAP_ID = "carla_Town03"

pytestmark = pytest.mark.maps


@pytest.fixture(scope="module")
def server():
    with running(TEST_LIMITS, maps=MAP_ID) as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=120.0) as c:
        yield c


@pytest.fixture
def body() -> dict:
    b = json.loads(EXAMPLE.read_text())
    b["options"].update({"num_samples": 8, "horizon_s": 4.0})
    return b


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Three short Town03 episodes (about 10 s): a few test-split segments."""
    from core.data.episodes import EpisodeConfig
    from core.data.generate import GenConfig, generate

    out = tmp_path_factory.mktemp("town03_drive")
    cfg = GenConfig("tiny_town03", {MAP_ID: 3}, EpisodeConfig(num_steps=160, egos_per_window=3, window_stride=9),
                    density=(12, 16))
    generate(cfg, out, workers=1)
    return out


def _plan(client, body: dict, planner: str) -> dict:
    b = copy.deepcopy(body)
    b["options"]["planner"] = planner
    r = client.post("/plan", json=b)
    assert r.status_code == 200, r.text
    return r.json()


# ---------------------------------------------------------------------------------------------- hybrid /plan
def test_hybrid_candidates_carry_their_source_and_are_ranked_together(client, body):
    out = _plan(client, body, "hybrid")
    cands = out["candidates"]
    assert out["planner"] == "hybrid" and out["fallback"] is False
    by = {s: [c for c in cands if c["source"] == s] for s in ("learned", "rule", "fallback")}
    assert len(by["learned"]) == out["num_samples"] == 8
    assert len(by["rule"]) == out["num_proposals"] == 15          # 5 speeds x 3 offsets
    assert not by["fallback"]
    for s in ("learned", "rule"):          # indices within each source, each once
        assert sorted(c["sample_index"] for c in by[s]) == list(range(len(by[s])))
    assert all(c["log_prob"] is not None for c in by["learned"]) and all(c["log_prob"] is None for c in by["rule"])
    assert out["num_valid"] == sum(c["valid"] for c in cands)
    assert [c["rank"] for c in cands] == list(range(len(cands)))
    # one score for both sources, recomputed here from the reported checks: progress - 2 accel_rms - 0.5 jerk_rms
    for c in cands:
        ch = c["checks"]
        assert c["score"] == pytest.approx(ch["progress_m"] - 2.0 * ch["accel_rms_mps2"] - 0.5 * ch["jerk_rms_mps3"],
                                           abs=2e-3)
    valid = [c["valid"] for c in cands]
    assert valid == sorted(valid, reverse=True)                               # valid first
    for group in (True, False):
        scores = [c["score"] for c in cands if c["valid"] is group]
        assert scores == sorted(scores, reverse=True)
    sel = cands[out["selected_index"]]
    assert sel["valid"] and sel["checks"]["progress_m"] > 5.0                # it drives on, it does not stop


def test_rule_and_learned_planners_answer_with_their_own_candidates(client, body):
    rule = _plan(client, body, "rule")
    assert {c["source"] for c in rule["candidates"]} == {"rule"}
    assert rule["num_samples"] == 0 and rule["num_proposals"] == len(rule["candidates"]) == 15
    assert "rollout" not in rule["timing_ms"] and "rule" in rule["timing_ms"]
    learned = _plan(client, body, "learned")
    assert {c["source"] for c in learned["candidates"]} == {"learned"} and learned["num_proposals"] == 0
    # the rule planner's proposals start at the AV's pose and speed, 1/15 s apart, over the horizon
    tj = rule["candidates"][0]["trajectory"]
    h = body["ego"]["history"]
    assert (tj["x"][0], tj["y"][0]) == pytest.approx((h["x"][-1], h["y"][-1]), abs=1e-3)
    assert len(tj["t_s"]) == round(4.0 / DT_S) + 1


def test_hybrid_falls_back_only_when_no_candidate_of_either_source_is_valid(client, body):
    b, wall = _wall_in_front(body)
    out = _plan(client, b, "hybrid")
    assert out["num_valid"] == 0 and out["fallback"] is True
    fb = out["candidates"][out["selected_index"]]
    assert fb["source"] == "fallback" and fb["fallback"] is True and fb["sample_index"] is None
    others = [c for c in out["candidates"] if c["source"] != "fallback"]
    assert {c["source"] for c in others} == {"learned", "rule"}
    assert all(c["checks"]["collision"]["agent_id"] in wall for c in others)


def test_the_default_planner_is_the_documented_one(client, body):
    from service.api.schemas import DEFAULT_PLANNER

    b = copy.deepcopy(body)
    b["options"].pop("planner", None)
    out = client.post("/plan", json=b).json()
    assert out["planner"] == DEFAULT_PLANNER
    sources = {"learned": {"learned"}, "rule": {"rule"}, "hybrid": {"learned", "rule"}}[DEFAULT_PLANNER]
    assert {c["source"] for c in out["candidates"]} <= sources | {"fallback"}
    spec = client.get("/openapi.json").json()
    assert spec["components"]["schemas"]["PlanOptions"]["properties"]["planner"]["default"] == DEFAULT_PLANNER


@pytest.mark.parametrize("planner", ["learned", "rule", "hybrid"])
def test_a_goal_just_ahead_is_answered_not_a_500(client, body, planner):
    # the route is one waypoint (no length): no progress to rank by, no centreline for the rule planner
    h = body["ego"]["history"]
    b = copy.deepcopy(body)
    b["goal"] = {"x": h["x"][-1] + 0.5 * math.cos(h["heading"][-1]), "y": h["y"][-1] + 0.5 * math.sin(h["heading"][-1])}
    out = _plan(client, b, planner)
    assert out["candidates"] and out["route"]["length_m"] < 1.0
    assert all(c["checks"]["progress_m"] == 0.0 for c in out["candidates"])


def test_unknown_planner_is_a_422_naming_the_choices(client, body):
    b = copy.deepcopy(body)
    b["options"]["planner"] = "magic"
    r = client.post("/plan", json=b)
    assert r.status_code == 422
    assert "hybrid" in r.text and "learned" in r.text


# ---------------------------------------------------------------------------------------------- served drive
def test_http_drive_equals_the_in_process_pipeline(server, dataset):
    from core.data.reader import DatasetReader
    from core.data.test_sets import goal_route, select
    from core.maps import load_map
    from export.runtime import PolicyRuntime
    from service.core.config import get_settings
    from service.drive import drive_served, http_planner, in_process_planner
    from service.planning.pipeline import MapBundle

    reader = DatasetReader(dataset)
    seg = reader[select(reader, "unbiased", limit=1)[0].index]
    route = goal_route(seg, "logged")
    kw = {"planner": "hybrid", "num_samples": 8, "horizon_s": 3.0, "seed": 7}
    plan_fn, http = http_planner(server.url)
    try:
        over_http, log_http = drive_served(seg, route, plan_fn, **kw)
    finally:
        http.close()
    runtime = PolicyRuntime(ROOT / "models" / "default", threads=1, splits=get_settings().rollout_splits)
    local = in_process_planner({MAP_ID: MapBundle.build(load_map(MAP_ID))}, runtime)
    in_proc, log_local = drive_served(seg, route, local, **kw)
    for f in ("x", "y", "heading", "speed"):
        assert np.array_equal(getattr(over_http.agents, f), getattr(in_proc.agents, f)), f
    assert log_http == log_local
    assert log_http.plans == math.ceil((seg.agents.num_steps - 16) / 3) and not log_http.refused
    # every request sent the goal route itself (drive_served's default goal), not only its end
    seen: list[dict] = []
    drive_served(seg, route, lambda b: (seen.append(b), local(b))[1], **kw)
    assert all(b["goal"] == {"route_lane_ids": route.lane_ids.tolist()} for b in seen) and len(seen) == log_http.plans
    # the AV moved under the plans and everyone else is untouched
    e = seg.ego_index
    assert not np.array_equal(over_http.agents.x[e], seg.agents.x[e])
    others = np.arange(seg.agents.num_agents) != e
    assert np.array_equal(over_http.agents.x[others], seg.agents.x[others])


def test_planner_eval_policy_service_over_http(server, dataset, tmp_path):
    out = tmp_path / "served_rule"
    proc = subprocess.run([sys.executable, "-m", "cli.main", "eval", "--policy", "service", "--url", server.url,
                           "--planner", "rule", "--data", str(dataset), "--test-set", "unbiased", "--limit", "2",
                           "--out", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["policy"] == "served rule" and report["n_segments"] == 2
    served = report["served"]
    assert served["planner"] == "rule" and served["replan_hz"] == 5.0 and served["goal"] == "route"
    assert served["plans_per_s"]["mean"] == pytest.approx(5.0, abs=0.2)
    assert served["rule_selected_rate"]["mean"] == 100.0 and served["fallback_rate"]["mean"] is not None
    assert {"stall", "at_fault_collision", "success"} <= set(report["metrics"])


def test_planner_eval_policy_service_needs_a_reachable_url(tmp_path):
    def planner(*args):
        return subprocess.run([sys.executable, "-m", "cli.main", "eval", *args, "--data", str(tmp_path),
                               "--test-set", "unbiased"], capture_output=True, text=True, cwd=ROOT, timeout=120)

    missing = planner("--policy", "service")
    assert missing.returncode == 2 and "--url" in missing.stderr
    nobody = planner("--policy", "service", "--url", "http://127.0.0.1:9")
    assert nobody.returncode == 2 and "no service answers" in nobody.stderr
    wrong = planner("--policy", "playback", "--planner", "rule")
    assert wrong.returncode == 2 and "--policy service" in wrong.stderr


# ---------------------------------------------------------------------------------------------- metrics
def _checks(ego_xy: np.ndarray, logged_xy: np.ndarray, others_xy: np.ndarray | None = None):
    from core.maps import load_map
    from core.maps.lane_index import LaneIndex
    from core.metrics.closed_loop import SegmentChecks

    def boxes(xy):
        return np.concatenate([xy, np.full((*xy.shape[:-1], 2), [4.5, 2.0]), np.zeros((*xy.shape[:-1], 1))], -1)

    others = np.zeros((0, len(ego_xy), 2)) if others_xy is None else others_xy
    return SegmentChecks(boxes(ego_xy), boxes(logged_xy), boxes(others), np.ones(others.shape[:2], bool),
                         np.array([[0.0, 0.0], [500.0, 0.0]]), frozenset(), LaneIndex(load_map("synthetic_grid")))


def _line(v_mps: float, x0: float = 0.0, steps: int = 136) -> np.ndarray:
    t = np.arange(steps) * DT_S
    return np.stack([x0 + v_mps * t, np.zeros(steps)], axis=-1)


def test_stall_is_less_than_half_the_experts_distance_when_the_expert_moved():
    from core.metrics.closed_loop import stall

    assert stall(_checks(_line(0.0), _line(10.0)))            # stood still while the expert drove 90 m
    assert stall(_checks(_line(4.9), _line(10.0)))            # 49 %
    assert not stall(_checks(_line(5.1), _line(10.0)))        # 51 %
    assert not stall(_checks(_line(0.0), _line(0.1)))         # the expert moved 0.9 m: nothing to stall behind
    assert not stall(_checks(_line(10.0), _line(10.0)))


def test_at_fault_collision_counts_only_what_the_av_causes():
    from core.metrics.closed_loop import at_fault_collision, collision

    into_stopped = _checks(_line(10.0), _line(10.0), _line(0.0, x0=40.0)[None])      # drives into a parked car
    assert collision(into_stopped) and at_fault_collision(into_stopped)
    rear_ended = _checks(_line(0.0), _line(10.0), _line(10.0, x0=-40.0)[None])       # stands; hit from behind
    assert collision(rear_ended) and not at_fault_collision(rear_ended)
    clear = _checks(_line(10.0), _line(10.0), _line(10.0, x0=20.0)[None])            # follows at 20 m
    assert not collision(clear) and not at_fault_collision(clear)
