"""The plan viewer (GET /viewer) in a real headless chromium (selenium + chromium-driver) against a real uvicorn
(Town03, models/default), and ``planner render-plan`` on that service's answer.

The tests share one page and run in file order: load -> Plan -> inspect -> time slider -> goal -> errors.
Where chromium or its driver is missing they skip with the reason, unless PLANNER_REQUIRE_BROWSER=1
(``.ci/run`` installs both and sets it), where they fail. PLANNER_VIEWER_SCREENSHOT=PATH also writes the
screenshot taken after Plan, with an invalid candidate inspected, there (reports/figures/viewer.png is made so).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

from core.render_plan import CHECK_KINDS, candidate_status, plan_colors, status_counts
from tests.test_render import color_mask, read_png
from tests.test_service import EXAMPLE, ROOT, running

pytestmark = [pytest.mark.maps, pytest.mark.slow]
WAIT_S = 60.0
PLANNED: dict = {}          # the request the page sent and the service's answer to it (for render-plan)


def _browser_paths() -> tuple[str, str]:
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    missing = [n for n, p in (("chromium", chromium), ("chromedriver", driver)) if p is None]
    if missing:
        reason = (f"{' and '.join(missing)} not installed (Debian: apt-get install -y chromium chromium-driver; "
                  f".ci/run does)")
        if os.environ.get("PLANNER_REQUIRE_BROWSER") == "1":
            pytest.fail(reason)
        pytest.skip(reason)
    try:
        import selenium  # noqa: F401
    except ImportError:
        pytest.fail("selenium is not installed (it is in the dev extra)")
    assert chromium is not None and driver is not None
    return chromium, driver


@pytest.fixture(scope="module")
def server():
    with running({"PLANNER_MAX_SAMPLES": "64"}, maps="carla_Town03") as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=60.0) as c:
        yield c


@pytest.fixture(scope="module")
def driver():
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    chromium, chromedriver = _browser_paths()
    opts = Options()
    opts.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-dev-shm-usage", "--window-size=1400,900", "--force-device-scale-factor=1"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    d = webdriver.Chrome(service=Service(executable_path=chromedriver), options=opts)
    try:
        yield d
    finally:
        d.quit()


def state(driver) -> dict:
    return driver.execute_script("return window.viewerState")


def wait_for(driver, what: str, cond, timeout_s: float = WAIT_S) -> dict:
    deadline = time.monotonic() + timeout_s
    st: dict = {}
    while time.monotonic() < deadline:
        st = state(driver) or {}
        if cond(st):
            return st
        time.sleep(0.1)
    st.pop("lastRequestBody", None)
    pytest.fail(f"timed out waiting for {what}; viewerState = {st}")


def console_errors(driver) -> list[dict]:
    return [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]


def screenshot(driver) -> np.ndarray:
    from PIL import Image

    driver.execute_script("return new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
    return np.asarray(Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB"), np.float32) / 255


def plan_posts(client) -> float:
    """POST /plan answered 200, from the service's own Prometheus counter."""
    for line in client.get("/metrics").text.splitlines():
        if line.startswith("planner_http_requests_total{") and 'endpoint="/plan"' in line and 'status="200"' in line:
            return float(line.rsplit(" ", 1)[1])
    return 0.0


@pytest.fixture(scope="module")
def page(server, driver):
    driver.get(server.url + "/viewer")
    wait_for(driver, "the example scene", lambda s: s.get("ready") and s["frames"] > 0)
    return driver


