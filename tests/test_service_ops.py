"""A service teams can put on a network, over real HTTP: one ``planner serve`` process (Town03) with API
keys, a per-key quota and a CORS origin; request ids, JSON access logs, 401/403/429/405, and any JSON
thrown at the body endpoints answered 2xx/4xx, never 5xx (hypothesis)."""

from __future__ import annotations

import json
import time
import uuid

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.api.access import hash_key
from tests.json_strategies import JSON, apply_mutation, mutations
from tests.test_service import EXAMPLE, TEST_LIMITS, Server, running

pytestmark = pytest.mark.maps

KEY = "team-a-" + uuid.uuid4().hex                 # a generous key (no quota)
SLOW_KEY = "team-b-" + uuid.uuid4().hex            # its own bucket: 1 request/s, burst 2
ORIGIN = "http://localhost:5173"
ENV = {**TEST_LIMITS, "PLANNER_API_KEYS": f"team-a:{hash_key(KEY)},team-b:{hash_key(SLOW_KEY)}:1:2",
       "PLANNER_CORS_ORIGINS": ORIGIN, "PLANNER_LOG_FORMAT": "json"}


@pytest.fixture(scope="module")
def server():
    with running(ENV, maps=None, argv=["cli.main", "serve", "--host", "127.0.0.1", "--port", "{port}",
                                       "--maps", "carla_Town03", "--model", "models/default"]) as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=60.0, headers={"X-API-Key": KEY}) as c:
        yield c


@pytest.fixture(scope="module")
def anonymous(server):
    with httpx.Client(base_url=server.url, timeout=60.0) as c:
        yield c


def log_lines(server: Server) -> list[dict]:
    out = []
    for line in server.output().splitlines():
        if line.startswith("{"):
            out.append(json.loads(line))
    return out


def error_code(r: httpx.Response) -> str:
    return r.json()["error"]["code"]


# ---------------------------------------------------------------------------------------------- keys
def test_no_key_is_401_a_wrong_key_403_probes_and_contract_stay_open(anonymous, client):
    for method, path in (("GET", "/model"), ("GET", "/maps"), ("GET", "/maps/carla_Town03"), ("GET", "/metrics"),
                         ("POST", "/plan"), ("POST", "/route")):
        r = anonymous.request(method, path, json={})
        assert r.status_code == 401 and error_code(r) == "unauthorized", (path, r.text)
        assert r.headers["www-authenticate"] == "Bearer"
        r = anonymous.request(method, path, json={}, headers={"X-API-Key": "not-a-key"})
        assert r.status_code == 403 and error_code(r) == "forbidden", (path, r.text)
        r = anonymous.request(method, path, json={}, headers={"Authorization": "Bearer " + KEY[:-1]})
        assert r.status_code == 403, path
    for path in ("/healthz", "/readyz", "/openapi.json", "/docs"):
        assert anonymous.get(path).status_code == 200, path
    # both ways of sending a key
    assert client.get("/model").status_code == 200
    assert anonymous.get("/model", headers={"Authorization": f"Bearer {KEY}"}).status_code == 200


def test_the_contract_says_a_key_is_needed(anonymous):
    spec = anonymous.get("/openapi.json").json()
    assert set(spec["components"]["securitySchemes"]) == {"ApiKey", "Bearer"}
    assert spec["paths"]["/plan"]["post"]["security"] == [{"ApiKey": []}, {"Bearer": []}]
    assert spec["paths"]["/healthz"]["get"]["security"] == []
    assert {"401", "403", "429"} <= set(spec["paths"]["/plan"]["post"]["responses"])


def test_keys_are_stored_hashed(server):
    # the process was given only sha256 digests: the keys themselves appear nowhere it prints or keeps
    assert KEY not in server.output() and hash_key(KEY) in ENV["PLANNER_API_KEYS"]
    from service.core.config import parse_api_key

    with pytest.raises(ValueError, match="sha256"):
        parse_api_key(f"team-a:{KEY}")


