"""The published OpenAPI contract under fuzzing: ``schemathesis run --checks all`` against a real uvicorn.

All four phases (examples, coverage, fuzzing, stateful) against a service with two models, every built-in
check plus ours (``tests/contract/hooks.py``), ``CONTRACT_EXAMPLES`` examples per operation, a fixed seed;
the run must end with 0 failures and 0 errors. The one setting that departs from schemathesis' defaults, and why, is in
``tests/contract/schemathesis.toml``. The same run by hand:

    schemathesis --config-file tests/contract/schemathesis.toml run http://127.0.0.1:8000/openapi.json \\
        --checks all --max-examples 100 --seed 1

A second, short run with access control on (keys, quota) checks the auth-specific checks (``ignored_auth``)
and that 401/403/429 are documented wherever they can be answered.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_service import ROOT, TEST_LIMITS, Server

pytestmark = [pytest.mark.maps, pytest.mark.slow, pytest.mark.timeout(1800)]

CONTRACT_EXAMPLES = int(os.environ.get("PLANNER_CONTRACT_EXAMPLES", "100"))
CONTRACT_AUTH_EXAMPLES = 10
CONFIG = ROOT / "tests" / "contract" / "schemathesis.toml"
# Small plans: the fuzzer sends hundreds of schema-valid bodies, and a 64-sample, 9 s rollout costs ~0.5 s of
# CPU each; the contract (its structure, types and every bound) is the same at any limits.
CONTRACT_LIMITS = {**TEST_LIMITS, "PLANNER_MAX_SAMPLES": "8", "PLANNER_MAX_HORIZON_S": "2",
                   "PLANNER_MAX_AGENTS": "8"}


def run_schemathesis(url: str, tmp: Path, *extra: str, max_examples: int = CONTRACT_EXAMPLES,
                     timeout_s: float = 1700) -> tuple[dict, str]:
    """(the JSON run report, the console output) of one schemathesis run."""
    exe = Path(sys.executable).with_name("schemathesis")
    report = tmp / "report.json"
    cmd = [str(exe), "--no-color", "--config-file", str(CONFIG), "run", f"{url}/openapi.json", "--checks", "all",
           "--phases", "examples,coverage,fuzzing,stateful", "--max-examples", str(max_examples), "--seed", "1",
           "--workers", "1", "--request-timeout", "60", "--report", "json", "--report-json-path", str(report),
           *extra]
    # cwd: schemathesis keeps its cache in the working directory
    proc = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, timeout=timeout_s,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    out = proc.stdout + proc.stderr
    assert report.exists(), f"schemathesis wrote no report (exit {proc.returncode}):\n{out[-4000:]}"
    return json.loads(report.read_text()), out


def assert_clean(report: dict, out: str, examples: int = CONTRACT_EXAMPLES) -> None:
    """0 failures, 0 errors, every phase run and passed, every operation tested."""
    tail = out[out.rfind("SUMMARY"):] if "SUMMARY" in out else out[-3000:]
    assert report["complete"] and report["exit_code"] == 0, tail
    assert report["failures"] == [] and report["errors"] == [], (report["failures"], report["errors"], tail)
    assert {k: v["status"] for k, v in report["phases"].items()} == dict.fromkeys(
        ("examples", "coverage", "fuzzing", "stateful"), "success"), report["phases"]
    ops = report["operations"]
    assert ops["tested"] == ops["selected"] == ops["total"] and ops["errored"] == 0, ops
    assert report["test_cases"]["generated"] >= examples * ops["total"], report["test_cases"]


def test_schemathesis_all_checks_zero_failures(tmp_path):
    # two models (PLANNER_MODELS; the contract is the same for any model, so two copies of the default do):
    # GET /models lists several and options.model selects among them or answers 404 unknown_model
    repo = tmp_path / "models"
    for name in ("default", "second"):
        shutil.copytree(ROOT / "models" / "default", repo / name)
    srv = Server({**CONTRACT_LIMITS, "PLANNER_MODELS": str(repo)}, maps="carla_Town03")
    try:
        srv.wait_ready()
        report, out = run_schemathesis(srv.url, tmp_path)
        assert_clean(report, out)
        assert "Traceback" not in srv.output(), srv.output()[-3000:]
    finally:
        srv.stop()


def test_schemathesis_with_access_control_on(tmp_path):
    """Keys on: the contract documents them (securitySchemes), ``ignored_auth`` re-sends requests without
    the key and expects 401, and 401/403 are documented wherever they are answered. Fewer examples: the
    operations and their bodies are those of the run above."""
    import uuid

    from service.api.access import hash_key

    key = uuid.uuid4().hex
    srv = Server({**CONTRACT_LIMITS, "PLANNER_API_KEYS": f"ci:{hash_key(key)}"}, maps="carla_Town03")
    try:
        srv.wait_ready()
        report, out = run_schemathesis(srv.url, tmp_path, "--header", f"X-API-Key: {key}",
                                       max_examples=CONTRACT_AUTH_EXAMPLES)
        assert_clean(report, out, CONTRACT_AUTH_EXAMPLES)
        assert "Traceback" not in srv.output(), srv.output()[-3000:]
    finally:
        srv.stop()