# ---------------------------------------------------------------------------------------------- tests
def test_page_loads_the_example_scene_without_console_errors(page, client):
    example = json.loads(EXAMPLE.read_text())
    st = state(page)
    town = client.get("/maps/carla_Town03").json()
    assert st["mapId"] == "carla_Town03" and st["lanesDrawn"] == town["num_lanes"]
    assert st["numAgents"] == len(example["agents"]) and st["goal"] == example["goal"]
    assert st["message"] is None and st["numCandidates"] == 0
    assert st["model"]["version"] == client.get("/model").json()["version"]
    img = screenshot(page)
    colors = plan_colors()
    assert color_mask(img, colors["av"]).sum() > 50, "no AV box on the page"
    assert color_mask(img, colors["map"]["lane_face"]).sum() > 10_000, "no lanes on the page"
    assert color_mask(img, colors["agents"]["vehicle"]).sum() > 50, "no agent boxes on the page"
    # Zoomed out (the wheel), the traffic lights show in their request states; zoomed back in after.
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.actions.wheel_input import ScrollOrigin

    canvas = ScrollOrigin.from_element(page.find_element("id", "map"))
    scale = page.execute_script("return window.viewerDebug.view.scale")
    ActionChains(page).scroll_from_origin(canvas, 0, 1000).perform()
    wait_for(page, "zoomed out", lambda s: page.execute_script("return window.viewerDebug.view.scale") < scale / 3)
    img = screenshot(page)
    shown = {state: int(color_mask(img, colors["lights"][state]).sum()) for state in ("red", "yellow", "green")}
    states = set(example["traffic_lights"].values())
    assert all(shown[s] > 10 for s in states & set(shown)), shown
    ActionChains(page).scroll_from_origin(canvas, 0, -1000).perform()
    wait_for(page, "zoomed back", lambda s: abs(page.execute_script("return window.viewerDebug.view.scale") - scale)
             < 1e-3 * scale)
    assert console_errors(page) == []


def test_plan_sends_a_request_and_shows_the_same_candidates_as_the_json(page, client):
    before = plan_posts(client)
    page.find_element("id", "plan").click()
    st = wait_for(page, "the plan", lambda s: s["planResponses"] >= 1 or s["message"] is not None)
    assert st["message"] is None and st["lastStatus"] == 200
    assert plan_posts(client) == before + 1, "the page's Plan did not reach POST /plan"
    body = json.loads(st["lastRequestBody"])
    assert body["options"]["num_samples"] == 32 and body["goal"] == json.loads(EXAMPLE.read_text())["goal"]
    answer = client.post("/plan", json=body).json()          # same request, same seed: the same candidates
    sampled = [c for c in answer["candidates"] if not c["fallback"]]
    assert st["numCandidates"] == len(sampled) == 32
    assert st["counts"] == status_counts(answer["candidates"])
    assert st["counts"]["valid"] == st["numValid"] == answer["num_valid"]
    assert st["selectedIndex"] == answer["selected_index"] and st["fallback"] == answer["fallback"]
    for status, n in st["counts"].items():                   # the side panel says the same
        assert page.find_element("id", f"count-{status}").text == str(n)
    rows = page.find_elements("css selector", "#cand-table tr")[1:]          # after the header
    labels = plan_colors()["status_labels"]
    assert [r.find_elements("tag name", "td")[1].text.strip() for r in rows] == [
        labels[candidate_status(c)] for c in answer["candidates"]]
    timings = page.find_element("id", "timings").text
    assert "rollout" in timings and "total" in timings
    assert answer["model"]["version"] in page.find_element("id", "model-info").text
    img = screenshot(page)
    colors = plan_colors()
    for status, n in st["counts"].items():
        if n >= 2:                                            # one may be the selected plan, drawn over
            assert color_mask(img, colors["status"][status]).sum() > 20, f"no {status} candidate drawn"
    assert console_errors(page) == []
    PLANNED.update(request=body, answer=answer)


def set_option(page, name: str, value) -> None:
    field = page.find_element("id", f"opt-{name}")
    field.clear()
    field.send_keys(str(value))


def replan(page) -> dict:
    n = state(page)["planResponses"]
    page.find_element("id", "plan").click()
    return wait_for(page, "the plan", lambda s: s["planResponses"] > n or s["message"] is not None)