def test_quota_is_429_with_retry_after_then_recovers(server):
    with httpx.Client(base_url=server.url, timeout=30.0, headers={"X-API-Key": SLOW_KEY}) as slow:
        codes = [slow.get("/model") for _ in range(4)]
        statuses = [r.status_code for r in codes]
        assert statuses[:2] == [200, 200] and 429 in statuses[2:], statuses
        r = next(r for r in codes if r.status_code == 429)
        assert error_code(r) == "too_many_requests" and int(r.headers["retry-after"]) >= 1
        time.sleep(int(r.headers["retry-after"]) + 0.1)
        assert slow.get("/model").status_code == 200
        # the other key has its own bucket
    with httpx.Client(base_url=server.url, timeout=30.0, headers={"X-API-Key": KEY}) as other:
        assert all(other.get("/model").status_code == 200 for _ in range(5))


# ---------------------------------------------------------------------------------------------- 405, CORS
def test_undeclared_methods_are_405_with_allow(client):
    for method, path, allow in (("PUT", "/model", "GET"), ("PUT", "/readyz", "GET"), ("DELETE", "/plan", "POST"),
                                ("PATCH", "/route", "POST"), ("POST", "/healthz", "GET"), ("PUT", "/metrics", "GET")):
        r = client.request(method, path, content=b"x", headers={"content-type": "text/plain"})
        assert r.status_code == 405 and error_code(r) == "method_not_allowed", (method, path, r.text)
        assert r.headers["allow"] == allow
    # a declared method with the wrong body type is still 415
    r = client.post("/plan", content=b"x", headers={"content-type": "text/plain"})
    assert r.status_code == 415


