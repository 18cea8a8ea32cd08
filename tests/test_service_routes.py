"""/route and the routes /plan plans along (the best, an alternative by index, a route the client gives as
lanes), over real HTTP: a real uvicorn process on Town03 (``tests/test_service.py``'s harness)."""

from __future__ import annotations

import json

import httpx
import pytest

from .test_service import EXAMPLE, TEST_LIMITS, error_of, running

pytestmark = pytest.mark.maps


@pytest.fixture(scope="module")
def client():
    with running(TEST_LIMITS, maps="carla_Town03") as srv, httpx.Client(base_url=srv.url, timeout=60.0) as c:
        yield c


@pytest.fixture
def body() -> dict:
    return json.loads(EXAMPLE.read_text())


def test_route_endpoint(client, body):
    h = body["ego"]["history"]
    r = client.post("/route", json={"map_id": "carla_Town03", "start": {"x": h["x"][-1], "y": h["y"][-1],
                                    "heading": h["heading"][-1]}, "goal": body["goal"], "alternatives": 3})
    assert r.status_code == 200, r.text
    routes = r.json()["routes"]
    assert 1 <= len(routes) <= 3
    etas = [x["eta_s"] for x in routes]
    assert etas[0] == min(etas)
    plan = client.post("/plan", json=body).json()
    assert plan["route"]["lane_ids"] == routes[0]["lane_ids"] and plan["alternatives"] == []


def test_route_index_picks_an_alternative(client, body):
    # Across Town03 (the README's route): the router finds three distinct routes.
    start, goal = {"x": -76.3, "y": -169.5, "heading": 1.86}, {"x": 86.1, "y": 164.8}
    routes = client.post("/route", json={"map_id": "carla_Town03", "start": start, "goal": goal,
                                         "alternatives": 3}).json()["routes"]
    assert len(routes) == 3
    body["ego"]["history"] = {"x": [start["x"]], "y": [start["y"]], "heading": [start["heading"]], "speed_mps": [5.0]}
    body["agents"], body["goal"] = [], goal
    body["options"].update(alternatives=3, route_index=1, num_samples=4, horizon_s=2.0)
    plan = client.post("/plan", json=body).json()
    assert plan["route"]["lane_ids"] == routes[1]["lane_ids"]
    assert [r["lane_ids"] for r in plan["alternatives"]] == [routes[0]["lane_ids"], routes[2]["lane_ids"]]
    assert all(len(c["trajectory"]["x"]) == 31 for c in plan["candidates"])


def test_a_given_route_is_followed_not_rechosen(client, body):
    # The client's own route (here: the router's second alternative, as lanes): /plan plans along its road
    # sections, where a goal point would have taken the best route.
    start, goal = {"x": -76.3, "y": -169.5, "heading": 1.86}, {"x": 86.1, "y": 164.8}
    routes = client.post("/route", json={"map_id": "carla_Town03", "start": start, "goal": goal,
                                         "alternatives": 3}).json()["routes"]
    body["ego"]["history"] = {"x": [start["x"]], "y": [start["y"]], "heading": [start["heading"]], "speed_mps": [5.0]}
    body["agents"], body["goal"] = [], {"route_lane_ids": routes[1]["lane_ids"]}
    body["options"].update(num_samples=4, horizon_s=2.0)
    r = client.post("/plan", json=body)
    assert r.status_code == 200, r.text
    plan = r.json()
    assert set(plan["route"]["lane_ids"]) <= set(routes[1]["road_lane_ids"])
    assert plan["route"]["lane_ids"][-1] == routes[1]["lane_ids"][-1] and plan["alternatives"] == []
    assert set(plan["route"]["lane_ids"]) - set(routes[0]["road_lane_ids"])      # not the best route's roads
    same = client.post("/route", json={"map_id": "carla_Town03", "start": start,
                                       "goal": {"route_lane_ids": routes[1]["lane_ids"]}}).json()["routes"]
    assert len(same) == 1 and same[0]["lane_ids"] == plan["route"]["lane_ids"]
    # mistakes: unknown lanes, a route elsewhere on the map, a mixed goal, an empty list
    far = [lid for lid in routes[0]["lane_ids"] if lid not in routes[1]["road_lane_ids"]][-1:]
    for goal_body, code in (({"route_lane_ids": [10**9]}, None), ({"route_lane_ids": far}, "no_route"),
                            ({"route_lane_ids": [1], "x": 1.0, "y": 2.0}, "validation_error"),
                            ({"route_lane_ids": []}, "validation_error")):
        error_of(client.post("/plan", json={**body, "goal": goal_body}), 422, code)
