"""Several models in one service (``PLANNER_MODELS``), over real HTTP: one ``planner serve --models`` process
with two real, different models -- a copy of models/default and a fresh ``planner export`` of
runs/mgail_bc_route -- on Town03. Selection by ``options.model``, the default, ``GET /models``, the unknown
name's 404, the model named in every answer, the metrics' and access log's model label, ``planner loadtest``
comparing the two models of this one service, and the refusals at start-up."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx
import pytest

from tests import test_loadtest
from tests.test_service import EXAMPLE, ROOT, TEST_LIMITS, running
from tests.test_service_startup import refused

pytestmark = [pytest.mark.maps, pytest.mark.slow]

DEFAULT = ROOT / "models" / "default"
SECOND_RUN = ROOT / "runs" / "mgail_bc_route"          # not the run models/default was exported from
NAMES = ["bc_route", "default"]                         # serving order: by name


def export(run: Path, out: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "cli.main", "export", "--checkpoint", str(run), "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]


@pytest.fixture(scope="module")
def repo(tmp_path_factory) -> Path:
    """A model repository: default/ (models/default, copied) and bc_route/ (planner export of another run)."""
    root = tmp_path_factory.mktemp("model_repo")
    shutil.copytree(DEFAULT, root / "default")
    export(SECOND_RUN, root / "bc_route")
    (root / "README.txt").write_text("plain files are not models")      # ignored, as are hidden entries
    return root


@pytest.fixture(scope="module")
def server(repo):
    env = {**TEST_LIMITS, "PLANNER_LOG_FORMAT": "json", "PLANNER_MODEL_DIR": "/nonexistent/not/read"}
    with running(env, maps=None, argv=["cli.main", "serve", "--host", "127.0.0.1", "--port", "{port}", "--maps",
                                       "carla_Town03", "--models", str(repo), "--default-model", "default"]) as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=60.0) as c:
        yield c


def manifest(repo: Path, name: str) -> dict:
    return json.loads((repo / name / "manifest.json").read_text())


def plan(client: httpx.Client, model: str | None = None, **options) -> httpx.Response:
    body = json.loads(EXAMPLE.read_text())
    body["options"].update(num_samples=8, horizon_s=3.0, seed=5, **options)
    if model is not None:
        body["options"]["model"] = model
    return client.post("/plan", json=body)


def trajectories(answer: dict) -> list[list[float]]:
    return [c["trajectory"]["x"] + c["trajectory"]["y"] for c in answer["candidates"]]


# ---------------------------------------------------------------------------------------------- listing
def test_models_lists_every_model_with_its_manifest(client, repo):
    r = client.get("/models")
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["default"] == "default" and [m["id"] for m in out["models"]] == NAMES
    for m in out["models"]:
        on_disk = manifest(repo, m["id"])
        assert m["manifest"] == on_disk
        assert (m["name"], m["version"], m["sha256"]) == (on_disk["name"], on_disk["version"], on_disk["sha256"])
        assert m["default"] == (m["id"] == "default")
    assert manifest(repo, "bc_route")["sha256"] != manifest(repo, "default")["sha256"]     # two different models


def test_model_and_readyz_name_the_default(client, repo):
    assert client.get("/model").json() == manifest(repo, "default")
    ready = client.get("/readyz").json()
    assert ready["models"] == NAMES and ready["model"]["sha256"] == manifest(repo, "default")["sha256"]


# ---------------------------------------------------------------------------------------------- selection
def test_options_model_picks_the_model_and_the_answer_names_it(client, repo):
    answers = {}
    for name in (None, "default", "bc_route"):
        r = plan(client, name)
        assert r.status_code == 200, r.text
        answers[name] = r.json()
    for name, want in ((None, "default"), ("default", "default"), ("bc_route", "bc_route")):
        m = manifest(repo, want)
        assert answers[name]["model"] == {"id": want, "name": m["name"], "version": m["version"],
                                          "sha256": m["sha256"]}
    # no options.model is the default model: the same seed, the same candidates
    assert trajectories(answers[None]) == trajectories(answers["default"])
    # the other model samples other trajectories from the same seed and scene
    assert trajectories(answers["bc_route"]) != trajectories(answers["default"])
    # ... reproducibly (the same runtime each time, not whichever was used last)
    again = plan(client, "bc_route").json()
    assert trajectories(again) == trajectories(answers["bc_route"])


def test_unknown_model_is_404_listing_the_served_names(client):
    r = plan(client, "no_such_model")
    assert r.status_code == 404, r.text
    err = r.json()["error"]
    assert err["code"] == "unknown_model"
    assert "'no_such_model'" in err["message"] and all(n in err["message"] for n in NAMES)
    assert err["details"] == [{"loc": "options.model", "available": NAMES, "default": "default"}]
    # a name no directory could have is a schema violation, as the OpenAPI pattern says
    r = plan(client, "../default")
    assert r.status_code == 422 and r.json()["error"]["code"] == "validation_error"
    assert r.json()["error"]["details"][0]["loc"] == "options.model"
    spec = client.get("/openapi.json").json()
    assert "model" in spec["components"]["schemas"]["PlanOptions"]["properties"]
    assert "/models" in spec["paths"] and "404" in spec["paths"]["/plan"]["post"]["responses"]


# ---------------------------------------------------------------------------------------------- operations
def _sample(text: str, name: str, **labels: str) -> float:
    """The value of the series ``name`` whose labels include ``labels`` (0 when absent)."""
    for line in text.splitlines():
        if line.startswith(name + "{") or line.startswith(name + " "):
            have = line[len(name):].split(" ")[0]
            if all(f'{k}="{v}"' in have for k, v in labels.items()):
                return float(line.rsplit(" ", 1)[1])
    return 0.0


def test_metrics_and_access_log_carry_the_model(server, client):
    before = client.get("/metrics").text
    rid = "models-" + uuid.uuid4().hex[:8]
    r = client.post("/plan", json={**json.loads(EXAMPLE.read_text()),
                                   "options": {"model": "bc_route", "planner": "learned", "num_samples": 4,
                                               "horizon_s": 2.0}},
                    headers={"X-Request-ID": rid})
    assert r.status_code == 200, r.text
    text = client.get("/metrics").text
    for name, labels in (("planner_plan_seconds_count", {}), ("planner_plan_candidates_count", {}),
                         ("planner_plan_valid_fraction_count", {}),
                         ("planner_plan_stage_seconds_count", {"stage": "rollout"})):
        got = _sample(text, name, model="bc_route", **labels)
        assert got == _sample(before, name, model="bc_route", **labels) + 1, name
    time.sleep(0.2)
    (line,) = [json.loads(x) for x in server.output().splitlines()
               if x.startswith("{") and json.loads(x).get("request_id") == rid]
    assert line["model"] == "bc_route" and line["model_version"] == r.json()["model"]["version"]
    assert "PLANNER_MODEL_DIR" not in server.output()     # planner serve --models drops the variable


# ---------------------------------------------------------------------------------------------- loadtest
dataset = test_loadtest.dataset      # three short Town03 episodes (a few seconds), module-scoped here too


def test_loadtest_compares_two_models_of_one_service(server, client, repo, dataset, tmp_path):
    out = tmp_path / "lt"
    proc = subprocess.run([sys.executable, "-m", "cli", "loadtest", "--url", server.url, "--compare-model", "bc_route",
                           "--planner", "learned",
                           "--data", str(dataset), "--limit", "2", "--duration", "2", "--num-samples", "4",
                           "--horizon", "2", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(out.with_suffix(".json").read_text())
    first, second = report["services"]
    assert first["url"] == second["url"] == server.url
    assert (first["requested_model"], second["requested_model"]) == (None, "bc_route")
    for sv, name in ((first, "default"), (second, "bc_route")):
        m = manifest(repo, name)
        assert sv["model"]["id"] == name and sv["model"]["sha256"] == m["sha256"]
        # every request answered, by the model asked for (a wrong one would count as "wrong_model")
        assert sv["load"]["ok"] == sv["load"]["requests"] > 0 and sv["load"]["errors"] == {}
    assert report["settings"]["targets"] == [{"url": server.url, "model": None},
                                             {"url": server.url, "model": "bc_route"}]
    assert report["paired"]["snapshots"] == 2
    md = out.with_suffix(".md").read_text()
    assert "| 1: default | 2: bc_route |" in md and "`options.model = bc_route`" in md
    # the same target twice is a usage error; a model the service lacks is an error for every request
    same = subprocess.run([sys.executable, "-m", "cli", "loadtest", "--url", server.url, "--model", "default",
                           "--compare-model", "default", "--data", str(dataset), "--out", str(tmp_path / "x")],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert same.returncode == 2 and "same service and model" in same.stderr
    from service import loadtest as lt

    res = lt.run_load(server.url, lt.load_snapshots(dataset, limit=1, num_samples=4, horizon_s=1.0), duration_s=0.5,
                      model="nope")
    assert "not served" in res.model["error"] and set(lt.load_summary(res)["errors"]) == {"404"}


# ---------------------------------------------------------------------------------------------- start-up
def test_the_first_by_name_is_the_default_without_a_setting(repo):
    from service.core.config import Settings
    from service.core.models import load_models

    served = load_models(Settings(models=repo, max_samples=64, max_horizon_s=9.0))
    assert served.names == NAMES and served.default == "bc_route"
    assert served.get(None) == ("bc_route", served.runtimes["bc_route"]) and served.get("nope") is None
    one = load_models(Settings(model_dir=repo / "default"))        # the single-model setting: its directory's name
    assert one.names == ["default"] and one.default == "default"


def test_a_bad_model_in_the_repository_refuses_the_start(repo, tmp_path):
    bad = tmp_path / "bad_repo"
    shutil.copytree(repo / "default", bad / "a_good")
    shutil.copytree(repo / "default", bad / "b_corrupt")
    onnx = bad / "b_corrupt" / "model.onnx"
    data = bytearray(onnx.read_bytes())
    data[1000] ^= 0xFF
    onnx.write_bytes(bytes(data))
    refused({"PLANNER_MODELS": str(bad)}, "refusing to start", "model 'b_corrupt'", "sha256")
    shutil.rmtree(bad / "b_corrupt")
    (bad / "not_a_model").mkdir()
    refused({"PLANNER_MODELS": str(bad)}, "refusing to start", "not_a_model/ is not a model directory")
    (bad / "not_a_model").rmdir()
    refused({"PLANNER_MODELS": str(bad), "PLANNER_DEFAULT_MODEL": "other"}, "refusing to start",
            "PLANNER_DEFAULT_MODEL='other' is not a served model", "a_good")
    refused({"PLANNER_MODELS": str(tmp_path / "empty_missing")}, "refusing to start", "not a directory")
