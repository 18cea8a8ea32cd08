"""The service refuses to start, with a clear message and a non-zero exit code, on a bad model, bad
settings or a map that cannot be loaded (real uvicorn processes)."""

from __future__ import annotations

import json
import shutil
import time

import httpx
import pytest

from tests.test_service import ROOT, Server

MODEL = ROOT / "models" / "default"


def refused(env: dict[str, str], *needles: str, maps: str | None = "carla_Town03", exit_code: int | None = 3) -> str:
    """Start a server that must refuse: it exits (``exit_code``; None: any non-zero) saying ``needles``."""
    srv = Server(env, maps=maps)
    try:
        code = srv.wait_exit()
        out = srv.output()
    finally:
        srv.stop()
    assert code != 0 if exit_code is None else code == exit_code, out
    for needle in needles:
        assert needle in out, f"{needle!r} not in the server's output:\n{out}"
    return out


@pytest.fixture
def model_copy(tmp_path):
    dst = tmp_path / "model"
    shutil.copytree(MODEL, dst)
    return dst


def test_corrupt_model_file(model_copy):
    path = model_copy / "model.onnx"
    data = bytearray(path.read_bytes())
    for i in range(1000, 1010):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    refused({"PLANNER_MODEL_DIR": str(model_copy)}, "refusing to start", "sha256", str(path))


def test_missing_model_file(model_copy):
    (model_copy / "model.onnx").unlink()
    refused({"PLANNER_MODEL_DIR": str(model_copy)}, "refusing to start", "missing")


def test_manifest_io_spec_mismatch(model_copy):
    path = model_copy / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["inputs"][0]["shape"] = [12, 7]           # the model's ego history is (11, 7)
    path.write_text(json.dumps(manifest))
    refused({"PLANNER_MODEL_DIR": str(model_copy)}, "refusing to start", "inputs", "ego")


def test_settings_over_the_model_limits():
    limit = json.loads((MODEL / "manifest.json").read_text())["limits"]["max_samples"]
    refused({"PLANNER_MAX_SAMPLES": str(limit + 1)}, "refusing to start", "PLANNER_MAX_SAMPLES",
            f"limit of {limit} samples")


def test_invalid_settings_are_named():
    # pydantic-settings rejects them when the app is imported: uvicorn exits non-zero with the error
    refused({"PLANNER_MAX_SAMPLES": "lots"}, "max_samples", exit_code=None)
    refused({"PLANNER_MAPS": "carla_Town99"}, "unknown map ids", "carla_Town99", exit_code=None)


def test_map_missing_from_the_cache(tmp_path):
    refused({"PLANNER_MAP_CACHE": str(tmp_path)}, "refusing to start", "not in the cache", "planner maps fetch")
    # by default every fetched town is served; none fetched is a refusal too
    refused({"PLANNER_MAP_CACHE": str(tmp_path)}, "refusing to start", "no map is in the cache", maps=None)


@pytest.mark.maps
def test_map_that_fails_to_load_stops_the_process(tmp_path):
    # The cache has the files, so the foreground check passes; the background load then fails: the process
    # must exit non-zero (not linger as a live but never-ready service).
    from core.maps.fetch import default_cache_dir

    town = tmp_path / "carla_Town02"
    shutil.copytree(default_cache_dir() / "carla_Town02", town)
    osm = town / "carla_Town02.osm"
    osm.write_bytes(osm.read_bytes()[:5000])
    srv = Server({"PLANNER_MAP_CACHE": str(tmp_path)}, maps="carla_Town02")
    try:
        code = srv.wait_exit()
        out = srv.output()
    finally:
        srv.stop()
    assert code == 3, out
    assert "refusing to start" in out


@pytest.mark.maps
def test_healthz_answers_while_loading():
    srv = Server({}, maps="carla_Town03")
    body = json.loads((ROOT / "examples" / "plan_request.json").read_text())
    statuses, plans_refused = [], 0
    try:
        with httpx.Client(timeout=5.0) as client:
            # bounded by time, not by a count of polls: a fast poll loop used to give up before a slow load ended
            deadline = time.monotonic() + 600.0
            while time.monotonic() < deadline:
                if srv.proc.poll() is not None:
                    pytest.fail(f"server exited with {srv.proc.returncode}:\n{srv.output()}")
                try:
                    h = client.get(srv.url + "/healthz")
                    r = client.get(srv.url + "/readyz")
                except httpx.TransportError:
                    time.sleep(0.05)
                    continue
                statuses.append((h.status_code, r.status_code))
                if r.status_code == 200:
                    break
                err = r.json()["error"]
                assert err["code"] == "not_ready"
                assert "loading" in err["message"] or "warming" in err["message"]
                # endpoints that need the maps say so instead of failing (when /readyz is still 503 after
                # the answer, the plan was asked before the service was ready)
                p = client.post(srv.url + "/plan", json=body)
                if client.get(srv.url + "/readyz").status_code == 503:
                    assert p.status_code == 503 and p.json()["error"]["code"] == "not_ready"
                    plans_refused += 1
                time.sleep(0.02)
        assert (200, 503) in statuses and statuses[-1] == (200, 200) and plans_refused >= 1
    finally:
        srv.stop()
