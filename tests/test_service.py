"""The planning service over real HTTP: one uvicorn process (Town03 and Town07, models/default) per module.

Covers the /plan contract, every error code, seeded reproducibility, the fallback when every sample
collides, /readyz before and after loading, /route, /maps, /model, /metrics and the OpenAPI bounds.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "plan_request.json"
TEST_LIMITS = {"PLANNER_MAX_AGENTS": "20", "PLANNER_MAX_BODY_BYTES": "200000", "PLANNER_MAX_SAMPLES": "64",
               "PLANNER_MAX_HORIZON_S": "9", "PLANNER_MAX_HISTORY_STEPS": "90"}

pytestmark = pytest.mark.maps


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A real ``uvicorn service.main:app`` subprocess on a free port; output goes to a temp file."""

    def __init__(self, env: dict[str, str] | None = None, maps: str | None = "carla_Town03",
                 argv: list[str] | None = None):
        """``argv``: the command after ``python -m`` (default ``uvicorn service.main:app``); ``{port}`` in it
        is replaced by the free port."""
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)
        full_env = {k: v for k, v in os.environ.items() if k != "PLANNER_MAPS"}
        if maps is not None:                      # None: the service's default (every fetched town)
            full_env["PLANNER_MAPS"] = maps
        full_env.update({"PLANNER_ONNX_THREADS": "1", **(env or {})})
        argv = argv or ["uvicorn", "service.main:app", "--host", "127.0.0.1", "--port", "{port}",
                        "--log-level", "warning"]
        self.proc = subprocess.Popen([sys.executable, "-m", *(a.replace("{port}", str(self.port)) for a in argv)],
                                     cwd=ROOT, env=full_env, stdout=self.log, stderr=subprocess.STDOUT)
        self.ready_statuses: list[int] = []

    def output(self) -> str:
        self.log.flush()
        return Path(self.log.name).read_text()

    def wait_ready(self, timeout_s: float = 600.0) -> None:
        # ~25 s on a quiet 2-core machine; minutes when other jobs hold the cores
        """Poll /readyz (recording each status) until 200; fail with the server's output otherwise."""
        deadline = time.monotonic() + timeout_s
        with httpx.Client(timeout=5.0) as client:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    pytest.fail(f"server exited with {self.proc.returncode}:\n{self.output()}")
                try:
                    r = client.get(self.url + "/readyz")
                except httpx.TransportError:
                    time.sleep(0.05)
                    continue
                self.ready_statuses.append(r.status_code)
                if r.status_code == 200:
                    return
                time.sleep(0.05)
        pytest.fail(f"server not ready after {timeout_s} s:\n{self.output()}")

    def wait_exit(self, timeout_s: float = 120.0) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            out = self.output()
            self.stop()
            pytest.fail(f"server did not exit within {timeout_s} s:\n{out}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        Path(self.log.name).unlink(missing_ok=True)


@contextlib.contextmanager
def running(*args, **kwargs) -> Iterator[Server]:
    """A ``Server(*args, **kwargs)`` that is ready inside the block and stopped after it (module fixtures)."""
    srv = Server(*args, **kwargs)
    try:
        srv.wait_ready()
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def server():
    with running(TEST_LIMITS, maps="carla_Town03,carla_Town07") as srv:     # Town07: dead ends (no_route)
        yield srv


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=60.0) as c:
        yield c


@pytest.fixture
def body() -> dict:
    return json.loads(EXAMPLE.read_text())


def error_of(r: httpx.Response, status: int, code: str | None = None) -> dict:
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert set(err) >= {"code", "message"} and err["message"]
    if code is not None:
        assert err["code"] == code, err
    return err


# ---------------------------------------------------------------------------------------------- start-up
def test_readyz_is_503_while_loading_then_200(server, client):
    assert 503 in server.ready_statuses, "never saw /readyz before the maps were loaded"
    assert server.ready_statuses[-1] == 200
    assert server.ready_statuses.index(503) < len(server.ready_statuses) - 1
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["maps"] == ["carla_Town03", "carla_Town07"]
    assert client.get("/healthz").json() == {"status": "alive"}


