"""Why does the served learned planner stall where the raw policy does not? A per-plan census of served drives.

    python bench/served_stall.py --data data/full --test-set unbiased --limit 100 \\
        --out bench/results/served_stall.json

``planner drive-report`` (reports/served_drive_turning.md) measured served learned at 5 % stall against the
raw policy's 1 % on the same 100 segments. This drives the same draw (same ``--limit`` / ``--seed``, same
request seeds as ``ServedPolicy``) through the service's pipeline in process (``service.drive.in_process_planner``,
the reference the HTTP drive is tested equal to), asks for every candidate of every request, and records per
request: the AV's speed and the expert's at that instant, how many candidates were valid and why the others
were not (the first failed check: collision the AV causes, off-road, route, kinematics), the speed 1 s ahead
of the selected plan and of the fastest valid / any candidate, and whether the fallback was chosen. Each
stalled or failed segment gets one class:

* ``samples_slow``: the policy's own samples are slow (the median sample's speed 1 s ahead is below half the
  expert's at that instant in most of the slow requests): the learned rollout from the served snapshot
  drives slower than the raw policy did; verification is not the cause;
* ``verification``: faster samples exist but fail a check (counted by the check), the valid ones are slow;
* ``ranking``: a faster valid candidate existed and a slower one was selected;
* ``fallback``: no candidate was valid in those requests.

The raw policy (``training.closed_loop.LearnedPolicy`` of the model's run) is run on the same segments for
the side-by-side distance ratio.
"""

from __future__ import annotations

import argparse
import collections
import datetime as dt
import json
import shlex
import sys
from pathlib import Path

import _machine  # bench/_machine.py: shared by every benchmark
import numpy as np
from _report import write_markdown

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))   # the repo's export/, not bench/export.py

AHEAD_STEPS = 15                # 1 s at 15 Hz
CHECKS = ("collision", "offroad", "route", "kinematics")


def _first_failed_check(cand: dict) -> str:
    """The check that failed first along the candidate (ties: in CHECKS order)."""
    failed = [(cand["checks"][k]["first_failure_s"], k) for k in CHECKS if not cand["checks"][k]["ok"]]
    return min(failed)[1] if failed else "none"


def _request_record(answer: dict, av_speed: float, expert_speed: float, t_s: float) -> dict:
    cands = [c for c in answer["candidates"] if not c["fallback"]]
    ahead = [c["trajectory"]["speed_mps"][AHEAD_STEPS] for c in cands]
    valid = [c["valid"] for c in cands]
    sel = answer["candidates"][answer["selected_index"]]
    reasons = collections.Counter(_first_failed_check(c) for c in cands if not c["valid"])
    return {
        "t_s": round(t_s, 3), "av_speed": round(av_speed, 2), "expert_speed": round(expert_speed, 2),
        "num_valid": int(answer["num_valid"]), "fallback": bool(answer["fallback"]),
        "selected_speed_1s": round(sel["trajectory"]["speed_mps"][AHEAD_STEPS], 2),
        "selected_speeds": [round(v, 2) for v in sel["trajectory"]["speed_mps"][1:2 * AHEAD_STEPS + 1]],
        "median_sample_speed_1s": round(float(np.median(ahead)), 2) if ahead else None,
        "max_sample_speed_1s": round(max(ahead), 2) if ahead else None,
        "max_valid_speed_1s": round(max(s for s, v in zip(ahead, valid, strict=True) if v), 2) if any(valid) else None,
        "invalid_by_check": dict(reasons),
        # when the first failed check fails, per check: the earliest over the candidates (s after the request)
        "first_failure_s": {k: min(c["checks"][k]["first_failure_s"] for c in cands if not c["checks"][k]["ok"])
                            for k in CHECKS if any(not c["checks"][k]["ok"] for c in cands)},
    }


def _add_logged_futures(body: dict, seg, step: int) -> None:
    """Every agent of the request gets its logged future over the request's horizon (what
    ``plan_request_from_segment(include_futures=True)`` sends): the others replay their log, so this is
    exactly what they will do."""
    from service.snapshot import _track

    rows = {int(a): r for r, a in enumerate(seg.agent_ids)}
    hi = min(seg.agents.num_steps, step + 1 + round(body["options"]["horizon_s"] * 15))
    for agent in body["agents"]:
        if hi > step + 1:
            agent["future"] = _track(seg.agents, rows[agent["id"]], step + 1, hi, 3)


