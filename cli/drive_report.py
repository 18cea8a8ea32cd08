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

from cli.args import dataset_root
from core.errors import PlannerError

ROOT = Path(__file__).resolve().parents[1]
PLANNERS = ("learned", "rule", "hybrid")


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=dataset_root, metavar="DIR",
                   help="dataset root (planner gen-data): a path or an fsspec URL")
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
    p.add_argument("--goal", choices=("route", "point", "lane"), default="route",
                   help="what the served rows' requests say of the goal route: its lanes (default) or its end")
    p.add_argument("--agent-forecast", choices=("constant_velocity", "turn_rate"),
                   help="the served rows' options.agent_forecast (default: the service's)")
    p.add_argument("--skip", nargs="*", default=[], choices=("playback", "raw", "rule"), help="rows to leave out")
    p.add_argument("--chunk", type=int, default=10, metavar="N",
                   help="segments per step: after each, the reports and the table so far are written (default 10)")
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
    from core.data.reader import DatasetReader
    from core.data.test_sets import goal_route, select
    from core.evaluation import playback, report_from_rows, rule, score_segment

    command = shlex.join(["planner", *sys.argv[1:]])
    reader = DatasetReader(args.data)
    cases = select(reader, args.test_set, limit=args.limit, seed=args.seed)
    maps = sorted({reader[c.index].map_id for c in cases})
    manifest = json.loads((args.model / "manifest.json").read_text())
    raw = args.raw or Path(manifest["training"]["run"])          # relative to the repository root
    if args.url:
        _drive(args, reader, cases, raw, args.url, command, goal_route, playback, rule, score_segment,
               report_from_rows)
    else:
        with _service(args.model, maps, workers=len(args.planners)) as url:
            _drive(args, reader, cases, raw, url, command, goal_route, playback, rule, score_segment,
                   report_from_rows)
    return 0


def _drive(args, reader, cases, raw: Path, url: str, command: str, goal_route, playback, rule, score_segment,
           report_from_rows) -> None:
    """Every row on every segment, ``--chunk`` segments at a time; after each chunk the reports and the
    table of the segments so far are written (a run cut short still leaves a table of what it did)."""
    from service.drive import ServedPolicy, http_planner

    row_names = [n for n in ("playback", "raw learned policy", "rule (in process)")
                 if {"playback": "playback", "raw learned policy": "raw", "rule (in process)": "rule"}[n]
                 not in args.skip] + [f"served {p}" for p in args.planners]
    learned = None
    if "raw" not in args.skip:
        from training.closed_loop import LearnedPolicy

        learned = LearnedPolicy(raw if raw.is_absolute() else ROOT / raw, seed=args.seed)
    clients = {p: http_planner(url) for p in args.planners}
    model = clients[args.planners[0]][1].get("/model").json() if args.planners else {}
    served = {p: ServedPolicy(clients[p][0], p, seed=args.seed, goal=args.goal, agent_forecast=args.agent_forecast)
              for p in args.planners}
    rows: dict[str, list] = {n: [] for n in row_names}
    per_map: dict[str, dict[str, int]] = {n: {} for n in row_names}
    seconds = dict.fromkeys(row_names, 0.0)

    def timed(name: str, fn, segs, goals) -> list:
        t0 = time.perf_counter()
        out = fn(segs, goals)
        seconds[name] += time.perf_counter() - t0
        return out

    def one_by_one(policy):
        return lambda segs, goals: [policy(s, g) for s, g in zip(segs, goals, strict=True)]

    try:
        for lo in range(0, len(cases), args.chunk):
            chunk = cases[lo:lo + args.chunk]
            segs = [reader[c.index] for c in chunk]
            goals = [goal_route(s, "logged") for s in segs]
            rollouts: dict[str, list] = {}
            with ThreadPoolExecutor(max(1, len(served))) as pool:       # the served rows' work is the service's
                pending = {f"served {p}": pool.submit(timed, f"served {p}", one_by_one(pol), segs, goals)
                           for p, pol in served.items()}
                if "playback" in rows:
                    rollouts["playback"] = timed("playback", one_by_one(playback), segs, goals)
                if learned is not None:
                    rollouts["raw learned policy"] = timed("raw learned policy", learned, segs, goals)
                if "rule (in process)" in rows:
                    rollouts["rule (in process)"] = timed("rule (in process)", one_by_one(rule), segs, goals)
                rollouts.update({k: f.result() for k, f in pending.items()})
            for name, outs in rollouts.items():
                for seg, goal, out in zip(segs, goals, outs, strict=True):
                    rows[name].append(score_segment(out, seg, goal))
                    per_map[name][seg.map_id] = per_map[name].get(seg.map_id, 0) + 1
            done = cases[:lo + len(chunk)]
            reports = []
            for name in row_names:
                policy_name = {"playback": "playback", "rule (in process)": "rule"}.get(name, name)
                if name == "raw learned policy" and learned is not None:
                    policy_name = f"{learned.name} (step {learned.step})"
                rep = report_from_rows(policy_name, args.test_set, "logged", rows[name], per_map[name], reader, done,
                                       seconds[name])
                rep["command"] = command
                if name == "raw learned policy" and learned is not None:
                    rep["policy_run"] = {"dir": str(raw), "step": learned.step,
                                         "checkpoint_file": learned.checkpoint_file}
                if name.startswith("served "):
                    pol = served[name.removeprefix("served ")]
                    rep["served"] = {"url": url, "model": {k: model.get(k) for k in ("name", "version", "sha256")},
                                     "planner": pol.planner, "replan_hz": 5.0, "num_samples": pol.num_samples,
                                     "horizon_s": pol.horizon_s, "goal": pol.goal,
                                     "agent_forecast": pol.agent_forecast or "service default", **pol.summary()}
                reports.append((name, rep))
            _write_all(args, reports, command, len(cases))
    finally:
        for _, client in clients.values():
            client.close()


