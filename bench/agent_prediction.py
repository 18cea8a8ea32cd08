"""How well do simple forecasts predict the other road users over the service's horizon?

    python bench/agent_prediction.py --data data/full --test-set validation --limit 500 \\
        --out bench/results/agent_prediction.json

The service predicts agents without a given future at constant velocity (heading and speed held,
``service.planning.scene``); the yield prior's turning paths and the verification then see a turning car as
going straight after the first step. This measures, on the logged futures of every other agent valid from one
step before t0 to ``--horizon-s`` after it, the displacement error (ADE / FDE, m) of constant velocity against
constant turn rate (the yaw rate of the last step held, speed held) and turn rates that decay as
exp(-t / tau) (``core.planning.forecast.turn_rate_forecast``, the service's ``options.agent_forecast``): all
agents, and the ones turning at t0 (|yaw rate| > 5 deg/s), where the forecasts differ.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import shlex
import sys
from pathlib import Path

import _machine  # bench/_machine.py: shared by every benchmark
import numpy as np
from _report import write_markdown

TURNING_RAD_S = np.deg2rad(5.0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--test-set", default="validation")
    p.add_argument("--limit", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon-s", type=float, default=6.0)
    p.add_argument("--taus", type=float, nargs="+", default=[0.5, 1.0, 2.0, 3.0])
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)

    from core.data.reader import DatasetReader
    from core.data.test_sets import select
    from core.planning.forecast import turn_rate_forecast, yaw_rate
    from core.scene import CURRENT_STEP, DT_S

    reader = DatasetReader(args.data)
    steps = round(args.horizon_s / DT_S)
    states, futures = [], []
    for case in select(reader, args.test_set, limit=args.limit, seed=args.seed):
        seg = reader[case.index]
        t = seg.agents
        if t.num_steps < CURRENT_STEP + 1 + steps:
            continue
        window = slice(CURRENT_STEP - 1, CURRENT_STEP + 1 + steps)
        rows = [r for r in range(t.num_agents) if r != seg.ego_index and t.valid[r, window].all()]
        for r in rows:
            h_prev, h_now = float(t.heading[r, CURRENT_STEP - 1]), float(t.heading[r, CURRENT_STEP])
            states.append((t.x[r, CURRENT_STEP], t.y[r, CURRENT_STEP], h_now, t.speed[r, CURRENT_STEP],
                           yaw_rate(h_prev, h_now, DT_S)))
            futures.append(np.stack([t.x[r, CURRENT_STEP + 1:CURRENT_STEP + 1 + steps],
                                     t.y[r, CURRENT_STEP + 1:CURRENT_STEP + 1 + steps]], axis=-1))
    s = np.asarray(states, dtype=np.float64)
    fut = np.asarray(futures, dtype=np.float64)                       # (N, T, 2)
    turning = np.abs(s[:, 4]) > TURNING_RAD_S
    moving = s[:, 3] > 1.0
    models = {"constant velocity (today)": 0.0, "constant turn rate": float("inf"),
              **{f"turn rate decaying, tau {tau:g} s": tau for tau in args.taus}}
    results = {}
    for name, tau in models.items():
        pred = np.stack([turn_rate_forecast(*row, steps, DT_S, tau) for row in s.tolist()])   # the service's
        err = np.hypot(pred[..., 0] - fut[..., 0], pred[..., 1] - fut[..., 1])              # (N, T)
        half = steps // 2 - 1

        def stats(mask, err=err, half=half):
            e = err[mask]
            return {"n": int(mask.sum()), "ade_m": float(e.mean()), "fde_m": float(e[:, -1].mean()),
                    "fde_half_m": float(e[:, half].mean())}

        results[name] = {"all_moving": stats(moving), "turning": stats(moving & turning),
                         "straight": stats(moving & ~turning)}
    out = {"command": shlex.join(["python", *sys.argv]),
           "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), "machine": _machine.machine_info(),
           "dataset_id": reader.dataset_id, "test_set": args.test_set, "limit": args.limit,
           "horizon_s": args.horizon_s, "agents": len(s), "moving": int(moving.sum()),
           "turning": int((moving & turning).sum()), "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    intro = [f"# Forecasting the other agents over {args.horizon_s:g} s\n\nCommand: `{out['command']}` "
             f"({out['created']}); dataset `{reader.dataset_id}`, `{args.test_set}` segments: {out['moving']} "
             f"moving agents (> 1 m/s) valid over the horizon, {out['turning']} of them turning at t0 "
             "(|yaw rate| > 5 deg/s). Mean displacement error, m.\n"]
    cols = ("forecast", "ADE all", f"FDE {args.horizon_s / 2:g} s all", f"FDE {args.horizon_s:g} s all",
            "ADE turning", f"FDE {args.horizon_s / 2:g} s turning", f"FDE {args.horizon_s:g} s turning",
            "ADE straight")
    text = write_markdown(args.out, intro, cols, [
        (name, f"{r['all_moving']['ade_m']:.2f}", f"{r['all_moving']['fde_half_m']:.2f}",
         f"{r['all_moving']['fde_m']:.2f}", f"{r['turning']['ade_m']:.2f}", f"{r['turning']['fde_half_m']:.2f}",
         f"{r['turning']['fde_m']:.2f}", f"{r['straight']['ade_m']:.2f}") for name, r in results.items()])
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