def test_clicking_a_candidate_shows_its_checks(page):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.support.ui import Select

    from tests.test_service import _wall_in_front

    # a scene where candidates must fail whatever the policy: the example with a wall of cars across the lane
    # ahead, planned by the hybrid planner (the learned samples and the rule proposals, diverse in speed and
    # offset, so the pointer can pick another candidate); the shipped policy passes every check on the plain
    # example for every seed tried
    wall, ids = _wall_in_front(json.loads(EXAMPLE.read_text()))
    paste(page, json.dumps(wall))
    wait_for(page, "the pasted scene", lambda s: s["numAgents"] == len(ids) and s["status"].endswith("(pasted JSON)"))
    Select(page.find_element("id", "opt-planner")).select_by_value("hybrid")
    assert replan(page)["message"] is None
    cands = page.execute_script("return window.viewerDebug.response.candidates")
    invalid = [i for i, c in enumerate(cands) if not c["valid"] and not c["fallback"]]
    assert invalid, "no plan of the example has an invalid candidate to inspect"
    i = invalid[0]
    page.find_elements("css selector", "#cand-table tr")[i + 1].click()
    wait_for(page, "the inspected candidate", lambda s: s["inspected"] == i)
    details = page.find_element("id", "details").text
    assert "FAIL" in details and "[pinned]" in details
    for kind in CHECK_KINDS:
        check = cands[i]["checks"][kind]
        if not check["ok"]:
            assert f"{check['first_failure_s']:.2f} s" in details, (kind, details)
    if os.environ.get("PLANNER_VIEWER_SCREENSHOT"):           # the plan, one invalid candidate inspected
        screenshot(page)
        page.save_screenshot(os.environ["PLANNER_VIEWER_SCREENSHOT"])
    # On the map: a click at the end of another candidate picks a candidate that passes within a few pixels.
    # The other one: the sample whose end lies farthest (on screen) from the inspected one's path, so the
    # pointer meets a different candidate however alike the samples are.
    canvas = page.find_element("id", "map")
    end = page.execute_script(
        "const cs = window.viewerDebug.response.candidates, v = window.viewerDebug.view, i = arguments[0];"
        "const path = cs[i].trajectory.x.map((x, k) => v.toScreen(x, cs[i].trajectory.y[k]));"
        "let best = null, far = -1;"
        "for (const k of arguments[1]) { if (k === i) continue;"
        " const e = v.toScreen(cs[k].trajectory.x.at(-1), cs[k].trajectory.y.at(-1));"
        " const d = Math.min(...path.map(p => Math.hypot(p[0] - e[0], p[1] - e[1])));"
        " if (d > far) { far = d; best = e; } }"
        "return best;", i, invalid)
    size = canvas.size
    ActionChains(page).move_to_element_with_offset(canvas, int(end[0] - size["width"] / 2),
                                                   int(end[1] - size["height"] / 2)).perform()
    st = wait_for(page, "a candidate under the pointer", lambda s: s["hovered"] is not None)
    hovered = cands[st["hovered"]]
    shown = "fallback" if hovered["fallback"] else f"rank {hovered['rank']}"    # the pointer may meet the stop
    assert shown in page.find_element("id", "details").text                         # hover shows, click pins
    ActionChains(page).click().perform()
    st = wait_for(page, "a candidate picked on the map", lambda s: s["inspected"] not in (None, i))
    gap_px = page.execute_script(
        "const c = window.viewerDebug.response.candidates[arguments[0]].trajectory, v = window.viewerDebug.view;"
        "return Math.min(...c.x.map((x, k) => { const p = v.toScreen(x, c.y[k]);"
        " return Math.hypot(p[0] - arguments[1][0], p[1] - arguments[1][1]); }));", st["inspected"], end)
    assert gap_px < 8.0
    page.find_element("id", "load-example").click()
    wait_for(page, "the example again", lambda s: s["message"] is None and s["numCandidates"] == 0)
    Select(page.find_element("id", "opt-planner")).select_by_value("learned")
    assert replan(page)["message"] is None                   # the next tests see the example's default plan


def test_time_slider_plays_the_plan(page):
    from selenium.webdriver.common.keys import Keys

    slider = page.find_element("id", "time")
    slider.click()
    slider.send_keys(Keys.END)
    st = wait_for(page, "the slider at the horizon", lambda s: s["timeStep"] == 90)
    assert page.find_element("id", "time-label").text == "t = 6.00 s" and st["timeStep"] == 90
    slider.send_keys(Keys.HOME)
    wait_for(page, "the slider back at 0", lambda s: s["timeStep"] == 0)
    page.find_element("id", "play").click()
    wait_for(page, "playing", lambda s: s["timeStep"] > 3, timeout_s=10)
    page.find_element("id", "play").click()
    assert state(page)["message"] is None, state(page)["message"]


