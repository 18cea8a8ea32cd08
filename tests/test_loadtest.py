"""``planner loadtest`` and ``service.loadtest``: a real uvicorn process on Town03 with models/default, a tiny
Town03 dataset generated here (CI has no data/full), real HTTP. The statistics are checked against the raw
samples, errors by status against a path that answers 404 and a port nobody listens on, and the trajectory
metrics against independent computations (numpy distances, shapely boxes and lane polygons)."""

from __future__ import annotations

import itertools
import json
import math
import os
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np
import pytest

from core.scene import CURRENT_STEP, DT_S
from service import loadtest as lt

ROOT = Path(__file__).resolve().parent.parent
MODEL_DIR = Path(os.environ.get("PLANNER_MODEL_DIR", ROOT / "models" / "default"))     # what the server serves
MAP_ID = "carla_Town03"
READY_TIMEOUT_S = 300

pytestmark = pytest.mark.maps


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Three short Town03 episodes (about 10 s): six test-split segments."""
    from core.data.episodes import EpisodeConfig
    from core.data.generate import GenConfig, generate

    out = tmp_path_factory.mktemp("town03_tiny")
    cfg = GenConfig("tiny_town03", {MAP_ID: 3}, EpisodeConfig(num_steps=160, egos_per_window=3, window_stride=9),
                    density=(12, 16))
    generate(cfg, out, workers=1)
    return out


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """``uvicorn service.main:app`` serving models/default on Town03 only; yields its base URL."""
    assert (MODEL_DIR / "manifest.json").is_file(), f"no model in {MODEL_DIR} (models/default is in the repo)"
    port = _free_port()
    log = tmp_path_factory.mktemp("server") / "uvicorn.log"
    env = {**os.environ, "PLANNER_MAPS": MAP_ID, "PLANNER_MODEL_DIR": str(MODEL_DIR), "PLANNER_ONNX_THREADS": "1"}
    with open(log, "wb") as f:
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "service.main:app", "--host", "127.0.0.1",
                                 "--port", str(port)], cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        t0 = time.monotonic()
        while True:
            if proc.poll() is not None:
                pytest.fail(f"the server exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() - t0 > READY_TIMEOUT_S:
                pytest.fail(f"not ready within {READY_TIMEOUT_S} s:\n{log.read_text()[-3000:]}")
            time.sleep(0.5)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def snapshots(dataset):
    return lt.load_snapshots(dataset, "unbiased", limit=3, num_samples=8)


# ---------------------------------------------------------------------------------------------- independent refs
def _corners(x, y, length, width, heading) -> np.ndarray:
    c, s = math.cos(heading), math.sin(heading)
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
    return np.array([x, y]) + half @ np.array([[c, s], [-s, c]])


def _shapely_collision(plan_t_s, plan, seg) -> bool:
    from shapely.geometry import Polygon

    a, e = seg.agents, seg.ego_index
    for t, x, y, h in zip(plan_t_s, plan["x"], plan["y"], plan["heading"], strict=True):
        if t <= 1e-3:
            continue
        k = CURRENT_STEP + round(t / DT_S)
        ego = Polygon(_corners(x, y, a.length[e, k], a.width[e, k], h))
        for r in range(a.num_agents):
            if r != e and a.valid[r, k] and ego.intersects(
                    Polygon(_corners(a.x[r, k], a.y[r, k], a.length[r, k], a.width[r, k], a.heading[r, k]))):
                return True
    return False


def _shapely_offroad(plan_t_s, plan, seg, road_map) -> bool:
    from shapely.geometry import Point, Polygon
    from shapely.ops import unary_union

    a, e = seg.agents, seg.ego_index
    keep = [t > 1e-3 for t in plan_t_s]
    xs, ys = np.asarray(plan["x"])[keep], np.asarray(plan["y"])[keep]
    near = [Polygon(lane.polygon).buffer(0) for lane in road_map.lanes.values()
            if np.min(np.hypot(lane.centerline[:, 0, None] - xs, lane.centerline[:, 1, None] - ys)) < 60]
    surface = unary_union(near)
    for t, x, y, h in zip(np.asarray(plan_t_s)[keep], xs, ys, np.asarray(plan["heading"])[keep], strict=True):
        k = CURRENT_STEP + round(t / DT_S)
        if any(surface.distance(Point(p)) > 0.5 for p in _corners(x, y, a.length[e, k], a.width[e, k], h)):
            return True
    return False


def _plan_from_rows(seg, row, dx=0.0, dy=0.0, steps=90):
    a = seg.agents
    sl = slice(CURRENT_STEP, CURRENT_STEP + steps + 1)
    t = np.arange(steps + 1) * DT_S
    return t, {"t_s": t, "x": a.x[row, sl] + dx, "y": a.y[row, sl] + dy, "heading": a.heading[row, sl]}


# ---------------------------------------------------------------------------------------------- no server needed
def test_latency_stats_match_numpy():
    rng = np.random.default_rng(0)
    x = rng.gamma(2.0, 20.0, size=501)
    s = lt.latency_stats(x.tolist())
    assert s["n"] == 501 and s["p50"] == pytest.approx(np.median(x))
    assert s["p99"] == pytest.approx(np.sort(x)[495])          # linear interpolation at rank 0.99 * 500
    assert s["min"] <= s["p50"] <= s["p90"] <= s["p99"] <= s["max"]
    assert math.isnan(lt.latency_stats([])["p50"])


def test_mean_pairwise_distance_against_itertools():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(7, 2)) * 10
    want = np.mean([math.dist(a, b) for a, b in itertools.combinations(p.tolist(), 2)])
    assert lt.mean_pairwise_distance(p) == pytest.approx(want)
    assert math.isnan(lt.mean_pairwise_distance(p[:1]))


def test_expert_errors_zero_on_the_log_and_the_offset_elsewhere(snapshots):
    seg = snapshots[0].segment
    t, plan = _plan_from_rows(seg, seg.ego_index)
    xy = np.stack([plan["x"], plan["y"]], axis=-1)
    errs = lt.expert_errors(t, xy, seg)
    assert set(errs) == {f"{k}_{h}s" for k in ("ade", "fde") for h in (1, 3, 6)}
    assert all(v == pytest.approx(0.0, abs=1e-9) for v in errs.values())
    shifted = lt.expert_errors(t, xy + np.array([3.0, 4.0]), seg)
    assert all(v == pytest.approx(5.0) for v in shifted.values())
    # a 2 s plan reaches neither 3 nor 6 s: undefined, not a wrong number
    short = lt.expert_errors(t[:31], xy[:31], seg)
    assert short["ade_1s"] == pytest.approx(0.0, abs=1e-9)
    assert math.isnan(short["ade_3s"]) and math.isnan(short["fde_6s"])


def test_replay_checks_against_shapely(snapshots):
    from core.maps import load_map
    from core.maps.lane_index import LaneIndex

    seg = snapshots[0].segment
    road_map = load_map(seg.map_id)
    index = LaneIndex(road_map)
    a, e = seg.agents, seg.ego_index
    # driving exactly where another agent drove collides with it; the expert's own log is judged like shapely does
    other = next(r for r in range(a.num_agents) if r != e and a.valid[r, CURRENT_STEP:CURRENT_STEP + 91].all())
    for row, dx in ((other, 0.0), (e, 0.0), (e, 40.0)):
        t, plan = _plan_from_rows(seg, row, dx=dx)
        got = lt.replay_checks(t, plan, seg, index)
        assert got["collision"] == _shapely_collision(t, plan, seg), (row, dx)
        assert got["offroad"] == _shapely_offroad(t, plan, seg, road_map), (row, dx)
        if row == other:
            assert got["collision"]
        if dx:
            assert got["offroad"]          # 40 m sideways of the expert's lane: both references say off-road
    # 2 m behind another agent's logged path it is ahead of the AV at first contact; 2 m in front of it, behind
    t, plan = _plan_from_rows(seg, other)
    for shift_m, ahead in ((-2.0, True), (2.0, False)):
        moved = {**plan, "x": plan["x"] + shift_m * np.cos(plan["heading"]),
                 "y": plan["y"] + shift_m * np.sin(plan["heading"])}
        got = lt.replay_checks(t, moved, seg, index)
        assert got["collision"] and got["collision_front"] == ahead


def test_transport_errors_are_counted(snapshots):
    dead = f"http://127.0.0.1:{_free_port()}"
    res = lt.run_load(dead, snapshots, concurrency=2, duration_s=0.5, timeout_s=2)
    summary = lt.load_summary(res)
    assert summary["ok"] == 0 and summary["requests"] > 0
    assert summary["errors"] == {"transport:ConnectError": summary["requests"]}
    assert res.model == {"error": "transport:ConnectError"}


# ---------------------------------------------------------------------------------------------- real server
@pytest.mark.slow
def test_cli_against_a_real_server_and_a_404_path(server, dataset, tmp_path):
    out = tmp_path / "reports" / "lt"
    bad = server + "/no-such-prefix"
    proc = subprocess.run([sys.executable, "-m", "cli", "loadtest", "--url", server, "--compare", bad, "--data",
                           str(dataset), "--test-set", "unbiased", "--concurrency", "2", "--duration", "3", "--limit",
                           "3", "--num-samples", "8", "--out", str(out)], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert f"{out}.json" in proc.stdout and f"{out}.md" in proc.stdout
    report = json.loads(out.with_suffix(".json").read_text())
    md = out.with_suffix(".md").read_text()
    good, wrong = report["services"]
    model = httpx.get(server + "/model").json()

    # load statistics agree with the raw samples
    ok_lat = [s["latency_ms"] for s in good["samples"] if s["status"] == 200]
    ld = good["load"]
    assert ld["requests"] == len(good["samples"]) and ld["ok"] == len(ok_lat) > 0
    for p in (50, 90, 99):
        assert ld["latency_ms"][f"p{p}"] == pytest.approx(np.percentile(ok_lat, p), abs=1e-3)
    assert ld["offered_rps"] == pytest.approx(ld["requests"] / 3.0)
    assert ld["achieved_rps"] == pytest.approx(ld["ok"] / ld["wall_s"])
    assert ld["errors"] == dict(Counter(str(s["status"]) for s in good["samples"] if s["status"] != 200))
    assert good["model"]["sha256"] == model["sha256"] and good["model"]["name"] == model["name"]

    # every request to the wrong path is a 404, counted as such
    assert wrong["load"]["ok"] == 0 and wrong["load"]["errors"] == {"404": wrong["load"]["requests"]} != {"404": 0}
    assert "error" in wrong["model"]
    assert report["paired"]["snapshots"] == 0

    # the markdown names the command and the model
    assert "planner loadtest --url" in md and model["sha256"] in md and "404: " in md

    # trajectory metrics: the same request again (same seed, same answer), judged independently
    assert good["snapshots_answered"] == 3
    row = good["per_snapshot"][0]
    snaps = lt.load_snapshots(dataset, "unbiased", limit=3, num_samples=8)
    snap = snaps[row["snapshot"]]
    answer = httpx.post(server + "/plan", content=snap.body, headers={"Content-Type": "application/json"},
                        timeout=60).json()
    sel = answer["candidates"][answer["selected_index"]]["trajectory"]
    seg = snap.segment
    t = np.asarray(sel["t_s"])
    fut = t > 1e-3
    k = CURRENT_STEP + np.rint(t[fut] / DT_S).astype(int)
    d = np.hypot(np.asarray(sel["x"])[fut] - seg.agents.x[seg.ego_index, k],
                 np.asarray(sel["y"])[fut] - seg.agents.y[seg.ego_index, k])
    for h in (1, 3, 6):
        upto = t[fut] <= h + 1e-6
        assert row[f"ade_{h}s"] == pytest.approx(d[upto].mean(), abs=1e-6)
        assert row[f"fde_{h}s"] == pytest.approx(d[upto][-1], abs=1e-6)
    pool = answer["num_samples"] + answer.get("num_proposals", 0)        # the default planner's candidates
    assert row["valid_fraction"] == pytest.approx(answer["num_valid"] / pool)
    assert row["fallback"] == answer["fallback"]
    finals = [(c["trajectory"]["x"][-1], c["trajectory"]["y"][-1]) for c in answer["candidates"] if not c["fallback"]]
    want = np.mean([math.dist(a, b) for a, b in itertools.combinations(finals, 2)]) if len(finals) > 1 else None
    assert row["diversity_final_m"] == (pytest.approx(want) if want is not None else None)
    plan = {key: np.asarray(sel[key]) for key in ("x", "y", "heading")}
    assert row["replay_collision"] == _shapely_collision(t, plan, seg)
    e, steps = seg.ego_index, CURRENT_STEP + np.rint(t / DT_S).astype(int)
    logged = {"x": seg.agents.x[e, steps], "y": seg.agents.y[e, steps], "heading": seg.agents.heading[e, steps]}
    assert row["expert_replay_collision"] == _shapely_collision(t, logged, seg)
    assert good["load"]["host_cpus"] == os.cpu_count() and len(good["load"]["host_loadavg_1m"]) == 2

    # pooled = the mean of the per-snapshot rows
    ades = [r["ade_3s"] for r in good["per_snapshot"] if r["ade_3s"] is not None]
    assert good["quality"]["ade_3s"]["mean"] == pytest.approx(np.mean(ades))
    fallbacks = [r["fallback"] for r in good["per_snapshot"]]
    assert good["quality"]["fallback"]["mean"] == pytest.approx(100 * np.mean(fallbacks))


@pytest.mark.slow
def test_open_loop_sends_on_schedule(server, snapshots):
    res = lt.run_load(server, snapshots, concurrency=2, duration_s=2.0, rate_hz=4.0)
    summary = lt.load_summary(res)
    assert summary["requests"] == 8 and summary["offered_rps"] == 4.0
    assert [s.t_s for s in res.samples] == pytest.approx([k / 4.0 for k in range(8)])
    assert summary["ok"] == 8, summary["errors"]


@pytest.mark.slow
def test_locustfile_runs_against_the_server(server, dataset, tmp_path):
    """bench/locustfile.py for a few seconds, headless: /plan requests succeed (locust: the dev extra)."""
    import csv

    env = {**os.environ, "PLANNER_LOCUST_DATA": str(dataset), "PLANNER_LOCUST_LIMIT": "2"}
    locustfile = str(ROOT / "bench" / "locustfile.py")
    cmd = [sys.executable, "-m", "locust", "-f", locustfile, "--host", server, "--headless", "-u", "1", "-r", "1",
           "-t", "3s", "--csv", str(tmp_path / "lc"), "--only-summary"]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = {r["Name"]: r for r in csv.DictReader(open(tmp_path / "lc_stats.csv"))}
    assert int(rows["/plan"]["Request Count"]) > 0 and int(rows["/plan"]["Failure Count"]) == 0
