"""``planner drive-report``: every way to drive the AV on the same segments, in one table
(``reports/served_drive``): Playback, the raw learned policy (the run the served model was exported from,
torch, no verification), the rule planner in process (``planner eval --policy rule``) and the AV driven
through ``POST /plan`` with each ``options.planner`` (``planner eval --policy service``).

Without ``--url`` it starts the service itself (``uvicorn service.main:app``, ``--model``, the maps of the
drawn segments, one ONNX thread) and stops it at the end, so one command regenerates the report, e.g.
after ``models/default`` is replaced.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shlex
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

from core.errors import PlannerError

ROOT = Path(__file__).resolve().parents[1]
PLANNERS = ("learned", "rule", "hybrid")


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=Path, metavar="DIR", help="dataset root (planner gen-data)")
    p.add_argument("--test-set", default="unbiased", choices=("unbiased", "route_generalization", "interactive",
                                                             "unseen_town"), help="default unbiased")
    p.add_argument("--limit", type=int, default=500, metavar="N", help="segments (seeded draw; default 500)")
    p.add_argument("--seed", type=int, default=0, help="seed of the draw and of the sampling (default 0)")
    p.add_argument("--model", type=Path, default=ROOT / "models" / "default", metavar="DIR",
                   help="the served model (default models/default) when the command starts the service")
    p.add_argument("--raw", type=Path, metavar="runs/NAME",
                   help="the raw policy's run (default: the run the model's manifest names)")
    p.add_argument("--url", metavar="URL", help="a running service to drive with (default: start one)")
    p.add_argument("--planners", nargs="+", choices=PLANNERS, default=list(PLANNERS), help="served rows")
    p.add_argument("--skip", nargs="*", default=[], choices=("playback", "raw", "rule"), help="rows to leave out")
    p.add_argument("--workers", type=int, default=2, metavar="N",
                   help="processes for the in-process playback and rule rows (default 2); the served rows run side by "
                        "side, one client each, against a service with one uvicorn worker per served row")
    p.add_argument("--out", type=Path, default=Path("reports/served_drive"), metavar="reports/NAME",
                   help="NAME.json, NAME.md and one report per row under NAME/ (default reports/served_drive)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def _service(model: Path, maps: list[str], workers: int = 1, timeout_s: float = 1800.0):
    """``uvicorn service.main:app`` serving ``model`` on ``maps``; yields its URL once /readyz is 200."""
    import httpx

    port = _free_port()
    env = {**os.environ, "PLANNER_MAPS": ",".join(maps), "PLANNER_MODEL_DIR": str(model), "PLANNER_ONNX_THREADS": "1"}
    log = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)
    argv = ["uvicorn", "service.main:app", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning",
            "--workers", str(workers)]
    proc = subprocess.Popen([sys.executable, "-m", *argv], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                raise PlannerError(f"the service exited ({proc.returncode}): {Path(log.name).read_text()[-2000:]}")
            try:
                if httpx.get(url + "/readyz", timeout=5).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise PlannerError(f"the service was not ready within {timeout_s:.0f} s")
            time.sleep(0.5)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
        Path(log.name).unlink(missing_ok=True)


def _write(data: bytes, f) -> None:
    f.write(data)


def run(args: argparse.Namespace) -> int:
    from core.data.storage import DatasetReader
    from core.data.test_sets import select
    from core.evaluation import evaluate
    from core.fileio import atomic_write
    from service.drive import ServedPolicy, http_planner, served_table

    command = shlex.join(["planner", *sys.argv[1:]])
    reader = DatasetReader(args.data)
    cases = select(reader, args.test_set, limit=args.limit, seed=args.seed)
    maps = sorted({reader[c.index].map_id for c in cases})
    manifest = json.loads((args.model / "manifest.json").read_text())
    raw = args.raw or Path(manifest["training"]["run"])          # relative to the repository root
    done: dict[str, dict] = {}

    def row(label: str, report: dict) -> None:
        report["command"] = command
        done[label] = report
        out = args.out / label.replace(" ", "_").replace("/", "_")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
        m = report["metrics"]
        print(f"{label}: success {m['success']['mean']:.2f} %, at-fault collision "
              f"{m['at_fault_collision']['mean']:.2f} %, stall {m['stall']['mean']:.2f} % ({report['seconds']:.0f} s)",
              flush=True)

    common = {"test_set": args.test_set, "limit": args.limit, "seed": args.seed}

    def in_process_rows() -> None:
        if "playback" not in args.skip:
            row("playback", evaluate(reader, "playback", workers=args.workers, **common))
        if "raw" not in args.skip:
            from training.closed_loop import LearnedPolicy

            learned = LearnedPolicy(raw if raw.is_absolute() else ROOT / raw, seed=args.seed)
            report = evaluate(reader, f"{learned.name} (step {learned.step})", batch_policy=learned, **common)
            report["policy_run"] = {"dir": str(raw), "step": learned.step, "checkpoint_file": learned.checkpoint_file}
            row("raw learned policy", report)
        if "rule" not in args.skip:
            row("rule (in process)", evaluate(reader, "rule", workers=args.workers, **common))

    def served_row(url: str, planner: str) -> None:
        plan_fn, client = http_planner(url)
        try:
            model = client.get("/model").json()
            policy = ServedPolicy(plan_fn, planner, seed=args.seed, progress_every=10)
            report = evaluate(DatasetReader(args.data), f"served {planner}", policy=policy, **common)
        finally:
            client.close()
        report["served"] = {"url": url, "model": {k: model.get(k) for k in ("name", "version", "sha256")},
                            "planner": planner, "replan_hz": 5.0, "num_samples": policy.num_samples,
                            "horizon_s": policy.horizon_s, **policy.summary()}
        row(f"served {planner}", report)

    def served_rows(url: str) -> None:
        with ThreadPoolExecutor(len(args.planners)) as pool:           # the work is the service's: its workers
            for f in [pool.submit(served_row, url, p) for p in args.planners]:
                f.result()

    with ThreadPoolExecutor(1) as local:          # the in-process rows while the service loads and drives
        local_rows = local.submit(in_process_rows)
        if args.url:
            served_rows(args.url)
        else:
            with _service(args.model, maps, workers=len(args.planners)) as url:
                served_rows(url)
        local_rows.result()
    order = ["playback", "raw learned policy", "rule (in process)"] + [f"served {p}" for p in args.planners]
    rows = [(label, done[label]) for label in order if label in done]
    title = f"Driving the AV on {len(cases)} {args.test_set} segments: log, raw policy, rule planner, served /plan"
    table, md = served_table(rows, title, command, NOTES)
    for path, text in ((args.out.with_suffix(".json"), json.dumps(table, indent=1) + "\n"),
                       (args.out.with_suffix(".md"), md)):
        atomic_write(path, functools.partial(_write, text.encode()))
        print(path)
    return 0


NOTES = """Definitions. Success, collision, off-road, route failure and progress ratio: the paper's metrics
(`core.metrics`), every step of the 9 s future. AV-at-fault collision: the collisions the AV causes (nuPlan's
rules, `core.planning.verify.collision_fault`: it runs into an agent ahead or beside it, or a stopped one);
the other agents replay their log and do not react, so a follower of the logged expert can run into a slower
AV (counted in collision, not here). Stall: the AV covers < 50 % of the distance the expert covered, where the
expert moved at least 1 m. Served rows: the client (`service/drive.py`) sends the AV's simulated history, the
other agents' current states and histories (no futures: the service extrapolates them at constant velocity)
and the lights' current states at 5 Hz, and follows the selected plan until the next request; fallback % is
the share of answers whose selected plan is the fallback stop; plans / s per simulated second. The raw learned
policy acts at every 15 Hz step with no verification (no plans); the in-process rule planner replans at 5 Hz
over 4 s (`planner eval --policy rule`), the served one over the request's 6 s."""
