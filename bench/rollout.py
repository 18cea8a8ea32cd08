"""The ONNX rollout alone (``export.runtime.PolicyRuntime.rollout``): exported models side by side on the same
real-map snapshots, in one process, interleaved call by call.

    python bench/rollout.py --models /tmp/default_before models/default --out bench/results/rollout_hoist.json \
        [--snapshots 8] [--repeats 15] [--samples 32] [--horizon-s 6]

Snapshots: the service's own path from a /plan request to the rollout's inputs (route, pack, agent futures,
light states; ``service.planning``) for the first ``--snapshots`` segments of seeded simulated Town03
episodes (``core.data.episodes.run_episode``: the dataset generator's episodes, reproducible from the code
alone), as ``service.snapshot.plan_request_from_segment`` makes them: ``--samples`` samples x
``--horizon-s``. Each model runs every snapshot ``--repeats`` times, the models alternating call by call
(the order flipped every repeat), one onnxruntime thread, no sample splits, the same noise. Reported per
model: the median wall and CPU (this thread's ``time.thread_time``: onnxruntime runs a 1-thread session on
the caller) milliseconds per rollout over all calls, per snapshot, and each model's ratio to the first one
(the median over snapshots of the per-snapshot median ratios); the max |pose difference| to the first
model's rollout. The CPU time is the one to read on a loaded machine.

Writes the JSON to ``--out`` and a markdown summary next to it (``.md``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import sys
import time
from pathlib import Path

import _machine  # bench/_machine.py: shared by every benchmark
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MAP_ID = "carla_Town03"


def snapshot_bodies(count: int, samples: int, horizon_s: float) -> list[dict]:
    """``count`` /plan bodies from seeded Town03 episodes (seed 0, 1, ...; two AVs per 10 s window)."""
    from core.data.episodes import EpisodeConfig, run_episode
    from service.snapshot import plan_request_from_segment

    bodies: list[dict] = []
    seed = 0
    while len(bodies) < count:
        for seg in run_episode(MAP_ID, seed, EpisodeConfig(num_agents=24, num_steps=160, egos_per_window=2)):
            bodies.append(plan_request_from_segment(seg, num_samples=samples, horizon_s=horizon_s))
        seed += 1
    return bodies[:count]


def rollout_inputs(bodies: list[dict], feature_config) -> list[dict]:
    """Per body the rollout's inputs, by the service's pipeline (``service.planning.pipeline.plan``)."""
    from core.features import pack
    from core.maps import load_map
    from service.api.schemas import PlanRequest
    from service.planning.pipeline import MapBundle, routes_for
    from service.planning.scene import agent_futures, light_one_hot, model_futures, scene_arrays

    bundle = MapBundle.build(load_map(MAP_ID))
    out = []
    for body in bodies:
        req = PlanRequest.model_validate(body)
        sc = scene_arrays(req)
        cur = sc.ego_hist[-1]
        route = routes_for(bundle.router, (cur[0], cur[1], cur[2]), req.goal, 1)[0]
        packed = pack(bundle.road_map, sc.ego_hist, sc.others_hist, sc.others_valid, sc.others_ids, sc.light_ids,
                      sc.light_states, route.polyline, feature_config)
        horizon = req.options.horizon_steps
        states, valid = agent_futures(req, horizon)
        fut, mask = model_futures(packed, sc, states, valid)
        out.append({"packed": packed, "agents_future": fut, "agents_future_mask": mask,
                    "light_states": light_one_hot(packed, sc, horizon), "num_samples": req.options.num_samples,
                    "horizon": horizon, "seed": req.options.seed, "segment_id": body["meta"]["segment_id"]})
    return out


def timed(fn) -> tuple[float, float, object]:
    w0, c0 = time.perf_counter(), time.thread_time()
    out = fn()
    return 1e3 * (time.perf_counter() - w0), 1e3 * (time.thread_time() - c0), out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", type=Path, nargs="+", required=True, help="model directories; the first is the "
                                                                       "baseline of the ratios")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--snapshots", type=int, default=8)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--horizon-s", type=float, default=6.0)
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from export.runtime import PolicyRuntime

    machine = _machine.machine_info("onnxruntime")
    runtimes = [PolicyRuntime(m, threads=1, splits=1) for m in args.models]
    if len({rt.feature_config for rt in runtimes}) != 1:
        raise SystemExit("the models pack their inputs differently: not comparable on the same inputs")
    cases = rollout_inputs(snapshot_bodies(args.snapshots, args.samples, args.horizon_s), runtimes[0].feature_config)
    noise = [runtimes[0].noise(c["seed"], c["num_samples"], c["horizon"], runtimes[0].num_components) for c in cases]

    def call(rt: PolicyRuntime, i: int):
        c = cases[i]
        return rt.rollout(c["packed"], c["agents_future"], c["agents_future_mask"], c["light_states"],
                          c["num_samples"], c["horizon"], noise=noise[i])

    wall = np.zeros((len(runtimes), len(cases), args.repeats))
    cpu = np.zeros_like(wall)
    diff = np.zeros((len(runtimes), len(cases)))
    for i in range(len(cases)):                                  # warm-up + the outputs compared
        ref = call(runtimes[0], i).poses
        for m, rt in enumerate(runtimes):
            diff[m, i] = float(np.abs(call(rt, i).poses - ref).max())
    for r in range(args.repeats):
        for i in range(len(cases)):
            order = range(len(runtimes)) if r % 2 == 0 else reversed(range(len(runtimes)))
            for m in order:
                wall[m, i, r], cpu[m, i, r], _ = timed(lambda m=m, i=i: call(runtimes[m], i))
    per = []
    for m, rt in enumerate(runtimes):
        per.append({"model_dir": str(args.models[m]), "sha256": rt.sha256, "version": rt.version,
                    "wall_ms_median": float(np.median(wall[m])), "cpu_ms_median": float(np.median(cpu[m])),
                    "wall_ms_per_snapshot": np.median(wall[m], axis=1).round(3).tolist(),
                    "cpu_ms_per_snapshot": np.median(cpu[m], axis=1).round(3).tolist(),
                    "wall_ratio_to_first": float(np.median(np.median(wall[m], 1) / np.median(wall[0], 1))),
                    "cpu_ratio_to_first": float(np.median(np.median(cpu[m], 1) / np.median(cpu[0], 1))),
                    "max_abs_pose_diff_to_first_m": float(diff[m].max())})
    out = {"command": shlex.join([Path(sys.executable).name, *sys.argv]),
           "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
           "machine": {**machine, "loadavg_at_end": list(os.getloadavg())},
           "config": {k: ([str(x) for x in v] if isinstance(v, list) else str(v) if isinstance(v, Path) else v)
                      for k, v in vars(args).items()},
           "snapshots": [c["segment_id"] for c in cases], "map": MAP_ID, "models": per}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    md = render(out)
    args.out.with_suffix(".md").write_text(md)
    print(md)
    return 0


def render(out: dict) -> str:
    m, c = out["machine"], out["config"]
    lines = [f"# ONNX rollout alone\n\nCommand: `{out['command']}` ({out['created']}); {m['cpu_affinity']} CPU(s), "
             f"load average {m['loadavg_at_start']} at start, {m['loadavg_at_end']} at end (a shared machine: read "
             f"the CPU column); onnxruntime {m['onnxruntime']}, 1 thread.\n",
             f"{len(out['snapshots'])} {out['map']} snapshots, {c['samples']} samples x {c['horizon_s']} s, "
             f"{c['repeats']} calls each per model, interleaved.\n",
             "| model | sha256 | wall ms p50 | CPU ms p50 | wall / first | CPU / first | max pose diff to first (m) |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for r in out["models"]:
        lines.append(f"| {r['model_dir']} | {r['sha256'][:12]} | {r['wall_ms_median']:.1f} | "
                     f"{r['cpu_ms_median']:.1f} | "
                     f"{r['wall_ratio_to_first']:.3f} | {r['cpu_ratio_to_first']:.3f} | "
                     f"{r['max_abs_pose_diff_to_first_m']:.2e} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
