"""The ONNX rollout alone (``export.runtime.PolicyRuntime.rollout``): exported models side by side on the same
real-map snapshots, in one process, interleaved call by call.

    python bench/rollout.py --models git:19cb9fe:models/default models/default --out bench/results/rollout_hoist.json \
        [--snapshots 8] [--repeats 15] [--samples 32] [--horizon-s 6]

A model is a directory or ``git:REV:DIR``: that directory as committed at REV (``git show``), e.g. the model
before a change against the one after it.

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

``--batch B [B ...]``: the last model's batched graph (``PolicyRuntime.rollout_batch``, no splits) on the
first B snapshots in one call against the same B one by one, interleaved, and the max pose difference.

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


def model_dir(spec: str, tmp: Path) -> Path:
    """A model directory, or ``git:REV:DIR`` checked out of git into ``tmp``."""
    import subprocess

    if not spec.startswith("git:"):
        return Path(spec)
    _, rev, path = spec.split(":", 2)
    out = tmp / rev / path
    out.mkdir(parents=True, exist_ok=True)
    names = subprocess.run(["git", "ls-tree", "--name-only", f"{rev}:{path}"], cwd=ROOT, check=True,
                           capture_output=True, text=True).stdout.split()
    for name in names:
        blob = subprocess.run(["git", "show", f"{rev}:{path}/{name}"], cwd=ROOT, check=True, capture_output=True)
        (out / name).write_bytes(blob.stdout)
    return out


def timed(fn) -> tuple[float, float, object]:
    w0, c0 = time.perf_counter(), time.thread_time()
    out = fn()
    return 1e3 * (time.perf_counter() - w0), 1e3 * (time.thread_time() - c0), out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", nargs="+", required=True, help="model directories (or git:REV:DIR); the first is "
                                                             "the baseline of the ratios")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--snapshots", type=int, default=8)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--horizon-s", type=float, default=6.0)
    p.add_argument("--batch", type=int, nargs="*", default=[], help="also B snapshots in one call of the last "
                                                                    "model's batched graph vs one by one, per B")
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import tempfile

    from export.runtime import PolicyRuntime

    machine = _machine.machine_info("onnxruntime")
    tmp = Path(tempfile.mkdtemp(prefix="bench_rollout_"))
    runtimes = [PolicyRuntime(model_dir(m, tmp), threads=1, splits=1) for m in args.models]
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
    batched = []
    for b in args.batch:                       # the last model: B snapshots in one batched call vs one by one
        rt = runtimes[-1]
        if rt.batched_session is None or b > len(cases):
            continue
        from export.runtime import RolloutRequest

        reqs = [RolloutRequest(c["packed"], c["agents_future"], c["agents_future_mask"], c["light_states"],
                               c["num_samples"], c["horizon"], noise=noise[i]) for i, c in enumerate(cases[:b])]
        together = rt.rollout_batch(reqs)
        pose_diff = max(float(np.abs(t.poses - call(rt, i).poses).max()) for i, t in enumerate(together))
        seq_w, seq_c, bat_w, bat_c = [], [], [], []
        for _ in range(args.repeats):
            w = c_ = 0.0
            for i in range(b):
                wi, ci, _ = timed(lambda i=i, rt=rt: call(rt, i))
                w, c_ = w + wi, c_ + ci
            wb, cb, _ = timed(lambda rt=rt, reqs=reqs: rt.rollout_batch(reqs))
            seq_w.append(w)
            seq_c.append(c_)
            bat_w.append(wb)
            bat_c.append(cb)
        batched.append({"batch": b, "model_dir": args.models[-1], "sequential_wall_ms": float(np.median(seq_w)),
                        "sequential_cpu_ms": float(np.median(seq_c)), "batched_wall_ms": float(np.median(bat_w)),
                        "batched_cpu_ms": float(np.median(bat_c)),
                        "batched_over_sequential_cpu": float(np.median(np.array(bat_c) / np.array(seq_c))),
                        "max_abs_pose_diff_m": pose_diff})
    per = []
    for m, rt in enumerate(runtimes):
        per.append({"model_dir": args.models[m], "sha256": rt.sha256, "version": rt.version,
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
           "snapshots": [c["segment_id"] for c in cases], "map": MAP_ID, "models": per, "batched": batched}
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
    if out.get("batched"):
        lines += ["", f"B snapshots in one call of {out['batched'][0]['model_dir']}'s batched graph vs the same "
                  "one by one (the one-scene graph), median of the repeats:", "",
                  "| B | one by one CPU ms | batched CPU ms | batched / one by one | per scene batched CPU ms | "
                  "max pose diff (m) |", "|---:|---:|---:|---:|---:|---:|"]
        lines += [f"| {r['batch']} | {r['sequential_cpu_ms']:.1f} | {r['batched_cpu_ms']:.1f} | "
                  f"{r['batched_over_sequential_cpu']:.3f} | {r['batched_cpu_ms'] / r['batch']:.1f} | "
                  f"{r['max_abs_pose_diff_m']:.2e} |" for r in out["batched"]]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
