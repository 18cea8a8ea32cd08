"""What ``planner eval --agents scripted`` costs against ``--agents log``, old world against new, in one run.

1. The scripted world alone (process CPU seconds per segment, the AV on its log, the 8 chosen agents taken
   over): the per-agent code it replaced (``tests/sim_reference.py``) against ``core.sim.world`` on the
   same Interactive segments, outputs checked bit-equal; next to it the cost of scoring a log and of
   re-spawning an episode (once per episode and process).
2. ``planner eval`` itself, wall time of the whole command (set-up included), for Playback and for a trained
   run, each with ``--agents log`` and ``--agents scripted`` on the same N Interactive segments with
   ``--workers 2`` (trained runs too: each worker a block of the batches, the same draws as one process),
   extrapolated to 2,000 segments (wall / N x 2,000: set-up included, so an upper bound) and as ratios
   against the log-agent run. With ``--baseline-tree`` (a checkout of the code before the change) the
   scripted runs are repeated with the old code and their reports compared: per-segment columns and
   metrics must be identical.

The machine may be shared: its load average is recorded at the start and after each run.

    python bench/eval_cost.py --data data/full --limit 200 --policy-run runs/mgail_bc_route_turning \\
        --baseline-tree /tmp/old --out bench/results/eval_cost.json
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._machine import machine_info  # noqa: E402

BUDGET_SEGMENTS = 2000
BUDGET_MIN = 5.0


def world_cost(data: str, limit: int, seed: int, route: str) -> dict:
    """CPU seconds per segment of the old and the new scripted world on the first ``limit`` cases."""
    import core.sim.reactive as reactive
    from core.data.episodes import episode_scenario
    from core.data.reader import DatasetReader
    from core.data.test_sets import select
    from core.evaluation import _map_context
    from core.metrics import evaluate_segment
    from core.sim.reactive import ReactiveAgents, react_to
    from tests.sim_reference import ReferenceSimulator

    reader = DatasetReader(data)
    cases = select(reader, "interactive", limit=limit, seed=seed)
    segs = [reader[c.index] for c in cases]
    if route == "novel":
        keep = [k for k, s in enumerate(segs) if s.alternative_routes]
        cases, segs = [cases[k] for k in keep], [segs[k] for k in keep]
    from core.data.episodes import router_for_map

    maps = sorted({s.map_id for s in segs})
    t = time.process_time()
    for m in maps:                                    # per-process set-up of every evaluation (maps, lanes)
        _map_context(m)
    map_setup_s = time.process_time() - t
    t = time.process_time()
    for m in maps:                                    # and with scripted agents the episodes' routers
        router_for_map(m)
    router_setup_s = time.process_time() - t
    t = time.process_time()
    for s in segs:
        episode_scenario(s)
    respawn_s = time.process_time() - t
    episodes = len({(s.map_id, int(s.seed)) for s in segs})
    t = time.process_time()
    for s in segs:
        graph, index = _map_context(s.map_id)
        evaluate_segment(s, s, graph, index)
    score_s = time.process_time() - t

    def worlds():
        t = time.process_time()
        out = [react_to(s, ReactiveAgents(s, c.interactive_agents, episode_scenario(s)))
               for s, c in zip(segs, cases, strict=True)]
        return time.process_time() - t, out

    worlds()                                          # warm: the compiled kernels are loaded once per process
    new_s, new = worlds()
    simulator = reactive.Simulator
    reactive.Simulator = ReferenceSimulator
    try:
        old_s, old = worlds()
    finally:
        reactive.Simulator = simulator
    equal = sum(all(np.array_equal(getattr(a.agents, f), getattr(b.agents, f))
                    for f in ("x", "y", "heading", "speed", "valid")) for a, b in zip(new, old, strict=True))
    n = len(segs)
    return {"segments": n, "episodes": episodes, "maps": maps,
            "setup_cpu_s_per_process": {"maps": round(map_setup_s, 1), "routers": round(router_setup_s, 1)},
            "mean_agents_per_segment": round(float(np.mean([s.agents.num_agents for s in segs])), 1),
            "cpu_s_per_segment": {"score_log": round(score_s / n, 4),
                                  "episode_respawn_per_episode": round(respawn_s / episodes, 4),
                                  "scripted_world_old": round(old_s / n, 4),
                                  "scripted_world_new": round(new_s / n, 4)},
            "world_speedup": round(old_s / new_s, 2),
            "world_over_scoring": {"old": round(old_s / score_s, 1), "new": round(new_s / score_s, 1)},
            "segments_bit_equal": f"{equal}/{n}"}


def planner_eval(tree: Path, policy: str, agents: str, args, out: Path, setup: float) -> dict:
    cmd = [sys.executable, "-m", "cli.main", "eval", "--policy", policy, "--data", args.data,
           "--test-set", "interactive", "--route", args.route, "--agents", agents, "--limit", str(args.limit),
           "--workers", str(args.workers), "--seed", str(args.seed), "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    t = time.perf_counter()
    subprocess.run(cmd, cwd=tree, env=env, check=True, capture_output=True)
    wall = time.perf_counter() - t
    report = json.loads(out.with_suffix(".json").read_text())
    n = report["n_segments"]
    return {"command": shlex.join(["python", *cmd[1:]]), "tree": str(tree), "segments": n,
            "wall_s": round(wall, 1), "report_seconds": report["seconds"], "cpu_seconds": report["cpu_seconds"],
            "workers": report["workers"], "wall_min_per_2000": round(wall / n * BUDGET_SEGMENTS / 60, 1),
            # the per-process set-up (maps, lanes, routers: the same for 200 or 2,000 segments) counted once
            "wall_min_per_2000_setup_once": round((setup + max(wall - setup, 0.0) / n * BUDGET_SEGMENTS) / 60, 1),
            "loadavg_after": [round(x, 2) for x in os.getloadavg()], "_report": report}


def idle_estimate_min(e: dict, setup: float) -> float:
    """Minutes for 2,000 segments on an idle 2-core machine from the run's CPU seconds: each process sets up
    once (``setup``), the rest scales with the segments; ``--workers 2`` runs on both cores (OMP_NUM_THREADS=1
    in each), one process on one."""
    procs = e["workers"]
    per_segment = max(e["cpu_seconds"] - procs * setup, 0.0) / e["segments"]
    return round((procs * setup + per_segment * BUDGET_SEGMENTS) / min(procs, 2) / 60, 1)


def same_results(a: dict, b: dict) -> bool:
    return a["per_segment"] == b["per_segment"] and a["metrics"] == b["metrics"]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data")
    p.add_argument("--limit", type=int, default=200,
                   help="Interactive segments drawn per planner eval run (--route novel: those with one)")
    p.add_argument("--world-limit", type=int, default=150, help="segments for the old/new world CPU comparison")
    p.add_argument("--route", default="novel", choices=("logged", "novel"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--policy-run", help="a trained run directory (planner train --out)")
    p.add_argument("--baseline-tree", type=Path, help="a checkout of the code before the change")
    p.add_argument("--baseline-for", choices=("playback", "all"), default="all",
                   help="repeat with the old code the scripted runs of Playback only, or of every policy")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--render", action="store_true", help="only rewrite --out's .md from its .json")
    args = p.parse_args()
    if args.render:
        args.out.with_suffix(".md").write_text(markdown(json.loads(args.out.read_text())))
        return 0

    result: dict = {"command": shlex.join(["python", *sys.argv]), "machine": machine_info("numba", "torch"),
                    "environment": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS",)}}
    result["world"] = world_cost(args.data, args.world_limit, args.seed, args.route)
    print(json.dumps(result["world"], indent=2), flush=True)
    su = result["world"]["setup_cpu_s_per_process"]
    setup = {"log": su["maps"], "scripted": su["maps"] + su["routers"]}
    policies = ["playback"] + ([args.policy_run] if args.policy_run else [])
    runs: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for policy in policies:
            name = "playback" if policy == "playback" else "trained"
            cell = runs[name] = {}
            for agents in ("log", "scripted"):
                cell[agents] = planner_eval(ROOT, policy, agents, args, Path(tmp) / f"{name}_{agents}",
                                            setup[agents])
                print(name, agents, {k: v for k, v in cell[agents].items() if k != "_report"}, flush=True)
            if args.baseline_tree and (args.baseline_for == "all" or name == "playback"):
                cell["scripted_old_code"] = planner_eval(args.baseline_tree, policy, "scripted", args,
                                                         Path(tmp) / f"{name}_scripted_old", setup["scripted"])
                old, new = cell["scripted_old_code"], cell["scripted"]
                cell["old_code_same_results"] = same_results(old["_report"], new["_report"])
                cell["scripted_speedup_wall"] = round(old["wall_s"] / new["wall_s"], 2)
                print(name, "old code", {k: v for k, v in old.items() if k != "_report"},
                      "same results:", cell["old_code_same_results"], flush=True)
            log, scripted = cell["log"], cell["scripted"]
            cell["scripted_over_log_wall"] = round(scripted["wall_s"] / log["wall_s"], 2)
            for key in [k for k in ("log", "scripted", "scripted_old_code") if k in cell]:
                e = cell[key]
                e["idle_2core_min_per_2000"] = idle_estimate_min(e, setup[key.split("_")[0]])
            cell["budget_met_scripted"] = scripted["idle_2core_min_per_2000"] <= BUDGET_MIN
            cell["budget_met_log"] = log["idle_2core_min_per_2000"] <= BUDGET_MIN
    for cell in runs.values():
        for v in cell.values():
            if isinstance(v, dict):
                v.pop("_report", None)
    result["planner_eval"] = runs
    result["loadavg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(markdown(result))
    print(markdown(result))
    return 0


def markdown(r: dict) -> str:
    w = r["world"]
    c = w["cpu_s_per_segment"]
    su = w["setup_cpu_s_per_process"]
    m = r["machine"]
    lines = ["# Evaluation cost with scripted agents", "", f"Command: `{r['command']}`", "",
             f"Machine: {m['cpu_count']} CPUs, load average at start {m['loadavg_at_start']}, at end "
             f"{r['loadavg_at_end']} (shared: wall times include other jobs' load); commit {m['git_commit']}"
             f"{' (dirty)' if m['git_dirty'] else ''}; OMP_NUM_THREADS={r['environment']['OMP_NUM_THREADS']}.", "",
             f"## The scripted world alone ({w['segments']} Interactive segments, {w['episodes']} episodes, "
             f"{w['mean_agents_per_segment']} agents on average; process CPU s per segment)", "",
             "| scoring a log | re-spawn (per episode) | world, per-agent code (old) | world, compiled (new) | "
             "speed-up | outputs bit-equal |", "|---:|---:|---:|---:|---:|---:|",
             f"| {c['score_log']} | {c['episode_respawn_per_episode']} | {c['scripted_world_old']} | "
             f"{c['scripted_world_new']} | {w['world_speedup']}x | {w['segments_bit_equal']} |", "",
             "## `planner eval` wall time (whole command, set-up included)", "",
             f"Per-process set-up (CPU s, the draw's {len(w['maps'])} towns): maps and lanes "
             f"{su['maps']}, routers for re-spawning {su['routers']}. "
             "2,000 segments: from this run's wall time with the set-up counted once, and (the budget verdict, "
             "since the shared machine's other jobs stretch wall time) on an idle 2-core machine from the CPU "
             "seconds: each process's set-up once plus the per-segment CPU x 2,000, over 2 cores with "
             "the run's workers (at most 2).", "",
             "| policy | agents | code | segments | workers | wall s | CPU s | 2,000 segments: idle 2 cores (min) | "
             "from wall, set-up once (min) | wall vs log agents | load after |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    setup = {"log": su["maps"], "scripted": su["maps"] + su["routers"]}
    idle = {(name, key): idle_estimate_min(e, setup[key.split("_")[0]]) for name, cell in r["planner_eval"].items()
            for key, e in cell.items() if isinstance(e, dict)}
    for name, cell in r["planner_eval"].items():
        log_wall = cell["log"]["wall_s"]
        for key in ("log", "scripted", "scripted_old_code"):
            if key not in cell:
                continue
            e = cell[key]
            lines.append(f"| {name} | {key.split('_')[0]} | {'old' if key.endswith('old_code') else 'new'} | "
                         f"{e['segments']} | {e['workers']} | {e['wall_s']} | {e['cpu_seconds']} | "
                         f"{idle[name, key]} | {e['wall_min_per_2000_setup_once']} | "
                         f"{e['wall_s'] / log_wall:.2f}x | {e['loadavg_after']} |")
    lines += [""]
    for name, cell in r["planner_eval"].items():
        same = cell.get("old_code_same_results")
        met = "met" if idle[name, "scripted"] <= BUDGET_MIN else "not met"
        lines.append(f"- {name}: 5-min budget with scripted agents **{met}** ({idle[name, 'scripted']} min; log "
                     f"agents: {'met' if idle[name, 'log'] <= BUDGET_MIN else 'not met'}, {idle[name, 'log']} min)"
                     + ("" if same is None else f"; old and new code give {'identical' if same else 'DIFFERENT'} "
                        f"per-segment results and metrics; new/old wall speed-up {cell['scripted_speedup_wall']}x"))
    lines += ["", "Commands of each run:", ""]
    for name, cell in r["planner_eval"].items():
        for key, e in cell.items():
            if isinstance(e, dict):
                lines.append(f"- {name} {key}: `{e['command']}` (in `{e['tree']}`)")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