def test_click_sets_the_goal_for_the_next_plan(page, client):
    canvas = page.find_element("id", "map")
    goal = json.loads(EXAMPLE.read_text())["goal"]
    # The example's goal is off screen; a point on the route ahead of the AV is in view.
    target = page.execute_script(
        "const p = window.viewerDebug.response.route.polyline; return p[Math.floor(p.length / 4)];")
    sx, sy = page.execute_script("return window.viewerDebug.view.toScreen(arguments[0], arguments[1])", *target)
    scale = page.execute_script("return window.viewerDebug.view.scale")
    page.find_element("id", "set-goal").click()
    size = canvas.size
    from selenium.webdriver.common.action_chains import ActionChains

    ActionChains(page).move_to_element_with_offset(canvas, int(sx - size["width"] / 2),
                                                   int(sy - size["height"] / 2)).click().perform()
    st = wait_for(page, "the new goal", lambda s: s["goal"] != goal)
    assert abs(st["goal"]["x"] - target[0]) < 2 / scale and abs(st["goal"]["y"] - target[1]) < 2 / scale
    n = st["planResponses"]
    page.find_element("id", "plan").click()
    st = wait_for(page, "the plan to the new goal", lambda s: s["planResponses"] > n or s["message"] is not None)
    assert st["message"] is None, st["message"]
    assert json.loads(st["lastRequestBody"])["goal"] == st["goal"]
    assert st["numCandidates"] == 32


def test_shift_click_picks_the_lane_there_as_goal(page):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys

    route = page.execute_script("return window.viewerDebug.response.route")
    start = route["polyline"][0]                               # 10 m along the route: in view
    target = next(p for p in route["polyline"] if np.hypot(p[0] - start[0], p[1] - start[1]) > 10.0)
    sx, sy = page.execute_script("return window.viewerDebug.view.toScreen(arguments[0], arguments[1])", *target)
    canvas = page.find_element("id", "map")
    size = canvas.size
    page.find_element("id", "set-goal").click()
    (ActionChains(page).move_to_element_with_offset(canvas, int(sx - size["width"] / 2), int(sy - size["height"] / 2))
     .key_down(Keys.SHIFT).click().key_up(Keys.SHIFT).perform())
    st = wait_for(page, "a lane goal", lambda s: "lane_id" in (s["goal"] or {}))
    assert st["goal"]["lane_id"] in {*route["lane_ids"], *route["road_lane_ids"]}


def test_a_422_is_shown_as_a_message_not_a_blank_page(page):
    page.get_log("browser")                                   # drop what came before
    field = page.find_element("id", "opt-samples")
    field.clear()
    field.send_keys("100000")
    page.find_element("id", "plan").click()
    st = wait_for(page, "the error message", lambda s: s["lastStatus"] == 422 and s["message"] is not None)
    msg = page.find_element("id", "message")
    assert msg.is_displayed() and "error" in msg.get_attribute("class")
    assert "422" in msg.text and "num_samples" in msg.text, msg.text
    assert st["message"]["kind"] == "error" and st["ready"] and st["numCandidates"] == 0
    assert page.find_element("id", "map").is_displayed() and "Plan viewer" in page.find_element("tag name", "body").text
    # The only console entry is the browser's own line about the refused request.
    errors = console_errors(page)
    assert all("/plan" in e["message"] and "422" in e["message"] for e in errors), errors
    field.clear()
    field.send_keys("32")


def paste(page, text: str) -> None:
    """The Paste JSON dialog, filled with ``text`` and loaded."""
    page.find_element("id", "paste-open").click()
    page.execute_script("document.getElementById('paste-text').value = arguments[0]", text)
    page.find_element("id", "paste-load").click()


def test_pasted_requests_that_are_wrong_are_messages(page):
    def paste_error(text: str) -> dict:
        before = state(page)["message"]
        paste(page, text)
        return wait_for(page, "a new message", lambda s: s["message"] is not None and s["message"] != before)

    assert "not JSON" in paste_error("{ nope")["message"]["text"]
    body = json.loads(EXAMPLE.read_text())
    body["agents"][0]["history"]["y"] = body["agents"][0]["history"]["y"][:-1]
    assert "agents[0].history.y" in paste_error(json.dumps(body))["message"]["text"]
    body = json.loads(EXAMPLE.read_text())
    body["map_id"] = "carla_Town99"
    st = paste_error(json.dumps(body))
    assert "404" in st["message"]["text"] and "carla_Town99" in st["message"]["text"]
    assert st["mapId"] == "carla_Town03"                       # the scene shown before is still there
    errors = console_errors(page)
    assert all("carla_Town99" in e["message"] and "404" in e["message"] for e in errors), errors
    page.find_element("id", "load-example").click()
    wait_for(page, "the example again", lambda s: s["message"] is None and s["numCandidates"] == 0)


