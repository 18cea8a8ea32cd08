"""Why the longitudinal prior's yields go wrong: for every validation segment ``bench/failure_census.py``
classed "hit while slower than its log, held back by: yield", the agent the AV yielded to, its
constant-velocity path (what the prior reads) against its logged path over the next 6 s (what it did), and
who reached the shared spot first in the log.

    python bench/yield_census.py --run runs/mgail_bc_route_corridor --data data/full \
        --census reports/failure_census_mgail_bc_route_corridor.json --out reports/yield_census_corridor

Each failure is replayed in the same batch of 32 and with the same seed as the census, so the rollout is the
same one; the per-agent yield gaps are recorded by wrapping ``training.model.yield_gap``. Classes:

- "its path misses the route": the agent's logged path over the 6 s never comes within the conflict
  threshold of the route ahead of the AV (the straight extrapolation crossed it; a turning or curving car);
- "the expert went first": the logged path meets the route, but the logged AV passed the spot before the
  agent reached it (the agent gave way to the expert, or was slower than it looked);
- "the agent went first": a real conflict the agent won in the log too.
"""

from __future__ import annotations

import argparse
import collections
import json
import shlex
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

HORIZON_S, CHUNK = 6.0, 32


def _arc(line, pts):
    """Arc length along shapely ``line`` and distance to it of points (N, 2)."""
    from shapely.geometry import Point
    return [(line.project(Point(p)), line.distance(Point(p))) for p in pts]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, type=Path)
    p.add_argument("--data", required=True)
    p.add_argument("--census", required=True, type=Path, help="bench/failure_census.py's JSON")
    p.add_argument("--out", required=True, type=Path)
    args = p.parse_args()

    import numpy as np
    import torch
    from shapely.geometry import LineString, Point

    import training.lead as lead
    import training.model as model
    from core.data.reader import DatasetReader
    from core.data.test_sets import select
    from core.features import to_frame
    from core.scene import CURRENT_STEP, DT_S
    from core.sim.world import CONFLICT_MARGIN_M
    from training.batch import collate
    from training.closed_loop import HORIZON, LearnedPolicy
    from training.data import SegmentExamples
    from training.diagnose import _rollout_poses

    census = json.loads(args.census.read_text())
    targets = {r["segment"]: r for r in census["rows"] if r["class"].endswith("held back by: yield")}
    steps: list[np.ndarray] = []

    def recorded(st, speed, size, route, agents, mask, yaw_rate=None):
        gaps = lead.yield_gaps(st, speed, size, route, agents, mask, yaw_rate)
        if speed.shape[-1] == 1:
            steps.append(gaps[:, 0, 0].detach().numpy().copy())             # (B, N)
        return gaps.min(-1).values

    model.yield_gap = recorded
    torch.set_num_threads(1)
    learned = LearnedPolicy(args.run, seed=census.get("seed", 0))
    reader = DatasetReader(args.data)
    if reader.dataset_id != census["dataset"]:
        # the id hashes the code version too: a regeneration at another commit gets another id
        print(f"warning: dataset {reader.dataset_id} is not the census's {census['dataset']}", file=sys.stderr)
    cases = select(reader, "validation", limit=census["segments"], seed=0)
    source = SegmentExamples(args.data, HORIZON, learned.features, cache_size=0, reader=reader)
    pos = {c.index: i for i, c in enumerate(cases)}
    chunks = sorted({pos[s] // CHUNK * CHUNK for s in targets})
    rows = []
    for k in chunks:
        chunk = [source[c.index] for c in cases[k:k + CHUNK]]
        steps.clear()
        poses = _rollout_poses(learned.policy, collate(chunk), HORIZON, False, k)
        gaps = np.stack(steps, 1)                                              # (B, T, N)
        for i, case in enumerate(cases[k:k + CHUNK]):
            if case.index not in targets:
                continue
            row = targets[case.index]
            ex, seg, pose = chunk[i], reader[case.index], poses[i]
            frame = ex.packed.frame
            g = gaps[i]
            slow_t = round(row["slower_from_s"] / DT_S)
            window = range(max(0, slow_t - round(1.0 / DT_S)), min(slow_t + 1, len(g)))
            binding = [int(np.argmin(g[t])) for t in window if g[t].min() < lead._FAR]
            if not binding:
                rows.append({"segment": case.index, "class": "no yield in the window"})
                continue
            n = collections.Counter(binding).most_common(1)[0][0]
            t_b = next(t for t in window if g[t].min() < lead._FAR and int(np.argmin(g[t])) == n)
            agent_id = int(ex.packed.agent_ids[n])
            r = int(np.flatnonzero(seg.agent_ids == agent_id)[0])
            a = seg.agents
            now = CURRENT_STEP + t_b
            end = min(now + round(HORIZON_S / DT_S), a.x.shape[1] - 1)
            route = LineString(to_frame(seg.logged_route.polyline, frame))
            av_s = route.project(Point(pose[t_b, :2]))
            ok = a.valid[r, now:end + 1]
            true_xy = to_frame(np.stack([a.x[r, now:end + 1], a.y[r, now:end + 1]], -1), frame)[ok]
            thr = 0.5 * (a.width[r, now] + a.width[seg.ego_index, now]) + CONFLICT_MARGIN_M
            hits = [(j, s) for j, (s, d) in enumerate(_arc(route, true_xy)) if d < thr and s > av_s]
            v, h = float(a.speed[r, now]), float(a.heading[r, now] - frame[2])
            av_v = float(np.hypot(*(pose[t_b + 1, :2] - pose[t_b, :2])) / DT_S)
            rel = float(np.degrees((h - pose[t_b, 2] + np.pi) % (2 * np.pi) - np.pi))
            rec = {"segment": case.index, "map": seg.map_id, "agent": agent_id, "t_s": round(t_b * DT_S, 2),
                   "agent_speed": round(v, 2), "av_speed": round(av_v, 2), "gap_m": round(float(g[t_b, n]), 1),
                   "agent_heading_vs_av_deg": round(rel, 0),
                   "yaw_change_6s_deg": round(float(np.degrees(np.ptp(np.unwrap(a.heading[r, now:end + 1][ok])))), 0)}
            # what the turning path of the prior (``training.lead.agent_paths``, the yaw rate over the last step)
            # reads, with the same reach
            back = max(now - 1, 0)
            yaw_rate = float(np.angle(np.exp(1j * (a.heading[r, now] - a.heading[r, back])))) / DT_S
            reach = min(max(v * 6.0, 8.0) + a.length[r, now], 60.0)
            state = torch.tensor([[a.x[r, now], a.y[r, now], np.cos(a.heading[r, now]), np.sin(a.heading[r, now]),
                                   v, a.length[r, now], a.width[r, now]]], dtype=torch.float64)
            arc, _ = lead.agent_paths(state, torch.linspace(0.0, reach, lead.YIELD_POINTS, dtype=torch.float64)[None],
                                      torch.tensor([yaw_rate], dtype=torch.float64))
            av_reach = max(rec["av_speed"] * 6.0, 8.0) + a.length[seg.ego_index, now]
            ctrv = [s_ for s_, d_ in _arc(route, to_frame(arc[0].numpy(), frame))
                    if d_ < thr and av_s < s_ < av_s + av_reach]
            rec["yaw_rate_dps"] = round(float(np.degrees(yaw_rate)), 1)
            rec["turn_path_meets"] = bool(ctrv)
            if not hits:
                rec["class"] = "its path misses the route"
            else:
                j, s_hit = hits[0]
                log_xy = to_frame(np.stack([a.x[seg.ego_index], a.y[seg.ego_index]], -1), frame)
                log_s = np.array([route.project(Point(q)) for q in log_xy[now:]])
                passed = np.flatnonzero(log_s >= s_hit)
                t_log = None if not len(passed) else int(passed[0])
                rec.update({"agent_at_spot_s": round(j * DT_S, 2),
                            "log_av_at_spot_s": None if t_log is None else round(t_log * DT_S, 2)})
                rec["class"] = ("the expert went first" if t_log is not None and t_log < j
                                else "the agent went first")
            rows.append(rec)
    counts = collections.Counter(r["class"] for r in rows)
    out = {"command": "python " + shlex.join(sys.argv), "run": str(args.run), "dataset": reader.dataset_id,
           "failures": len(rows), "classes": dict(counts.most_common()), "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(out, indent=1) + "\n")
    cols = ["segment", "map", "class", "t_s", "agent_speed", "av_speed", "gap_m", "agent_heading_vs_av_deg",
            "yaw_change_6s_deg", "yaw_rate_dps", "turn_path_meets", "agent_at_spot_s", "log_av_at_spot_s"]
    lines = [f"# Yield census: {args.run.name}", "", f"Command: `{out['command']}`  ",
             f"The {len(rows)} failures `{args.census}` classed as held back by a yield, dataset "
             f"`{reader.dataset_id}`.", "", "| class | segments |", "|---|---:|"]
    lines += [f"| {c} | {n} |" for c, n in counts.most_common()]
    lines += ["", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(r.get(c, "")) for c in cols) + " |" for r in rows]
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
