"""Phases (c) and (d) of ``bench/datagen.py``: ``generate()`` end to end with 1 and N workers, each run in a fresh
``bench/datagen.py`` process (``child_generate``, ``child_ray_overhead``), and the disk bytes of its shards."""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

from _foreign_load import ForeignLoad

REPO = Path(__file__).resolve().parent.parent
DATAGEN = Path(__file__).resolve().parent / "datagen.py"      # the script the children run
E2E_TOWNS = ("carla_Town01", "carla_Town03", "carla_Town04", "carla_Town10HD")


def e2e_config(episodes: int):
    from core.data.generate import CONFIGS, GenConfig

    full = CONFIGS["full"]
    per = [episodes // len(E2E_TOWNS) + (1 if i < episodes % len(E2E_TOWNS) else 0) for i in range(len(E2E_TOWNS))]
    return GenConfig("bench", {m: k for m, k in zip(E2E_TOWNS, per, strict=True) if k}, full.episode,
                     full.density, seed=0)


def child_generate(out: Path, workers: int, episodes: int) -> None:
    """Runs in a fresh process: generate() and print timing JSON on the last line."""
    from core.data.generate import generate

    config = e2e_config(episodes)
    done_at: list[float] = []
    t0 = time.perf_counter()

    def progress(done: int, total: int, segments: int) -> None:
        if done:
            done_at.append(time.perf_counter() - t0)

    manifest = generate(config, out, workers=workers, progress=progress)
    wall = time.perf_counter() - t0
    import hashlib

    content = hashlib.sha256(json.dumps(sorted(
        (sh["unit_id"], sh["sha256"]) for sh in manifest["shards"])).encode()).hexdigest()
    print(json.dumps({"generate_wall_s": wall, "episode_done_at_s": done_at, "num_segments": manifest["num_segments"],
                      "content_sha256": content,
                      "bytes_on_disk": manifest["bytes_on_disk"], "units": len(manifest["shards"]),
                      "dataset_id": manifest["dataset_id"]}))


def child_ray_overhead(workers: int) -> None:
    import ray

    t0 = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    t1 = time.perf_counter()
    ray.get([ray.remote(num_cpus=1)(lambda: 0).remote() for _ in range(workers)])
    t2 = time.perf_counter()
    ray.shutdown()
    t3 = time.perf_counter()
    print(json.dumps({"init_s": t1 - t0, "first_tasks_s": t2 - t1, "shutdown_s": t3 - t2}))


def _run_child(args: list[str]) -> tuple[dict, float]:
    """Runs this script in a fresh process; the result carries the CPU time of the whole process tree
    (``getrusage(RUSAGE_CHILDREN)``: Ray's workers included, once they have been reaped)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, str(DATAGEN), *args], capture_output=True, text=True,
                       cwd=REPO, env=os.environ.copy())
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise RuntimeError(f"child {args} failed ({p.returncode}):\n{p.stderr[-4000:]}")
    res = json.loads(p.stdout.strip().splitlines()[-1])
    res["tree_cpu_s"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return res, wall


def _dir_bytes(root: Path) -> tuple[int, int]:
    """(sum of file sizes, allocated bytes) under root."""
    size = alloc = 0
    for dirpath, _, files in os.walk(root):
        for f in files:
            st = os.stat(os.path.join(dirpath, f))
            size += st.st_size
            alloc += st.st_blocks * 512
    return size, alloc


FOREIGN_RETRY_CORES = 0.25       # a pair run while others used more than this is rerun (up to --e2e-retries)


def bench_e2e(episodes: int, workers: int, repeats: int, retries: int, tmp: Path) -> dict:
    runs: list[dict] = []
    rep = 0
    while True:                                   # alternate 1, N, 1, N: drift on a shared machine hits both
        if rep >= repeats:
            loaded = max(r["foreign_load"]["foreign_cores_busy"] for r in runs[-2:]) > FOREIGN_RETRY_CORES
            if not loaded or rep >= repeats + retries:
                break
            print(f"  pair {rep - 1} ran under foreign load: once more", file=sys.stderr, flush=True)
        for w in (1, workers):
            out = tmp / f"e2e_r{rep}_w{w}"
            with ForeignLoad() as load:
                res, proc_wall = _run_child(["--_child-generate", str(out), "--workers", str(w),
                                             "--episodes-e2e", str(episodes)])
            size, alloc = _dir_bytes(out / "shards")
            shutil.rmtree(out, ignore_errors=True)
            done = res["episode_done_at_s"]
            res.update(
                repeat=rep, workers=w, process_wall_s=proc_wall, foreign_load=load.result(),
                # reaped children's rusage misses Ray's workers (re-parented); the 1 Hz samples miss each
                # process's last second: take the larger
                tree_cores_used=max(res["tree_cpu_s"], load.result()["children_cpu_s_sampled"]) / proc_wall,
                segments_per_s=res["num_segments"] / res["generate_wall_s"],
                episodes_per_s=res["units"] / res["generate_wall_s"], shard_file_bytes=size,
                shard_allocated_bytes=alloc, first_episode_done_s=done[0], last_episode_done_s=done[-1],
                finalize_and_shutdown_s=res["generate_wall_s"] - done[-1],
                # completions after the first per second between first and last: the rate once workers run
                steady_episodes_per_s=(len(done) - 1) / (done[-1] - done[0]) if len(done) > 1 else None)
            runs.append(res)
            print(f"  generate() workers={w}: {res['num_segments']} segments in {res['generate_wall_s']:.1f} s "
                  f"(foreign load {load.result()['foreign_cores_busy']:.2f} cores)", file=sys.stderr, flush=True)
        rep += 1
    pairs = [(runs[2 * k], runs[2 * k + 1]) for k in range(len(runs) // 2)]
    for base, par in pairs:
        par["speedup_vs_paired_1_worker"] = base["generate_wall_s"] / par["generate_wall_s"]
        base["speedup_vs_paired_1_worker"] = 1.0
    clean = min(range(len(pairs)), key=lambda k: max(r["foreign_load"]["foreign_cores_busy"] for r in pairs[k]))
    best1 = min(r["generate_wall_s"] for r in runs if r["workers"] == 1)
    bestn = min(r["generate_wall_s"] for r in runs if r["workers"] == workers)
    with ForeignLoad() as load:
        ray_overhead, _ = _run_child(["--_child-ray-overhead", "--workers", str(workers)])
    ray_overhead["foreign_load"] = load.result()
    cfg = e2e_config(episodes)
    base = runs[0]
    return {
        "config": {"runs_per_town": cfg.runs_per_town, "episode": dataclasses.asdict(cfg.episode),
                   "density": list(cfg.density), "seed": cfg.seed, "repeats": repeats, "retries": retries,
                   "retry_above_foreign_cores": FOREIGN_RETRY_CORES, "workers": workers},
        "runs": runs,
        "speedup_paired": [p["speedup_vs_paired_1_worker"] for _, p in pairs],
        "cleanest_pair": clean,
        "cleanest_pair_max_foreign_cores": max(r["foreign_load"]["foreign_cores_busy"] for r in pairs[clean]),
        "speedup_cleanest_pair": pairs[clean][1]["speedup_vs_paired_1_worker"],
        "speedup_best_walls": best1 / bestn,
        # rough: the best parallel run less a bare Ray start + shutdown measured on its own
        "speedup_excluding_ray_startup_estimate": best1 / max(
            bestn - ray_overhead["init_s"] - ray_overhead["shutdown_s"], 1e-9),
        "same_content": len({r["content_sha256"] for r in runs}) == 1,
        "ray_overhead_s": ray_overhead,
        "disk": {
            "manifest_bytes_per_10k_segments": 1e4 * base["bytes_on_disk"] / base["num_segments"],
            "file_bytes_per_10k_segments": 1e4 * base["shard_file_bytes"] / base["num_segments"],
            "allocated_bytes_per_10k_segments": 1e4 * base["shard_allocated_bytes"] / base["num_segments"],
        },
    }