def _write_all(args, reports: list[tuple[str, dict]], command: str, n_cases: int) -> None:
    from core.fileio import atomic_write
    from service.drive import served_table

    n = reports[0][1]["n_segments"]
    for name, rep in reports:
        out = args.out / name.replace(" ", "_")
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(out.with_suffix(".json"), functools.partial(_write, (json.dumps(rep, indent=2) + "\n").encode()))
    title = f"Driving the AV on {n} {args.test_set} segments: log, raw policy, rule planner, served /plan"
    notes = NOTES + ("" if n == n_cases else f"\n\nPartial: {n} of the {n_cases} segments drawn (the run was cut "
                                               "short; every row covers the same first segments of the draw).")
    table, md = served_table(reports, title, command, notes)
    for path, text in ((args.out.with_suffix(".json"), json.dumps(table, indent=1) + "\n"),
                       (args.out.with_suffix(".md"), md)):
        atomic_write(path, functools.partial(_write, text.encode()))
    m = {name: rep["metrics"] for name, rep in reports}
    print(f"{n} segments: " + "; ".join(f"{k} {v['success']['mean']:.1f} %" for k, v in m.items()), flush=True)


NOTES = """Definitions. Success, collision, off-road, route failure and progress ratio: the paper's metrics
(`core.metrics`), every step of the 9 s future. AV-at-fault collision: the collisions the AV causes (nuPlan's
rules, `core.planning.verify.collision_fault`: it runs into an agent ahead or beside it, or a stopped one);
the other agents replay their log and do not react, so a follower of the logged expert can run into a slower
AV (counted in collision, not here). Stall: the AV covers < 50 % of the distance the expert covered, where the
expert moved at least 1 m. Served rows: the client (`service/drive.py`) sends the AV's simulated history, the
other agents' current states and histories (no futures: the service extrapolates them at constant velocity)
and the lights' current states at 5 Hz with the goal as `--goal` says (`route`: the goal route's lanes, which
the service plans along; `point` / `lane`: only its end, the service choosing its own route to it), and follows
the selected plan until the next request; fallback % is
the share of answers whose selected plan is the fallback stop; plans / s per simulated second. The raw learned
policy acts at every 15 Hz step with no verification (no plans); the in-process rule planner replans at 5 Hz
over 4 s (`planner eval --policy rule`), the served one over the request's 6 s."""