def test_a_wall_ahead_shows_collisions_the_agent_hit_and_the_flagged_fallback(page):
    from tests.test_service import _wall_in_front

    page.get_log("browser")                                   # drop what came before
    wall, ids = _wall_in_front(json.loads(EXAMPLE.read_text()))
    paste(page, json.dumps(wall))
    wait_for(page, "the pasted scene", lambda s: s["numAgents"] == len(ids) and s["status"].endswith("(pasted JSON)"))
    n = state(page)["planResponses"]
    page.find_element("id", "plan").click()
    st = wait_for(page, "the plan", lambda s: s["planResponses"] > n or s["message"] is not None)
    assert st["message"] is None and st["fallback"] and st["numValid"] == 0
    assert st["counts"]["collision"] == st["numCandidates"] == 32 and st["counts"]["valid"] == 0
    assert "FALLBACK selected" in page.find_element("id", "summary").text
    cands = page.execute_script("return window.viewerDebug.response.candidates")
    assert cands[st["selectedIndex"]]["fallback"]
    img = screenshot(page)
    assert color_mask(img, plan_colors()["fallback"]).sum() > 20, "the fallback is not drawn in its colour"
    i = next(k for k, c in enumerate(cands) if not c["fallback"])
    page.find_elements("css selector", "#cand-table tr")[i + 1].click()
    wait_for(page, "the colliding candidate", lambda s: s["inspected"] == i)
    hit = cands[i]["checks"]["collision"]["agent_id"]
    assert hit in ids and f"agent {hit}" in page.find_element("id", "details").text
    assert console_errors(page) == []


def test_alternatives_are_drawn_and_counted(page, client):
    """The README's Town03 route (start -76.3,-169.5 heading 1.86 -> goal 86.1,164.8) has alternatives."""
    body = {"map_id": "carla_Town03", "goal": {"x": 86.1, "y": 164.8}, "options": {"alternatives": 3},
            "ego": {"history": {"x": [-76.3], "y": [-169.5], "heading": [1.86], "speed_mps": [5.0]}}}
    paste(page, json.dumps(body))
    wait_for(page, "the pasted scene", lambda s: s["numAgents"] == 0 and s["numCandidates"] == 0)
    n = state(page)["planResponses"]
    page.find_element("id", "plan").click()
    st = wait_for(page, "the plan", lambda s: s["planResponses"] > n or s["message"] is not None)
    assert st["message"] is None, st["message"]
    answer = client.post("/plan", json=json.loads(st["lastRequestBody"])).json()
    assert st["numAlternatives"] == len(answer["alternatives"]) >= 1
    assert f"{len(answer['alternatives'])} alternative(s)" in page.find_element("id", "summary").text
    assert console_errors(page) == []


def test_static_files_and_their_404(client):
    r = client.get("/viewer")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert client.get("/viewer/viewer.js").headers["content-type"].startswith("text/javascript")
    assert client.get("/viewer/colors.json").json() == plan_colors()
    assert client.get("/viewer/example.json").json() == json.loads(EXAMPLE.read_text())
    r = client.get("/viewer/../main.py")
    assert r.status_code == 404
    err = client.get("/viewer/secrets.txt")
    assert err.status_code == 404 and err.json()["error"]["code"] == "not_found"
    assert "/viewer" not in client.get("/openapi.json").json()["paths"]


def test_render_plan_cli_on_the_services_answer(tmp_path, client):
    """``planner render-plan`` on the request the page sent and the service's answer (or, run alone, on the
    example request and its answer from the same service)."""
    both = PLANNED
    if not both:
        body = json.loads(EXAMPLE.read_text())
        both = {"request": body, "answer": client.post("/plan", json=body).json()}
    (tmp_path / "r.json").write_text(json.dumps(both["request"]))
    (tmp_path / "p.json").write_text(json.dumps(both["answer"]))
    out = tmp_path / "plan.png"
    cmd = [sys.executable, "-m", "cli.main", "render-plan", "--request", str(tmp_path / "r.json"),
           "--response", str(tmp_path / "p.json"), "--out", str(out)]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    img = read_png(out)
    colors = plan_colors()
    counts = status_counts(both["answer"]["candidates"])
    for status in ("valid", *CHECK_KINDS):
        if counts[status] >= 2:
            assert color_mask(img, colors["status"][status]).sum() > 20, status
    assert color_mask(img, colors["av"]).sum() > 50
    # An error answer is refused with a message, exit code 2.
    (tmp_path / "e.json").write_text(json.dumps({"error": {"code": "validation_error", "message": "x"}}))
    bad = subprocess.run([*cmd[:7], str(tmp_path / "e.json"), "--out", str(out)], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert bad.returncode == 2 and "error answer" in bad.stderr