def test_cors_allows_the_configured_origin_only(anonymous):
    pre = {"Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "content-type,x-api-key"}
    r = anonymous.options("/plan", headers={"Origin": ORIGIN, **pre})
    assert r.status_code == 200 and r.headers["access-control-allow-origin"] == ORIGIN
    assert "x-api-key" in r.headers["access-control-allow-headers"].lower()
    r = anonymous.options("/plan", headers={"Origin": "http://evil.example", **pre})
    assert r.status_code == 400 and "access-control-allow-origin" not in r.headers
    # even a refusal carries the header, so the viewer can read the error
    r = anonymous.get("/model", headers={"Origin": ORIGIN})
    assert r.status_code == 401 and r.headers["access-control-allow-origin"] == ORIGIN


# ---------------------------------------------------------------------------------------------- request ids, logs
def test_request_ids_are_echoed_or_generated_and_in_every_answer(client, anonymous):
    r = client.get("/model", headers={"X-Request-ID": "trace-42.a:b"})
    assert r.headers["x-request-id"] == "trace-42.a:b"
    for bad in (b"x" * 200, b"has space", "ünï".encode(), b"a\tb", b"<script>"):
        r = client.get("/model", headers={"X-Request-ID": bad})
        assert r.headers["x-request-id"].encode() != bad and len(r.headers["x-request-id"]) == 32
    # DEL is not a legal field-value byte (RFC 9110 5.5): httptools refuses the request before the app sees it
    r = client.get("/model", headers={"X-Request-ID": b"a\x7fb"})
    assert r.status_code == 400 and client.get("/healthz").status_code == 200
    ids = {client.get("/healthz").headers["x-request-id"] for _ in range(5)}
    assert len(ids) == 5
    answers = [anonymous.get("/model"), client.get("/nope"), client.post("/plan", json={}),
               client.post("/plan", content=b"{", headers={"content-type": "application/json"}),
               client.put("/model"), client.post("/plan", content=b"x", headers={"content-type": "text/plain"})]
    assert [a.status_code for a in answers] == [401, 404, 422, 400, 405, 415]
    assert all(len(a.headers["x-request-id"]) == 32 for a in answers)


def test_json_access_log_names_request_model_fallback_and_valid_count(server, client):
    body = json.loads(EXAMPLE.read_text())
    body["options"].update(num_samples=8, horizon_s=2.0)
    rid = "plan-" + uuid.uuid4().hex[:8]
    r = client.post("/plan", json=body, headers={"X-Request-ID": rid})
    assert r.status_code == 200 and r.headers["x-request-id"] == rid
    out = r.json()
    time.sleep(0.2)
    lines = log_lines(server)
    assert lines and all({"ts", "level", "logger", "request_id", "message"} <= set(x) for x in lines)
    (line,) = [x for x in lines if x.get("request_id") == rid]
    assert line["logger"] == "service.access"
    assert (line["method"], line["path"], line["route"], line["status"]) == ("POST", "/plan", "/plan", 200)
    assert line["latency_ms"] > 0 and line["key"] == "team-a"
    assert line["model"] == out["model"]["id"] == "default" and line["model_version"] == out["model"]["version"]
    assert line["fallback"] == out["fallback"]
    assert line["num_valid"] == out["num_valid"] and line["num_samples"] == 8
    refused = [x for x in lines if x.get("status") == 401]
    assert refused and all(x["key"] is None and x["request_id"] for x in refused)
    # start-up lines are JSON too (no request: request_id null)
    assert any(x["message"].startswith("ready:") and x["request_id"] is None for x in lines)


def test_route_and_plan_share_the_goal_semantics(client):
    start = {"x": -76.3, "y": -169.5, "heading": 1.86}
    # 82.6, 164.9 lies in the southbound lane 38721 (it used to be routed to the northbound 38743 beside it)
    for goal, lane in (({"x": 82.6, "y": 164.9}, 38721), ({"x": 86.1, "y": 164.8}, 38743),
                       ({"x": 86.1, "y": 164.8, "heading": 1.54}, 38743)):
        r = client.post("/route", json={"map_id": "carla_Town03", "start": start, "goal": goal, "alternatives": 1})
        assert r.status_code == 200, r.text
        best = r.json()["routes"][0]
        assert best["lane_ids"][-1] == lane and best["goal"]["lane_id"] == lane
        assert best["goal"]["match"] == "contains" and best["goal"]["distance_m"] == 0.0
    r = client.post("/route", json={"map_id": "carla_Town03", "start": start,
                                    "goal": {"x": 86.1, "y": 164.8, "heading": 1.54 + 3.14159}})
    assert r.status_code == 422 and error_code(r) == "off_map" and "another direction" in r.text
    body = {"map_id": "carla_Town03", "ego": {"history": {"x": [start["x"]], "y": [start["y"]],
                                                          "heading": [start["heading"]], "speed_mps": [5.0]}},
            "goal": {"x": 82.6, "y": 164.9}, "options": {"num_samples": 2, "horizon_s": 1.0}}
    r = client.post("/plan", json=body)
    assert r.status_code == 200 and r.json()["route"]["lane_ids"][-1] == 38721, r.text


def test_a_current_state_marked_invalid_is_422_invalid_request(client):
    body = json.loads(EXAMPLE.read_text())
    n = len(body["ego"]["history"]["x"])
    body["ego"]["history"]["valid"] = [True] * (n - 1) + [False]
    r = client.post("/plan", json=body)
    assert r.status_code == 422 and error_code(r) == "invalid_request" and "ego.history.valid" in r.text
    body = json.loads(EXAMPLE.read_text())
    k = len(body["agents"][0]["history"]["x"])
    body["agents"][0]["history"]["valid"] = [False] * k          # never observed: not an agent to plan around
    r = client.post("/plan", json=body)
    assert r.status_code == 422 and "agents.0.history.valid" in r.text


# ---------------------------------------------------------------------------------------------- never 5xx
# the server fixture is module-wide on purpose; generation may be slow on a loaded machine
HEALTH = [HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
FUZZ_BODY = json.loads(EXAMPLE.read_text())
FUZZ_BODY["options"].update(num_samples=2, horizon_s=0.5)
FUZZ_BODY["agents"] = FUZZ_BODY["agents"][:2]
ROUTE_BODY = {"map_id": "carla_Town03", "start": {"x": -76.3, "y": -169.5, "heading": 1.86},
              "goal": {"x": 86.1, "y": 164.8}, "alternatives": 2}


def _never_5xx(r: httpx.Response) -> None:
    assert r.status_code < 500, r.text
    if r.status_code >= 400:
        err = r.json()["error"]
        assert isinstance(err["code"], str) and isinstance(err["message"], str) and err["message"]


@pytest.mark.slow
@settings(max_examples=60, deadline=None, suppress_health_check=HEALTH)
@given(value=JSON, path=st.sampled_from(["/plan", "/route"]))
def test_any_json_body_is_2xx_or_4xx(client, value, path):
    _never_5xx(client.post(path, json=value))


@pytest.mark.slow
@settings(max_examples=120, deadline=None, suppress_health_check=HEALTH)
@given(data=st.data())
def test_any_change_to_a_valid_request_is_2xx_or_4xx(client, data):
    path, base = data.draw(st.sampled_from([("/plan", FUZZ_BODY), ("/route", ROUTE_BODY)]))
    where, value, drop = data.draw(mutations(base))
    _never_5xx(client.post(path, json=apply_mutation(base, where, value, drop)))
