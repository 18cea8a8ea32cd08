"""Benchmark the policy: parameters, FLOPs per closed-loop step for both encoder forms, and training
throughput (segments/s) for a BC step and an MGAIL + BC step; then the closed-loop training step at the
evaluated horizon (``--long-horizon``, default 90) for today's path (batch 8, eager) against a larger batch
and a ``torch.compile``-d rollout step, in the same run (ratios).

    python bench/train.py --out bench/results/train.json [--batch-size 8] [--horizon 30] [--repeats 5]

Data: a few episodes on the synthetic grid (generated in a temp dir, not timed). FLOPs: counted by
``torch.utils.flop_counter.FlopCounterMode`` for one policy step of 32 samples (one scene), efficient
(static keys/values cached per scene) vs naive (everything re-encoded in the AV frame at every step);
the ratio is the encoder's saving. Time: median wall time per call with ``time.perf_counter``, torch
on ``--threads`` threads, same run for both forms (the baseline), reported as ratios.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import shlex
import sys
import tempfile
import time
from pathlib import Path

import _machine  # bench/_machine.py: shared by every benchmark
import numpy as np


def median_time(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--long-horizon", type=int, default=90)
    p.add_argument("--long-batches", type=int, nargs="+", default=[8, 32])
    args = p.parse_args(argv)

    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from core.data import DatasetReader
    from core.data.episodes import EpisodeConfig
    from core.data.generate import GenConfig, generate
    from core.maps import load_map
    from training.batch import collate, segment_example
    from training.gmm import draw_noise
    from training.losses import LossWeights, bc_loss, mgail_bc_losses
    from training.model import Discriminator, DiscriminatorConfig, Policy, PolicyConfig

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        generate(GenConfig("bench", {"synthetic_grid": 2}, EpisodeConfig(num_steps=160, egos_per_window=4,
                                                                         window_stride=9), density=(16, 20)),
                 Path(tmp), workers=1)
        reader = DatasetReader(tmp)
        road_map = load_map("synthetic_grid")
        examples = [segment_example(reader[i], road_map, args.horizon) for i in range(args.batch_size)]
        n_long = max(args.long_batches)
        long_examples = [segment_example(reader[i % len(reader)], road_map, args.long_horizon) for i in range(n_long)]
    batch = collate(examples)
    policy, disc = Policy(PolicyConfig()), Discriminator(DiscriminatorConfig())
    n_policy = sum(p.numel() for p in policy.parameters())
    n_disc = sum(p.numel() for p in disc.parameters())

    # ---- one closed-loop step, 32 samples of one scene, both encoder forms
    one = collate(examples[:1])
    samples = 32
    forms = {}
    with torch.no_grad():
        for naive in (False, True):
            cache = policy.encode_static(one.static, naive=naive)
            dyn = policy.encode_dynamic(cache, one.steps.steps(one.history - 1, one.history))
            pose = torch.zeros(1, samples, 3)
            motion = torch.zeros(1, samples, 3)
            state = policy.initial_state(1, samples, pose)
            size = one.expert.size

            def step(cache=cache, dyn=dyn, pose=pose, motion=motion, state=state, size=size):
                return policy.step(cache, dyn, pose, motion, size, state)

            with FlopCounterMode(display=False) as counter:
                step()
            forms["naive" if naive else "efficient"] = {
                "flops_per_step_32_samples": int(counter.get_total_flops()),
                "ms_per_step_32_samples": 1e3 * median_time(step, args.repeats * 4),
                "static_encode_ms": 1e3 * median_time(lambda naive=naive: policy.encode_static(one.static, naive=naive),
                                                      args.repeats),
            }

    # ---- training steps (forward + backward), the trainer's default shapes
    def bc_step():
        policy.zero_grad(set_to_none=True)
        bc_loss(policy, batch).backward()

    noise_gen = torch.Generator().manual_seed(0)

    def mgail_step():
        policy.zero_grad(set_to_none=True)
        disc.zero_grad(set_to_none=True)
        noise = draw_noise((args.batch_size, 1, args.horizon), policy.cfg.num_components, noise_gen)
        mgail_bc_losses(policy, disc, batch, noise, LossWeights()).total.backward()

    bc_s = median_time(bc_step, args.repeats)
    mgail_s = median_time(mgail_step, args.repeats)

    # ---- the closed-loop step at the evaluated horizon: MGAIL + BC + trajectory term, eager vs compiled
    weights = LossWeights(trajectory=1.0)
    long_rows = []
    for compiled in (False, True):
        lp = Policy(PolicyConfig(residual_actions=True))
        if compiled:
            lp.step = torch.compile(lp.step, dynamic=False)  # type: ignore[method-assign]
        for b in args.long_batches:
            if compiled and b != max(args.long_batches):
                continue
            long_batch = collate(long_examples[:b])

            def long_step(lp=lp, long_batch=long_batch, b=b):
                lp.zero_grad(set_to_none=True)
                disc.zero_grad(set_to_none=True)
                noise = draw_noise((b, 1, args.long_horizon), lp.cfg.num_components, noise_gen)
                mgail_bc_losses(lp, disc, long_batch, noise, weights).total.backward()

            t0 = time.perf_counter()
            long_step()                                      # the first call compiles (not timed below)
            first_s = time.perf_counter() - t0
            sec = median_time(long_step, max(2, args.repeats // 2))
            long_rows.append({"batch": b, "compiled": compiled, "s_per_step": sec, "segments_per_s": b / sec,
                              "first_call_s": first_s})
    base_long = long_rows[0]["segments_per_s"]
    for r in long_rows:
        r["vs_batch8_eager"] = r["segments_per_s"] / base_long
    out = {
        "command": shlex.join([Path(sys.executable).name, *sys.argv]),
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": _machine.machine_info("torch"),
        "config": {"batch_size": args.batch_size, "horizon": args.horizon, "threads": args.threads,
                   "repeats": args.repeats},
        "parameters": {"policy": n_policy, "discriminator": n_disc},
        "policy_step": forms,
        "efficient_over_naive": {
            "flops": forms["naive"]["flops_per_step_32_samples"] / forms["efficient"]["flops_per_step_32_samples"],
            "time": forms["naive"]["ms_per_step_32_samples"] / forms["efficient"]["ms_per_step_32_samples"]},
        "train_step": {"bc_s": bc_s, "bc_segments_per_s": args.batch_size / bc_s,
                       "mgail_bc_s": mgail_s, "mgail_bc_segments_per_s": args.batch_size / mgail_s},
        "closed_loop_long_horizon": {"horizon": args.long_horizon, "loss": "MGAIL + BC + trajectory, full BPTT",
                                     "rows": long_rows},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    e, n = forms["efficient"], forms["naive"]
    load = out["machine"]["loadavg_at_start"]
    md = (f"# Policy and training benchmark\n\nCommand: `{out['command']}` ({out['created']}); torch "
          f"{out['machine']['torch']}, {args.threads} thread(s), load at start {load}.\n\n"
          f"Parameters: policy {n_policy:,}, discriminator {n_disc:,}.\n\n"
          "| policy step, 32 samples | FLOPs | ms | static encode ms |\n|---|---:|---:|---:|\n"
          f"| efficient (cached static K/V) | {e['flops_per_step_32_samples']:,} | {e['ms_per_step_32_samples']:.2f} | "
          f"{e['static_encode_ms']:.2f} |\n"
          f"| naive (re-encode all in AV frame) | {n['flops_per_step_32_samples']:,} | "
          f"{n['ms_per_step_32_samples']:.2f} | {n['static_encode_ms']:.2f} |\n\n"
          f"Efficient over naive: {out['efficient_over_naive']['flops']:.1f}x fewer FLOPs, "
          f"{out['efficient_over_naive']['time']:.1f}x faster.\n\n"
          f"Training (batch {args.batch_size}, horizon {args.horizon}, forward + backward): BC "
          f"{out['train_step']['bc_segments_per_s']:.1f} segments/s, MGAIL + BC "
          f"{out['train_step']['mgail_bc_segments_per_s']:.1f} segments/s.\n\n"
          f"Closed-loop training step at horizon {args.long_horizon} (MGAIL + BC + trajectory, full BPTT, "
          f"{args.threads} thread(s)):\n\n| batch | rollout step | segments/s | vs batch {args.long_batches[0]} eager "
          "| first call s |\n|---:|---|---:|---:|---:|\n"
          + "".join(f"| {r['batch']} | {'torch.compile' if r['compiled'] else 'eager'} | {r['segments_per_s']:.1f} | "
                    f"{r['vs_batch8_eager']:.2f}x | {r['first_call_s']:.0f} |\n" for r in long_rows))
    args.out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
