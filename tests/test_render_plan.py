"""core.render_plan (``planner render-plan``): the shared colour table, a candidate's status, agents' futures
against the service's rule, and a PNG in which every status shows in its colour (synthetic grid, no service)."""

from __future__ import annotations

import copy
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from core.maps import load_map
from core.render_plan import CHECK_KINDS, agent_future, candidate_status, plan_colors, render_plan, status_counts
from core.scene import DT_S
from tests.test_render import color_mask, read_png

ROOT = Path(__file__).resolve().parents[1]
STATIC = ROOT / "service" / "static"


def test_colour_table_equals_core_render_for_the_shared_layers():
    from core import render

    c = plan_colors()
    assert c["map"] == {"background": render.BACKGROUND, "lane_face": render.LANE_FACE,
                        "intersection_face": render.INTERSECTION_FACE, "lane_edge": render.LANE_EDGE,
                        "centerline": render.CENTERLINE}
    assert c["stop_lines"] == render.STOP_LINE_COLORS
    assert c["route"] == render.BEST_ROUTE_COLOR and tuple(c["alternatives"]) == render.ALTERNATIVE_COLORS
    assert c["av"] == render.AV_COLOR and c["av_edge"] == render.AV_EDGE and c["agent_edge"] == render.AGENT_EDGE
    assert c["agents"] == {render.AGENT_TYPE_LABELS[k]: v for k, v in render.AGENT_TYPE_COLORS.items()}
    lights = {render.LIGHT_STATE_LABELS[k].removeprefix("light "): v for k, v in render.LIGHT_STATE_COLORS.items()}
    assert {k: c["lights"][k] for k in lights} == lights
    assert set(c["status_order"]) == set(c["status"]) == set(c["status_labels"]) == {"valid", *CHECK_KINDS}
    status = list(c["status"].values())
    others = {*c["map"].values(), *c["lights"].values(), *c["stop_lines"].values(), *c["agents"].values(),
              c["av"], c["route"], c["fallback"]}
    assert len(set(status)) == len(status) and not set(status) & others, "status colours must be distinct"


def test_the_viewer_reads_the_table_instead_of_copying_it():
    sources = {p.name: p.read_text() for p in STATIC.iterdir() if p.suffix in (".js", ".css", ".html")}
    assert {"viewer.html", "viewer.js", "draw.js", "scene.js", "panels.js", "viewer.css"} <= set(sources)
    for name, text in sources.items():
        for status, color in plan_colors()["status"].items():
            assert color.lower() not in text.lower(), f"{name} hard-codes the {status} colour"
    assert '"/viewer/colors.json"' in sources["viewer.js"]
    # The page's rule is the same as core's: checks in the same order, earliest first failure wins.
    kinds = re.search(r"CHECK_KINDS = \[([^\]]*)\]", sources["scene.js"]).group(1)
    assert tuple(k.strip().strip('"') for k in kinds.split(",")) == CHECK_KINDS


def _cand(failures: dict[str, float] | None = None, fallback: bool = False, agent_id: int | None = None) -> dict:
    failures = failures or {}
    checks = {k: {"ok": k not in failures, "first_failure_s": failures.get(k)} for k in CHECK_KINDS}
    checks["collision"]["agent_id"] = agent_id
    return {"valid": not failures, "fallback": fallback, "checks": checks}


def test_candidate_status_is_the_earliest_failure_ties_in_check_order():
    assert candidate_status(_cand()) == "valid"
    assert candidate_status(_cand({"collision": 2.0, "offroad": 1.0})) == "offroad"
    assert candidate_status(_cand({"kinematics": 0.4, "route": 3.0})) == "kinematics"
    assert candidate_status(_cand({"route": 1.0, "collision": 1.0, "kinematics": 1.0})) == "collision"
    assert candidate_status(_cand({"offroad": 1.0, "route": 1.0})) == "offroad"
    broken = _cand({"route": 1.0})
    broken["checks"]["route"]["ok"] = True
    with pytest.raises(ValueError, match="without a failed check"):
        candidate_status(broken)
    counts = status_counts([_cand(), _cand({"route": 1.0}), _cand({"collision": 0.5}, fallback=True)])
    assert counts == {"valid": 1, "collision": 0, "offroad": 0, "route": 1, "kinematics": 0}


def test_agent_future_equals_the_service_rule():
    """core's (dict) extrapolation equals service.planning.scene's (pydantic): given states where valid, then
    constant velocity from the last valid one."""
    from service.api.schemas import PlanRequest
    from service.planning.scene import agent_futures

    body = json.loads((ROOT / "examples" / "plan_request.json").read_text())
    a0, a1 = body["agents"][0], body["agents"][1]
    h = a1["history"]
    n = 7
    a1["future"] = {"x": [h["x"][-1] + 0.5 * k for k in range(1, n + 1)], "y": [h["y"][-1]] * n,
                    "heading": [0.3] * n, "speed_mps": [4.0] * n,
                    "valid": [True, True, False, True, True, False, False]}
    a0.pop("future", None)
    horizon = 40
    states, valid = agent_futures(PlanRequest.model_validate(body), horizon)
    for i, agent in enumerate(body["agents"]):
        mine, ok = agent_future(agent, horizon)
        np.testing.assert_array_equal(ok, valid[i])
        np.testing.assert_allclose(mine[ok], states[i][valid[i]], atol=1e-12)
    mine, _ = agent_future(a1, horizon)
    step = 10                                      # past the given 7: constant velocity from step index 4
    assert mine[step, 0] == pytest.approx(a1["future"]["x"][4] + 4.0 * math.cos(0.3) * (step - 4) * DT_S)


