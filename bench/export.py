"""Benchmark the exported policy: one closed-loop rollout of S samples x T steps through ``PolicyRuntime``
(onnxruntime, 1 and 2 threads) against torch eager ``Policy.rollout`` of the same checkpoint (1 and 2
threads), plus the export forms that were not picked.

    python bench/export.py --out bench/results/export.json [--model models/default]
        [--checkpoint runs/mgail_bc_route] [--samples 32] [--horizon 90] [--repeats 20] [--data data/full]

Scene: the first Town03 segment of the Unbiased test set of ``--data`` (else a synthetic-grid episode),
packed with the model's feature config, agents and lights from the log. Every variant rolls out the
same inputs with the same noise; each repeat times every variant once, in turn (so they share the
machine's load), and the report gives the median (and p10/p90) per variant and ratios against torch eager
with the same thread count. Variants:
* ``ort_loop`` (shipped, ``PolicyRuntime.rollout``): prepare + ``Loop`` over the fused step, one run;
* ``ort_loop_spinning``: the same model, 2 threads whose idle workers spin (PolicyRuntime: no spinning);
* ``ort_loop_traced``: the same with the step graph traced by torch.export (``step="traced"``);
* ``ort_per_step``: the traced prepare graph, then T calls of the traced step graph from Python;
* ``torch_eager``: ``export.references.reference_rollout`` (encode_static + encode_dynamic +
  ``Policy.rollout``, no grad).
Writes the JSON to ``--out`` and a markdown table next to it (same stem, ``.md``).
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

# this file is bench/export.py: drop bench/ from the path so that `export` is the package, not this script
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]


def scene(data: Path, horizon: int, features):
    from core.maps import load_map
    from training.batch import segment_example

    if (data / "manifest.json").exists():
        from core.data import DatasetReader
        from core.data.test_sets import select

        reader = DatasetReader(data)
        for case in select(reader, "unbiased", limit=200):
            seg = reader[case.index]
            if seg.map_id == "carla_Town03":
                return seg.segment_id, segment_example(seg, load_map(seg.map_id), horizon, features)
    from core.data.episodes import EpisodeConfig, run_episode

    seg = run_episode("synthetic_grid", 1, EpisodeConfig(num_agents=12, num_steps=160, egos_per_window=2))[0]
    return seg.segment_id, segment_example(seg, load_map(seg.map_id), horizon, features)


def per_step_runner(graphs, threads: int, inputs: dict, noise):
    """The export form with one onnxruntime call per step: prepare once, then the traced step graph T times."""
    import onnxruntime as ort

    from export.onnx_export import PACKED_INPUTS
    from export.runtime import session_options

    prep = ort.InferenceSession(graphs.prepare.SerializeToString(), session_options(threads),
                                providers=["CPUExecutionProvider"])
    step = ort.InferenceSession(graphs.step.SerializeToString(), session_options(threads),
                                providers=["CPUExecutionProvider"])
    static_names = [i.name for i in step.get_inputs()][6:]
    prep_names = [o.name for o in prep.get_outputs()]
    packed = inputs["packed"]
    gumbel, normal = noise
    s, t = normal.shape[:2]

    def run():
        feeds = {k: getattr(packed, k) for k in PACKED_INPUTS}
        feeds.update(agents_future=inputs["agents_future"][:t], agents_future_mask=inputs["agents_future_mask"][:t],
                     light_states=inputs["light_states"][:t])
        out = dict(zip(prep_names, prep.run(None, feeds), strict=True))
        pose = np.repeat(out["pose0"], s, 0)
        motion = np.repeat(out["motion0"], s, 0)
        state = np.repeat(out["state0"], s, 0)
        poses = [pose]
        for k in range(t):
            f = {"pose": pose, "motion": motion, "state": state, "size": out["size"], "gumbel": gumbel[:, k],
                 "normal": normal[:, k]}
            for n in static_names:
                f[n] = out[n] if out[n].ndim == 3 else out[n][k]
            pose, state, action = step.run(["new_pose", "new_state", "action"], f)
            motion = action
            poses.append(pose)
        return np.stack(poses, 1)

    return run


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--model", type=Path, default=Path("models/default"))
    p.add_argument("--checkpoint", type=Path, default=Path("runs/mgail_bc_route"))
    p.add_argument("--data", type=Path, default=Path("data/full"))
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--horizon", type=int, default=90)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--no-alternatives", action="store_true", help="skip the traced / per-step export forms")
    args = p.parse_args(argv)

    import torch

    from export.onnx_export import export_graphs
    from export.references import reference_rollout, runtime_inputs
    from export.runtime import PolicyRuntime, session_options
    from training.closed_loop import LearnedPolicy

    info = _machine.machine_info("onnxruntime", "onnx", "torch")
    runtimes = {n: PolicyRuntime(args.model, threads=n) for n in (1, 2)}
    rt = runtimes[1]
    segment_id, example = scene(args.data, args.horizon, rt.feature_config)
    inputs = runtime_inputs(example)
    s, t = args.samples, args.horizon
    noise = rt.noise(0, s, t, rt.num_components)
    policy = LearnedPolicy(args.checkpoint).policy

    variants = {}
    for n, r in runtimes.items():
        variants[f"ort_loop/{n}"] = lambda r=r: r.rollout(**inputs, num_samples=s, horizon=t, noise=noise).poses
    # the same session with spinning worker threads (PolicyRuntime turns spinning off: shared cores)
    import onnxruntime as ort

    spin_opts = session_options(2)
    spin_opts.add_session_config_entry("session.intra_op.allow_spinning", "1")
    spinning = ort.InferenceSession(str(args.model / rt.manifest["files"]["model"]["path"]), spin_opts,
                                    providers=["CPUExecutionProvider"])
    feeds = rt.feeds(**inputs, gumbel=noise[0], normal=noise[1])
    variants["ort_loop_spinning/2"] = lambda: spinning.run(["poses"], feeds)[0]

    def torch_variant(n: int):
        def run():
            torch.set_num_threads(n)
            return reference_rollout(policy, **inputs, noise=noise).poses[0].numpy()
        return run

    for n in (1, 2):
        variants[f"torch_eager/{n}"] = torch_variant(n)
    if not args.no_alternatives:
        torch.set_num_threads(1)
        graphs = export_graphs(policy, rt.feature_config, step="traced")
        traced = ort.InferenceSession(graphs.model.SerializeToString(), session_options(1),
                                      providers=["CPUExecutionProvider"])
        variants["ort_loop_traced/1"] = lambda: traced.run(["poses"], feeds)[0]
        variants["ort_per_step/1"] = per_step_runner(graphs, 1, inputs, noise)

    reference = variants["torch_eager/1"]()
    agreement = {k: float(np.abs(np.asarray(fn(), np.float64) - reference).max()) for k, fn in variants.items()}
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(args.repeats):
        for k, fn in variants.items():
            t0 = time.perf_counter()
            fn()
            times[k].append((time.perf_counter() - t0) * 1e3)

    def stats(ts):
        return {"median_ms": float(np.median(ts)), "p10_ms": float(np.percentile(ts, 10)),
                "p90_ms": float(np.percentile(ts, 90))}

    results = {k: {**stats(v), "max_abs_pose_diff_vs_torch_m": agreement[k]} for k, v in times.items()}
    for k, v in results.items():
        threads = k.split("/")[1]
        base = results.get(f"torch_eager/{threads}", results["torch_eager/1"])["median_ms"]
        v["speedup_vs_torch_eager_same_threads"] = base / v["median_ms"]
    out = {
        "command": shlex.join(["python", "bench/export.py", *sys.argv[1:]]),
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": {**info, "loadavg_at_end": list(os.getloadavg())},
        "model": {"dir": str(args.model), "name": rt.name, "version": rt.version, "sha256": rt.sha256},
        "checkpoint": str(args.checkpoint), "scene": segment_id, "samples": s, "horizon_steps": t,
        "repeats": args.repeats, "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    lines = ["# Exported policy rollout benchmark", "",
             f"Command: `{out['command']}` ({out['created']}); onnxruntime {info['onnxruntime']}, torch "
             f"{info['torch']}, {info['cpu_count']} CPUs, load at start {info['loadavg_at_start']}, at end "
             f"{out['machine']['loadavg_at_end']}.", "",
             f"One closed-loop rollout of {s} samples x {t} steps (dt 1/15 s) of `{rt.name}` on scene "
             f"`{segment_id}`, same noise for every variant; median of {args.repeats} interleaved repeats.", "",
             "| variant / threads | median ms | p10 ms | p90 ms | x torch eager (same threads) | max pose diff m |",
             "|---|---:|---:|---:|---:|---:|"]
    for k, v in results.items():
        lines.append(f"| {k} | {v['median_ms']:.1f} | {v['p10_ms']:.1f} | {v['p90_ms']:.1f} | "
                     f"{v['speedup_vs_torch_eager_same_threads']:.2f} | {v['max_abs_pose_diff_vs_torch_m']:.1e} |")
    md = "\n".join(lines) + "\n"
    args.out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
