"""What scripted reactive agents cost and how faithful the take-over is, on Interactive test segments.

For each segment the AV plays its log (playback) and the 8 chosen agents are taken over by the scripted
driver (``core.sim.reactive``). Measured in the same run, process CPU time per segment:

* baseline: scoring the log as it is (``evaluate_segment``: what ``--agents log`` costs beyond the policy);
* the episode re-spawn (routes and parameters, cached per episode) and the scripted world's 135 steps;

and, facing the logged AV, how far the taken-over agents drift from their own log (ADE over 9 s): the
scripted driver *is* the behaviour model that wrote the log, so most agents replay it; the rest differ
where yield hysteresis or agents outside the AV's sensor range (not in the segment) mattered.

    python bench/reactive.py --data data/full --limit 40 --out bench/results/reactive.json
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--limit", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()

    from core.data.episodes import episode_scenario
    from core.data.reader import DatasetReader
    from core.data.test_sets import select
    from core.evaluation import _map_context
    from core.metrics import evaluate_segment
    from core.scene import CURRENT_STEP
    from core.sim.reactive import ReactiveAgents, react_to

    reader = DatasetReader(args.data)
    cases = select(reader, "interactive", limit=args.limit, seed=args.seed)
    segs = [reader[c.index] for c in cases]
    for s in segs:                                  # warm: maps, routers and episodes are per-process set-up
        _map_context(s.map_id)
    t = time.process_time()
    for s in segs:
        episode_scenario(s)
    respawn_s = time.process_time() - t
    t = time.process_time()
    for s in segs:
        graph, index = _map_context(s.map_id)
        evaluate_segment(s, s, graph, index)
    score_s = time.process_time() - t
    t = time.process_time()
    outs = [react_to(s, ReactiveAgents(s, c.interactive_agents, episode_scenario(s)))
            for s, c in zip(segs, cases, strict=True)]
    world_s = time.process_time() - t
    ade = []
    for s, c, o in zip(segs, cases, outs, strict=True):
        r = list(c.interactive_agents)
        d = np.hypot(o.agents.x[r, CURRENT_STEP:] - s.agents.x[r, CURRENT_STEP:],
                     o.agents.y[r, CURRENT_STEP:] - s.agents.y[r, CURRENT_STEP:])
        ade.extend(d.mean(1).tolist())
    a = np.array(ade)
    n = len(segs)
    result = {
        "command": shlex.join(["python", *sys.argv]),
        "dataset_id": reader.dataset_id,
        "segments": n,
        "agents_taken_over": len(a),
        "cpu_s_per_segment": {"score_log (baseline)": round(score_s / n, 4),
                              "episode_respawn (first time per episode)": round(respawn_s / n, 4),
                              "scripted_world_135_steps": round(world_s / n, 4)},
        "scripted_world_over_scoring": round(world_s / max(score_s, 1e-9), 1),
        "takeover_ade_m": {"median": round(float(np.median(a)), 4), "p75": round(float(np.percentile(a, 75)), 3),
                           "p90": round(float(np.percentile(a, 90)), 3), "max": round(float(a.max()), 2),
                           "share_below_0.1m": round(float((a < 0.1).mean()), 3)},
        "mean_agents_per_segment": round(float(np.mean([s.agents.num_agents for s in segs])), 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