def _classify(records: list[dict]) -> str:
    """One cause for a segment, from its slow requests (the AV below half the expert's speed, expert > 1 m/s)."""
    slow = [r for r in records if r["expert_speed"] > 1.0 and r["av_speed"] < 0.5 * r["expert_speed"]]
    if not slow:
        return "not_slow"
    votes = collections.Counter()
    for r in slow:
        half = 0.5 * r["expert_speed"]
        if r["fallback"]:
            votes["fallback"] += 1
        elif r["median_sample_speed_1s"] is not None and r["median_sample_speed_1s"] < half:
            votes["samples_slow"] += 1
        elif r["max_valid_speed_1s"] is not None and r["max_valid_speed_1s"] > r["selected_speed_1s"] + 1.0:
            votes["ranking"] += 1
        else:
            votes["verification"] += 1
    return votes.most_common(1)[0][0]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--test-set", default="unbiased")
    p.add_argument("--limit", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", type=Path, default=ROOT / "models" / "default")
    p.add_argument("--only", type=int, nargs="*", help="positions in the draw to drive (default: all)")
    p.add_argument("--agent-forecast", choices=("constant_velocity", "turn_rate"))
    p.add_argument("--replan-hz", type=float, default=5.0, help="requests per simulated second (default 5)")
    p.add_argument("--oracle-futures", action="store_true",
                   help="send the other agents' logged futures (a perfect forecast) instead of letting the "
                        "service extrapolate them: is the forecast what slows the samples?")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)

    from core.data.reader import DatasetReader
    from core.data.test_sets import goal_route, select
    from core.evaluation import score_segment
    from core.maps import load_map
    from core.scene import CURRENT_STEP, DT_S
    from export.runtime import PolicyRuntime
    from service.core.config import get_settings
    from service.drive import drive_served, in_process_planner, replan_steps
    from service.planning.pipeline import MapBundle
    from training.closed_loop import LearnedPolicy

    reader = DatasetReader(args.data)
    cases = select(reader, args.test_set, limit=args.limit, seed=args.seed)
    positions = args.only if args.only else list(range(len(cases)))
    runtime = PolicyRuntime(args.model, threads=1, splits=get_settings().rollout_splits)
    manifest = json.loads((args.model / "manifest.json").read_text())
    raw = LearnedPolicy(ROOT / manifest["training"]["run"], seed=args.seed)
    bundles: dict[str, MapBundle] = {}
    rows = []
    for pos in positions:
        seg = reader[cases[pos].index]
        if seg.map_id not in bundles:
            bundles[seg.map_id] = MapBundle.build(load_map(seg.map_id))
        local = in_process_planner(bundles, runtime)
        route = goal_route(seg, "logged")
        e = seg.ego_index
        records: list[dict] = []
        state = {"t": CURRENT_STEP}
        replan = replan_steps(args.replan_hz)

        def plan_fn(body: dict, seg=seg, e=e, records=records, state=state, local=local,
                    replan=replan) -> tuple[int, dict]:
            body["options"]["return_candidates"] = "all"
            t = state["t"]
            if args.oracle_futures:
                _add_logged_futures(body, seg, t)
            status, answer = local(body)
            if status == 200:
                av_speed = float(body["ego"]["history"]["speed_mps"][-1])
                records.append(_request_record(answer, av_speed, float(seg.agents.speed[e, t]),
                                               (t - CURRENT_STEP) * DT_S))
            state["t"] = t + replan
            return status, answer

        # ServedPolicy's seeds: segment at position i sends seeds 1000 i + k (drive-report's draw order)
        served, _ = drive_served(seg, route, plan_fn, "learned", replan=replan, seed=args.seed + 1000 * pos,
                                 agent_forecast=args.agent_forecast)
        m_served = score_segment(served, seg, route)
        m_raw = score_segment(raw([seg], [route])[0], seg, route)
        rows.append({"position": pos, "index": int(cases[pos].index), "segment_id": seg.segment_id,
                     "map_id": seg.map_id,
                     "served": {k: m_served[k] for k in ("success", "collision", "at_fault_collision", "stall")},
                     "raw": {k: m_raw[k] for k in ("success", "collision", "at_fault_collision", "stall")},
                     "cause": _classify(records) if (m_served["stall"] or not m_served["success"]) else None,
                     "requests": records})
        print(f"{pos}: served stall {m_served['stall']} success {m_served['success']}; raw stall {m_raw['stall']}"
              + (f"; cause {rows[-1]['cause']}" if rows[-1]["cause"] else ""), flush=True)

    bad = [r for r in rows if r["cause"]]
    out = {"command": shlex.join(["python", "bench/served_stall.py", *sys.argv[1:]]),
           "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), "machine": _machine.machine_info(),
           "dataset_id": reader.dataset_id, "model": manifest.get("version"),
           "oracle_futures": args.oracle_futures, "replan_hz": args.replan_hz, "n_segments": len(rows),
           "served_stall": sum(bool(r["served"]["stall"]) for r in rows),
           "raw_stall": sum(bool(r["raw"]["stall"]) for r in rows),
           "served_failures": sum(not r["served"]["success"] for r in rows),
           "raw_failures": sum(not r["raw"]["success"] for r in rows),
           "causes": dict(collections.Counter(r["cause"] for r in bad)), "segments": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    intro = [f"# Served learned vs raw policy: stalls and failures on {len(rows)} {args.test_set} segments", "",
             f"Command: `{out['command']}`; dataset `{out['dataset_id']}`, model `{out['model']}`.", "",
             f"Served stall {out['served_stall']}, raw stall {out['raw_stall']}; served failures "
             f"{out['served_failures']}, raw failures {out['raw_failures']}; causes {out['causes']}.", "",
             "Per stalled or failed segment, its slow requests (AV < half the expert's speed): medians.", ""]
    table = []
    for r in bad:
        slow = [q for q in r["requests"] if q["expert_speed"] > 1.0 and q["av_speed"] < 0.5 * q["expert_speed"]]
        checks = collections.Counter()
        for q in slow:
            checks.update(q["invalid_by_check"])

        def med(key: str, slow=slow) -> str:
            vals = [q[key] for q in slow if q[key] is not None]
            return f"{np.median(vals):.2f}" if vals else "-"

        table.append([f"{r['position']} ({r['map_id']})", "stall" if r["served"]["stall"] else "",
                      "collision" if r["served"]["collision"] else "", int(bool(r["raw"]["stall"])), r["cause"],
                      len(slow), med("expert_speed"), med("av_speed"), med("median_sample_speed_1s"),
                      med("max_valid_speed_1s"), med("num_valid"), sum(q["fallback"] for q in slow),
                      dict(checks) or "-"])
    print(write_markdown(args.out, intro, ["segment", "served stall", "served collision", "raw stall", "cause",
                                           "slow requests", "expert m/s", "AV m/s", "median sample 1 s",
                                           "fastest valid 1 s", "valid", "fallbacks", "invalid by check"], table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