def test_service_never_imports_torch():
    code = ("import sys, service.main, export.runtime, service.planning.pipeline, service.snapshot; "
            "assert 'torch' not in sys.modules, sorted(m for m in sys.modules if m.startswith('torch'))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "PLANNER_MAPS": "carla_Town03"})
    assert proc.returncode == 0, proc.stderr


# ---------------------------------------------------------------------------------------------- /plan
def test_plan_contract(client, body):
    r = client.post("/plan", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    model = client.get("/model").json()
    assert out["model"] == {"id": "default", "name": model["name"], "version": model["version"],
                            "sha256": model["sha256"]}
    assert out["map_id"] == "carla_Town03" and out["meta"] == body["meta"]
    route = out["route"]
    assert route["lane_ids"] and route["length_m"] > 0 and route["eta_s"] > 0 and len(route["polyline"]) >= 2
    assert isinstance(out["alternatives"], list)
    steps = round(body["options"]["horizon_s"] * 15)
    cands = out["candidates"]
    assert out["num_samples"] == 32
    assert len(cands) == 32 + out["fallback"]
    for c in cands:
        tr = c["trajectory"]
        assert all(len(tr[k]) == steps + 1 for k in ("t_s", "x", "y", "heading", "speed_mps"))
        assert tr["t_s"][0] == 0.0 and math.isclose(tr["t_s"][-1], steps / 15, abs_tol=1e-3)
        # index 0 is the AV's current state, exactly as sent
        h = body["ego"]["history"]
        assert (tr["x"][0], tr["y"][0]) == (h["x"][-1], h["y"][-1])
        assert tr["speed_mps"][0] == pytest.approx(h["speed_mps"][-1], abs=1e-3)
        checks = c["checks"]
        assert set(checks) >= {"collision", "offroad", "route", "kinematics", "progress_m"}
        failed = [k for k in ("collision", "offroad", "route", "kinematics") if not checks[k]["ok"]]
        assert c["valid"] == (not failed)
        for k in ("collision", "offroad", "route", "kinematics"):
            t = checks[k]["first_failure_s"]
            assert (t is None) == checks[k]["ok"]
            if t is not None:
                assert 0 < t <= steps / 15 + 1e-6
        assert (checks["collision"]["agent_id"] is None) == checks["collision"]["ok"]
        assert (c["log_prob"] is None) == c["fallback"]
    # ranked: valid first, then by score; ranks 0..n-1; the selected plan is the first
    sampled = [c for c in cands if not c["fallback"]]
    keys = [(not c["valid"], -c["score"]) for c in sampled]
    assert keys == sorted(keys)
    assert [c["rank"] for c in cands] == list(range(len(cands)))
    assert sorted(c["sample_index"] for c in sampled) == list(range(32))
    assert out["num_valid"] == sum(c["valid"] for c in sampled)
    assert out["selected_index"] == 0
    assert cands[0]["fallback"] == out["fallback"] == (out["num_valid"] == 0)
    assert {"route", "pack", "rollout", "verify", "rank", "total"} <= set(out["timing_ms"])


def test_return_candidates_option(client, body):
    def plan(which):
        b = copy.deepcopy(body)
        b["options"]["return_candidates"] = which
        r = client.post("/plan", json=b)
        assert r.status_code == 200, r.text
        return r.json()

    full = plan("all")
    top3 = plan(3)
    assert [c["trajectory"]["x"] for c in top3["candidates"]] == [c["trajectory"]["x"] for c in full["candidates"][:3]]
    sel = plan("selected")
    assert len(sel["candidates"]) == 1 and sel["candidates"][0] == full["candidates"][0]
    valid = plan("valid")
    assert all(c["valid"] or c["fallback"] for c in valid["candidates"])
    assert sum(not c["fallback"] for c in valid["candidates"]) == full["num_valid"]


def test_same_seed_same_candidates_other_seed_different(client, body):
    def trajectories(seed):
        b = copy.deepcopy(body)
        b["options"]["seed"] = seed
        out = client.post("/plan", json=b).json()
        return {c["sample_index"]: (c["trajectory"], c["log_prob"]) for c in out["candidates"] if not c["fallback"]}

    a, b_, c = trajectories(7), trajectories(7), trajectories(8)
    assert a == b_
    assert a != c
    assert sum(a[i][0]["x"] != c[i][0]["x"] for i in a) > 16


def _wall_in_front(body: dict, ids_from: int = 9000) -> tuple[dict, set[int]]:
    """Stopped cars across the road 4 to 12 m ahead of the AV: every forward sample hits one."""
    b = copy.deepcopy(body)
    h = b["ego"]["history"]
    x0, y0, h0 = h["x"][-1], h["y"][-1], h["heading"][-1]
    c, s = math.cos(h0), math.sin(h0)
    ids = set()
    b["agents"] = []
    for i, ahead in enumerate((4.5, 8.0, 11.5)):
        for j, side in enumerate((-3.5, -1.75, 0.0, 1.75, 3.5)):
            aid = ids_from + 10 * i + j
            ids.add(aid)
            x, y = x0 + ahead * c - side * s, y0 + ahead * s + side * c
            b["agents"].append({"id": aid, "type": "vehicle", "length_m": 4.5, "width_m": 2.0,
                                "history": {"x": [x], "y": [y], "heading": [h0], "speed_mps": [0.0]}})
    return b, ids


def test_every_sample_collides_gives_a_flagged_fallback(client, body):
    b, wall = _wall_in_front(body)
    assert len(b["agents"]) <= 20
    out = client.post("/plan", json=b).json()
    sampled = [c for c in out["candidates"] if not c["fallback"]]
    assert len(sampled) == 32
    assert all(not c["checks"]["collision"]["ok"] and c["checks"]["collision"]["agent_id"] in wall for c in sampled)
    assert out["num_valid"] == 0 and out["fallback"] is True
    fb = out["candidates"][out["selected_index"]]
    assert fb["fallback"] is True and fb["sample_index"] is None and fb["log_prob"] is None
    # a comfortable stop: decelerating, never faster than now; it cannot stop in 4.5 m from ~9 m/s, so
    # it still hits the wall, and says so
    v = fb["trajectory"]["speed_mps"]
    assert v[-1] < 0.5 and max(v) <= v[0] + 0.05
    assert fb["checks"]["collision"]["ok"] is False and fb["checks"]["collision"]["agent_id"] in wall
    assert fb["valid"] is False


def test_known_agent_futures_are_used(client, body):
    # The same wall, but in their given futures the cars are gone (1 km away) from the first step on: no
    # candidate collides, so the checks follow the given future, not a constant-velocity guess.
    b, _ = _wall_in_front(body)
    for agent in b["agents"]:
        x, y = agent["history"]["x"][0], agent["history"]["y"][0]
        agent["future"] = {"x": [x + 1000.0] * 90, "y": [y] * 90, "heading": [0.0] * 90, "speed_mps": [0.0] * 90}
    out = client.post("/plan", json=b).json()
    assert all(c["checks"]["collision"]["ok"] for c in out["candidates"])


# ---------------------------------------------------------------------------------------------- errors
def test_malformed_json_is_400(client):
    r = client.post("/plan", content=b'{"map_id": "carla_Town03", ', headers={"content-type": "application/json"})
    error_of(r, 400, "malformed_json")


def test_unknown_map_is_404(client, body):
    body["map_id"] = "carla_Town99"
    error_of(client.post("/plan", json=body), 404)
    error_of(client.get("/maps/carla_Town99"), 404)
    error_of(client.get("/no/such/endpoint"), 404, "not_found")


def test_body_over_the_limit_is_413(client, body):
    body["meta"] = {"pad": "x" * 250_000}
    err = error_of(client.post("/plan", json=body), 413, "body_too_large")
    assert "200000" in err["message"]


def _raw_request(url: str, head: bytes, body_parts: list[bytes], timeout_s: float = 20.0) -> bytes:
    """Send the head and the body parts over a plain socket WITHOUT finishing the body, then read what
    comes back: a server that waited for the whole body would answer nothing (timeout)."""
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=timeout_s) as sock:
        sock.sendall(head)
        for part in body_parts:
            sock.sendall(part)
        data = b""
        try:
            while b"\r\n\r\n" not in data or not data.rstrip().endswith(b"}"):
                chunk = sock.recv(65536)
                if not chunk:
                    break
                data += chunk
        except TimeoutError:
            pass
    return data


def test_chunked_body_over_the_limit_is_413_before_it_is_all_sent(server):
    # Chunked, no Content-Length: 300 kB of a body that never ends; the limit is 200 kB.
    head = (b"POST /plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Transfer-Encoding: chunked\r\n\r\n")
    piece = b"x" * 10_000
    chunks = [b"%x\r\n%s\r\n" % (len(piece), piece)] * 30
    reply = _raw_request(server.url, head, chunks)
    assert reply.startswith(b"HTTP/1.1 413"), reply[:200]
    assert b'"body_too_large"' in reply


def test_declared_length_over_the_limit_is_413_without_reading(server):
    head = (b"POST /plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: 50000000\r\n\r\n")
    reply = _raw_request(server.url, head, [b"{"])
    assert reply.startswith(b"HTTP/1.1 413"), reply[:200]
    assert b"50000000" in reply


def test_wrong_content_type_is_415(client, body):
    r = client.post("/plan", content=json.dumps(body), headers={"content-type": "text/plain"})
    error_of(r, 415, "unsupported_media_type")
    r = client.post("/plan", data={"map_id": "carla_Town03"})       # form-encoded
    error_of(r, 415)


def test_nan_and_infinity_are_422(client, body):
    for value in (float("nan"), float("inf"), -float("inf")):
        b = copy.deepcopy(body)
        b["ego"]["history"]["x"][0] = value
        r = client.post("/plan", content=json.dumps(b), headers={"content-type": "application/json"})
        err = error_of(r, 422, "validation_error")
        assert "ego.history.x" in err["message"]
    b = copy.deepcopy(body)
    b["options"]["horizon_s"] = float("nan")
    error_of(client.post("/plan", content=json.dumps(b), headers={"content-type": "application/json"}), 422)


def test_mismatched_array_lengths_are_422(client, body):
    body["ego"]["history"]["speed_mps"] = body["ego"]["history"]["speed_mps"][:-1]
    err = error_of(client.post("/plan", json=body), 422, "validation_error")
    assert "equal lengths" in err["message"]


@pytest.mark.parametrize("change, where", [
    (lambda b: b.__setitem__("agents", [dict(b["agents"][0], id=i) for i in range(21)]), "agents"),
    (lambda b: b["options"].__setitem__("num_samples", 65), "num_samples"),
    (lambda b: b["options"].__setitem__("horizon_s", 9.5), "horizon_s"),
    (lambda b: b["ego"]["history"].update({k: v * 9 for k, v in b["ego"]["history"].items()}), "history"),
    (lambda b: b["options"].__setitem__("num_samples", 0), "num_samples"),
    (lambda b: b["ego"].__setitem__("length_m", -1.0), "length_m"),
    (lambda b: b["options"].__setitem__("route_index", 3), "route_index"),
    (lambda b: b.__setitem__("goal", {"x": 1.0}), "goal"),
    (lambda b: b.__setitem__("goal", {"x": 1.0, "y": 2.0, "lane_id": 3}), "goal"),
    (lambda b: b.__setitem__("surprise", 1), "surprise"),
    (lambda b: b["agents"].append(dict(b["agents"][0])), "unique"),
])
def test_over_limit_and_invalid_fields_are_422(client, body, change, where):
    change(body)
    err = error_of(client.post("/plan", json=body), 422, "validation_error")
    assert where in err["message"] or where in json.dumps(err.get("details"))


def test_pose_off_the_map_or_against_traffic_is_422(client, body):
    off = copy.deepcopy(body)
    off["ego"]["history"]["x"] = [v + 5000.0 for v in off["ego"]["history"]["x"]]
    err = error_of(client.post("/plan", json=off), 422, "off_map")
    assert "nearest lane" in err["message"]
    against = copy.deepcopy(body)
    against["ego"]["history"]["heading"] = [v + math.pi for v in against["ego"]["history"]["heading"]]
    error_of(client.post("/plan", json=against), 422, "off_map")
    goal_off = copy.deepcopy(body)
    goal_off["goal"] = {"x": 5000.0, "y": 5000.0}
    error_of(client.post("/plan", json=goal_off), 422, "off_map")


def test_unreachable_goal_is_422_with_the_reason(client, body):
    # Town07 has a lane that nothing leads into (it starts at the map's edge): no route reaches it.
    feats = client.get("/maps/carla_Town07").json()["geojson"]["features"]
    lines = [f for f in feats if f["properties"]["kind"] == "centerline"]
    longest = max(lines, key=lambda f: f["properties"]["length_m"])["geometry"]["coordinates"]
    (x0, y0), (x1, y1) = longest[len(longest) // 2 - 1], longest[len(longest) // 2]
    pose = {"x": x1, "y": y1, "heading": math.atan2(y1 - y0, x1 - x0)}
    for f in lines:
        if f["properties"]["predecessors"]:
            continue
        goal = {"lane_id": f["properties"]["lane_id"]}
        r = client.post("/route", json={"map_id": "carla_Town07", "start": pose, "goal": goal})
        if r.status_code == 422 and r.json()["error"]["code"] == "no_route":
            break
    else:
        pytest.fail("no unreachable lane found on Town07")
    assert "cannot be reached" in r.json()["error"]["message"]
    body["map_id"] = "carla_Town07"
    body["ego"]["history"] = {"x": [pose["x"]], "y": [pose["y"]], "heading": [pose["heading"]], "speed_mps": [5.0]}
    body["agents"], body["traffic_lights"], body["goal"] = [], {}, goal
    err = error_of(client.post("/plan", json=body), 422, "no_route")
    assert "no route on carla_Town07" in err["message"] and "cannot be reached" in err["message"]


def test_client_mistakes_are_never_500(client, body):
    bad_bodies = [[], 1, "x", None, {"map_id": 3}, {"map_id": "carla_Town03", "ego": []},
                  {**body, "agents": {"a": 1}}, {**body, "traffic_lights": {"x": "red"}},
                  {**body, "traffic_lights": {"1": "purple"}}, {**body, "options": {"return_candidates": "some"}},
                  {**body, "options": {"seed": -1}}, {**body, "goal": {"lane_id": 10**9}}]
    for bad in bad_bodies:
        r = client.post("/plan", json=bad)
        assert 400 <= r.status_code < 500, (bad, r.status_code, r.text)
        assert "error" in r.json()


# ---------------------------------------------------------------------------------------------- others
def test_maps_and_geojson(client):
    maps = client.get("/maps").json()["maps"]
    assert [m["map_id"] for m in maps] == ["carla_Town03", "carla_Town07"] and maps[0]["num_lanes"] > 100
    m = client.get("/maps/carla_Town03", params={"geometry": "both"}).json()
    fc = m["geojson"]
    assert fc["type"] == "FeatureCollection"
    kinds = {f["properties"]["kind"] for f in fc["features"]}
    assert {"centerline", "outline", "traffic_light"} <= kinds
    lines = [f for f in fc["features"] if f["properties"]["kind"] == "centerline"]
    assert len(lines) == m["num_lanes"]
    assert all(f["geometry"]["type"] == "LineString" and len(f["geometry"]["coordinates"]) >= 2 for f in lines)
    polys = [f for f in fc["features"] if f["properties"]["kind"] == "outline"]
    assert all(p["geometry"]["coordinates"][0][0] == p["geometry"]["coordinates"][0][-1] for p in polys)


def test_model_manifest(client):
    m = client.get("/model").json()
    on_disk = json.loads((ROOT / "models" / "default" / "manifest.json").read_text())
    assert m == on_disk
    # the single-model setting (PLANNER_MODEL_DIR) serves one model under its directory's name
    listing = client.get("/models").json()
    assert listing["default"] == "default" and [x["id"] for x in listing["models"]] == ["default"]
    assert listing["models"][0]["manifest"] == on_disk and listing["models"][0]["default"] is True
    assert client.get("/readyz").json()["models"] == ["default"]


def test_openapi_states_the_limits(client):
    spec = client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    opts = schemas["PlanOptions"]["properties"]
    assert opts["num_samples"]["maximum"] == 64 and opts["horizon_s"]["maximum"] == 9.0
    assert schemas["PlanRequest"]["properties"]["agents"]["maxItems"] == 20
    assert schemas["History"]["properties"]["x"]["maxItems"] == 90
    assert "/plan" in spec["paths"] and "413" in spec["paths"]["/plan"]["post"]["responses"]


def test_metrics_count_requests(client, body):
    def sample(text: str, name: str, **labels) -> float:
        want = ",".join(f'{k}="{v}"' for k, v in labels.items())
        for line in text.splitlines():
            if line.startswith(name + ("{" + want if labels else "")) and (not labels or want in line):
                return float(line.rsplit(" ", 1)[1])
        return 0.0

    before = client.get("/metrics").text
    assert client.post("/plan", json=body).status_code == 200
    b2, _ = _wall_in_front(body)
    assert client.post("/plan", json=b2).json()["fallback"]
    client.post("/plan", content=b"nope", headers={"content-type": "application/json"})
    client.post("/plan", content=b"nope", headers={"content-type": "text/plain"})        # refused before routing
    after = client.get("/metrics")
    assert after.headers["content-type"].startswith("text/plain")
    text = after.text
    n = lambda t, **kw: sample(t, "planner_http_requests_total", **kw)  # noqa: E731
    assert n(text, endpoint="/plan", method="POST", status="200") == n(before, endpoint="/plan", method="POST",
                                                                        status="200") + 2
    assert n(text, endpoint="/plan", method="POST", status="400") >= 1
    assert n(text, endpoint="/plan", method="POST", status="415") >= 1
    assert sample(text, "planner_http_request_duration_seconds_count", endpoint="/plan") >= 2
    assert sample(text, "planner_plan_stage_seconds_count", model="default", stage="rollout") >= 2
    assert sample(text, "planner_plan_stage_seconds_count", model="default", stage="verify") >= 2
    assert sample(text, "planner_plan_seconds_count", model="default") >= 2
    assert sample(text, "planner_plan_fallbacks_total") >= sample(before, "planner_plan_fallbacks_total") + 1
    assert sample(text, "planner_plan_candidates_count") >= 2
    assert sample(text, "planner_plan_valid_fraction_count") >= 2