# ---------------------------------------------------------------------------------------------- the PNG
def _scene() -> tuple[dict, dict]:
    """The AV on the synthetic grid heading south at (-1.75, 60), one agent ahead, five candidates fanned out
    (one per status) and a route straight south."""
    t = [round(k * DT_S, 4) for k in range(31)]
    ego = {"length_m": 4.5, "width_m": 2.0,
           "history": {"x": [-1.75] * 3, "y": [61.0, 60.5, 60.0], "heading": [-math.pi / 2] * 3,
                       "speed_mps": [7.5] * 3}}
    agent = {"id": 7, "type": "vehicle", "length_m": 4.5, "width_m": 2.0,
             "history": {"x": [-1.75], "y": [40.0], "heading": [-math.pi / 2], "speed_mps": [3.0]}}
    req = {"map_id": "synthetic_grid", "ego": ego, "agents": [agent], "traffic_lights": {},
           "goal": {"x": -1.75, "y": 0.0}}
    failures = {"valid": None, "collision": {"collision": 1.0}, "offroad": {"offroad": 1.2}, "route": {"route": 1.5},
                "kinematics": {"kinematics": 0.8}}
    cands = []
    for rank, (status, fail) in enumerate(failures.items()):
        angle = -math.pi / 2 + (rank - 2) * 0.35
        traj = {"t_s": t, "x": [-1.75 + 0.5 * k * math.cos(angle) for k in range(31)],
                "y": [60.0 + 0.5 * k * math.sin(angle) for k in range(31)], "heading": [angle] * 31,
                "speed_mps": [7.5] * 31}
        c = _cand(fail, agent_id=7 if status == "collision" else None)
        c.update(rank=rank, sample_index=rank, trajectory=traj, log_prob=-1.0, score=1.0 - rank)
        cands.append(c)
    route = {"polyline": [[-1.75, 60.0], [-1.75, 0.0]], "length_m": 60.0, "eta_s": 6.0}
    alternative = {"polyline": [[-1.75, 60.0], [-1.75, 45.0], [15.0, 45.0]], "length_m": 32.0, "eta_s": 4.0}
    resp = {"model": {"name": "m", "version": "v", "sha256": "0" * 64}, "map_id": "synthetic_grid", "route": route,
            "alternatives": [alternative], "candidates": cands, "selected_index": 0, "fallback": False,
            "num_samples": 5, "num_valid": 1, "timing_ms": {"total": 12.0}}
    return req, resp


def test_render_plan_shows_every_status_in_its_colour(tmp_path):
    road_map = load_map("synthetic_grid")
    req, resp = _scene()
    colors = plan_colors()
    img = read_png(render_plan(req, resp, tmp_path / "plan.png", road_map=road_map, view=(-25, 25, 20, 70)))
    for status, color in colors["status"].items():
        assert color_mask(img, color).sum() > 30, status
    assert color_mask(img, colors["av"]).sum() > 100
    assert color_mask(img, colors["selected_edge"], tol=8 / 255).sum() > 100            # the selected plan's edge
    assert color_mask(img, colors["fallback"]).sum() == 0
    # Everything invalid and a fallback selected: it is drawn (dashed, its own colour) and the count leaves it out.
    fb_req, fb = copy.deepcopy(req), copy.deepcopy(resp)
    fallback = copy.deepcopy(fb["candidates"][1])
    fallback.update(fallback=True, sample_index=None, valid=True, checks=_cand()["checks"])
    fb["candidates"] = [fallback, *fb["candidates"][1:]]
    fb.update(fallback=True, num_valid=0)
    img = read_png(render_plan(fb_req, fb, tmp_path / "fallback.png", road_map=road_map, view=(-25, 25, 20, 70)))
    assert color_mask(img, colors["fallback"]).sum() > 30
    assert status_counts(fb["candidates"])["valid"] == 0


def test_render_plan_refuses_a_mismatched_map(tmp_path):
    req, resp = _scene()
    req["map_id"] = "carla_Town03"
    with pytest.raises(ValueError, match="request is for map"):
        render_plan(req, resp, tmp_path / "x.png", road_map=load_map("synthetic_grid"))


def test_render_plan_cli_and_its_refusals(tmp_path):
    import subprocess
    import sys

    req, resp = _scene()
    (tmp_path / "r.json").write_text(json.dumps(req))
    (tmp_path / "p.json").write_text(json.dumps(resp))
    (tmp_path / "bad.json").write_text("{ nope")
    (tmp_path / "other.json").write_text(json.dumps({**req, "map_id": "carla_Town03"}))

    def planner(request: str, response: str, out: str = "plan.png") -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "cli.main", "render-plan", "--request", str(tmp_path / request),
                               "--response", str(tmp_path / response), "--out", str(tmp_path / out)],
                              cwd=ROOT, capture_output=True, text=True, timeout=300)

    done = planner("r.json", "p.json")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == str(tmp_path / "plan.png")
    img = read_png(tmp_path / "plan.png")
    for status, color in plan_colors()["status"].items():
        assert color_mask(img, color).sum() > 10, status
    for args, message in ((("bad.json", "p.json"), "not JSON"), (("r.json", "r.json"), "not a /plan answer"),
                          (("other.json", "p.json"), "the request is for carla_Town03"),
                          (("r.json", "p.json", "plan.jpg"), "must be a .png")):
        bad = planner(*args)
        assert bad.returncode == 2 and message in bad.stderr, (args, bad.stderr)
