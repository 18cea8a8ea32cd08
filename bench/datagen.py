"""Benchmark expert-demonstration generation (``planner gen-data``) on this machine.

    python bench/datagen.py --out bench/results/datagen.json [--episodes N] [--workers 2]

(a) Single process, per town: episodes of the ``full`` config's ``EpisodeConfig`` (the agent count drawn per
    episode from the config's density exactly as ``generate_unit`` does, seeds from ``CONFIGS["full"].units()``).
    The body of ``run_episode`` is run piece by piece with ``time.perf_counter`` around each call: scenario
    spawn (agents' routes + paths), ``Simulator.run``, trajectory/light extraction, per-segment work split into
    the router's alternatives (``Router.routes``, timed through a wrapper on the router instance) and the rest
    (``remaining_route``, ``road_route``, ``Segment`` packing), then ``write_shard`` into a temporary dir.
    Each town's router (map load, lane graph, landmarks) is built and warmed up (one short episode, numba
    kernels loaded) first; that is reported separately and is not in the per-episode numbers. The first
    episode is also re-run through ``run_episode`` and must give the same segments (else the run stops).
(b) Simulator cost per step vs number of agents on Town03 (spawned with the full config's spawn radius):
    ``Simulator.step`` timed per call.
(c) End to end: ``generate()`` with a small config (``--episodes-e2e`` episodes across 4 towns, the full
    config's episode settings and density) into a temporary dir, with 1 worker (inline) and with ``--workers``
    (Ray), alternated ``--e2e-repeats`` times, each in a fresh subprocess so both start cold (routers built, Ray
    started inside the timing, as in ``planner gen-data``). Speed-up = 1-worker wall / N-worker wall (same
    shard contents, checked). The machine is shared: CPU used by processes outside this benchmark is sampled
    from /proc during every phase and reported ("foreign load").
(d) Disk bytes per 10k segments, from the shards (c) wrote (manifest ``bytes_on_disk`` and ``du``-style sizes).
Plus the full dataset run (``data/full/manifest.json``, ``data/full.log``) when it exists.

Writes the JSON to ``--out`` and the markdown next to it (same stem, ``.md``); prints the markdown.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import re
import resource
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import _machine  # bench/_machine.py: shared by every benchmark
import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

DEFAULT_TOWNS = ("carla_Town01", "carla_Town02", "carla_Town03", "carla_Town04", "carla_Town06", "carla_Town07",
                 "carla_Town10HD")
AGENT_COUNTS = (8, 16, 24, 32, 40)
E2E_TOWNS = ("carla_Town01", "carla_Town03", "carla_Town04", "carla_Town10HD")


def machine_info() -> dict:
    return _machine.machine_info("numba", "ray")


class ForeignLoad:
    """Samples /proc once a second: CPU time used by processes outside this benchmark's process tree.

    The machine is shared; this says how much of it something else used while a phase ran (processes that
    start and end between two samples are missed, so it is a lower bound).
    """

    TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100

    def __init__(self, period_s: float = 1.0):
        self.period_s = period_s
        self.first: dict[int, float] = {}
        self.last: dict[int, float] = {}
        self.new: set[int] = set()
        self.ours_first: dict[int, float] = {}
        self.ours_last: dict[int, float] = {}
        self.comm: dict[int, str] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    @staticmethod
    def _read() -> dict[int, tuple[int, float, str]]:
        """pid -> (ppid, CPU seconds so far, command name)."""
        out = {}
        for d in os.listdir("/proc"):
            if not d.isdigit():
                continue
            try:
                with open(f"/proc/{d}/stat") as f:
                    head, tail = f.read().rsplit(")", 1)
            except OSError:
                continue
            fields = tail.split()
            out[int(d)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / ForeignLoad.TICK,
                           head.split("(", 1)[1])
        return out

    def _sample(self, initial: bool = False) -> None:
        procs = self._read()
        me = os.getpid()
        for pid, (ppid, cpu, comm) in procs.items():
            ours = pid in self.ours_first
            p = pid
            for _ in range(64):                                # a descendant of this process?
                if ours or p == me or p in self.ours_first:
                    ours = True
                    break
                if p not in procs or p <= 2:
                    break
                p = procs[p][0]
            if ours:
                if pid != me:                                  # once ours, always ours (Ray's workers are
                    self.ours_first.setdefault(pid, cpu if initial else 0.0)   # re-parented at shutdown)
                    self.ours_last[pid] = cpu
                continue
            if pid <= 2 or ppid == 2:                          # init/kthreadd, kernel threads
                continue
            if pid not in self.first:
                self.first[pid] = cpu
                if not initial:
                    self.new.add(pid)
            self.last[pid] = cpu
            self.comm[pid] = comm

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            self._sample()

    def __enter__(self) -> ForeignLoad:
        self.t0 = time.perf_counter()
        self._sample(initial=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()
        self.wall_s = time.perf_counter() - self.t0

    def result(self) -> dict:
        used = {p: self.last[p] - (0.0 if p in self.new else self.first[p]) for p in self.last}
        cpu = sum(used.values())
        top = sorted(used, key=used.get, reverse=True)[:3]
        ours = sum(self.ours_last[p] - self.ours_first[p] for p in self.ours_last)
        return {"foreign_cpu_s": cpu, "wall_s": self.wall_s, "foreign_cores_busy": cpu / self.wall_s,
                "children_cpu_s_sampled": ours,
                "top_foreign": [{"pid": p, "comm": self.comm.get(p), "cpu_s": used[p]} for p in top if used[p] > 0]}


# ------------------------------------------------------------------------------------------ (a) per town


class _TimedRoutes:
    """Wraps ``router.routes`` on one router instance, summing the time spent in it."""

    def __init__(self, fn):
        self.fn = fn
        self.seconds = 0.0
        self.calls = 0

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0
            self.calls += 1


def timed_episode(map_id: str, seed: int, cfg, shards_dir: Path, unit_id: str) -> tuple[dict, list]:
    """``run_episode`` + ``write_shard``, step by step (same calls, same order), with a timer around each."""
    from core.data.episodes import _segment, router_for_map
    from core.data.store import shard_name_for_unit, write_shard
    from core.scene import SEGMENT_STEPS
    from core.sim.scenario import ScenarioConfig, spawn_scenario

    router = router_for_map(map_id)
    wrapper = _TimedRoutes(router.routes)
    router.routes = wrapper                                   # instance attribute shadows the method
    try:
        cpu_start = time.process_time()
        t_start = time.perf_counter()
        rng = np.random.default_rng(seed)
        scenario = spawn_scenario(router, rng, ScenarioConfig(num_agents=cfg.num_agents,
                                                              spawn_radius_m=cfg.spawn_radius_m), seed=seed)
        t_spawn = time.perf_counter()
        sim = scenario.sim
        sim.run(cfg.num_steps)
        t_sim = time.perf_counter()
        traj = sim.trajectories()
        lights = sim.light_states()
        t_extract = time.perf_counter()
        wrapper.seconds, wrapper.calls = 0.0, 0                # spawn's own routing is in "spawn"
        run_id = f"{map_id}-s{seed}"
        segments = []
        candidates = 0
        for t0 in range(0, traj.num_steps - SEGMENT_STEPS + 1, cfg.window_stride):
            window = traj.steps(t0, t0 + SEGMENT_STEPS)
            fully = window.valid.all(axis=1)
            egos = rng.permutation(np.flatnonzero(fully))[: cfg.egos_per_window]
            for ego in sorted(egos.tolist()):
                candidates += 1
                seg = _segment(router, scenario.routes[ego], window, lights[:, t0:t0 + SEGMENT_STEPS], ego,
                               sim.lights.light_ids, run_id, seed, t0, fully, cfg)
                if seg is not None:
                    segments.append(seg)
        t_segments = time.perf_counter()
        info = write_shard(shards_dir, segments, shard_name_for_unit(unit_id), "train", unit_id=unit_id)
        t_write = time.perf_counter()
        cpu = time.process_time() - cpu_start
    finally:
        del router.routes
    alternatives_s = wrapper.seconds
    row = {
        "map_id": map_id, "seed": seed, "num_agents_requested": cfg.num_agents,
        "num_agents": int(sim.num_agents), "segments": len(segments), "ego_candidates": candidates,
        "router_routes_calls": wrapper.calls, "shard_bytes": int(info.bytes),
        "seconds": {
            "spawn": t_spawn - t_start,
            "simulate": t_sim - t_spawn,
            "trajectories": t_extract - t_sim,
            "alternatives": alternatives_s,
            "segment_other": (t_segments - t_extract) - alternatives_s,
            "write_shard": t_write - t_segments,
            "total": t_write - t_start,
        },
        "sim_ms_per_step": 1e3 * (t_sim - t_spawn) / cfg.num_steps,
        "cpu_s": cpu,             # process CPU time: well under "total" means the machine was busy elsewhere
    }
    return row, segments


def bench_towns(towns: list[str], episodes: int, tmp: Path) -> dict:
    from core.data.episodes import EpisodeConfig, router_for_map, run_episode
    from core.data.generate import CONFIGS
    from core.maps import load_map
    from core.scene import SEGMENT_STEPS

    full = CONFIGS["full"]
    units = full.units()
    out = []
    checked = False
    for map_id in towns:
        town_units = [u for u in units if u[1] == map_id]
        if not town_units:
            town_units = [(f"{map_id}-run{k:05d}", map_id, 1000 + k, "train") for k in range(episodes)]
        t0 = time.perf_counter()
        load_map(map_id)                              # lru-cached: router_for_map reuses it
        t_map = time.perf_counter() - t0
        t0 = time.perf_counter()
        router_for_map(map_id)
        t_build = time.perf_counter() - t0
        t0 = time.perf_counter()                      # warm-up: one short episode (numba, first-touch)
        run_episode(map_id, 12345, dataclasses.replace(full.episode, num_agents=8, num_steps=SEGMENT_STEPS,
                                                       egos_per_window=2))
        t_warm = time.perf_counter() - t0
        rows = []
        for unit_id, _, seed, _ in town_units[:episodes]:
            num_agents = int(np.random.default_rng(seed).integers(full.density[0], full.density[1] + 1))
            cfg = EpisodeConfig(**{**dataclasses.asdict(full.episode), "num_agents": num_agents})
            row, segs = timed_episode(map_id, seed, cfg, tmp / "a_shards", unit_id)
            if not checked:                           # the instrumented copy must match run_episode
                ref = run_episode(map_id, seed, cfg)
                row["matches_run_episode"] = len(ref) == len(segs) and all(
                    a.segment_id == b.segment_id and a.ego_index == b.ego_index
                    and np.array_equal(a.agents.x, b.agents.x) and np.array_equal(a.agents.valid, b.agents.valid)
                    for a, b in zip(ref, segs, strict=False))
                if not row["matches_run_episode"]:
                    raise RuntimeError(f"instrumented episode differs from run_episode on {map_id} seed {seed}")
                checked = True
            rows.append(row)
            print(f"  {map_id} seed {seed}: {row['num_agents']} agents, {row['segments']} segments, "
                  f"{row['seconds']['total']:.2f} s", file=sys.stderr, flush=True)
        out.append({"map_id": map_id, "map_load_s": t_map, "router_build_s": t_build, "warmup_episode_s": t_warm,
                    "episodes": rows, "summary": _summarize(rows)})
    return {"towns": out, "all": _summarize([r for t in out for r in t["episodes"]])}


def _summarize(rows: list[dict]) -> dict:
    n = len(rows)
    tot = {k: float(sum(r["seconds"][k] for r in rows)) for k in rows[0]["seconds"]}
    segs = sum(r["segments"] for r in rows)
    return {
        "episodes": n,
        "mean_agents": sum(r["num_agents"] for r in rows) / n,
        "s_per_episode": tot["total"] / n,
        "segments_per_episode": segs / n,
        "segments_per_s": segs / tot["total"],
        "segments_per_s_without_write": segs / (tot["total"] - tot["write_shard"]),
        "sim_ms_per_step": float(np.mean([r["sim_ms_per_step"] for r in rows])),
        "seconds_total": tot,
        "fraction": {k: v / tot["total"] for k, v in tot.items() if k != "total"},
        "shard_bytes_per_segment": sum(r["shard_bytes"] for r in rows) / max(segs, 1),
        "cpu_over_wall": sum(r["cpu_s"] for r in rows) / tot["total"],
    }


# ------------------------------------------------------------------------------------------ (b) scaling


def bench_scaling(map_id: str, counts: tuple[int, ...], steps: int, seeds: int) -> dict:
    """Spawned as the full config spawns (its spawn radius), so agents interact as they do in generation."""
    from core.data.episodes import router_for_map
    from core.data.generate import CONFIGS
    from core.sim.scenario import ScenarioConfig, spawn_scenario

    radius = CONFIGS["full"].episode.spawn_radius_m
    router = router_for_map(map_id)
    rows = []
    for n in counts:
        times, agents = [], []
        for k in range(seeds):
            seed = 7000 + 31 * n + k
            sc = spawn_scenario(router, np.random.default_rng(seed),
                                ScenarioConfig(num_agents=n, spawn_radius_m=radius), seed=seed)
            sim = sc.sim
            agents.append(sim.num_agents)
            sim.step()                                 # first step off the clock
            for _ in range(steps):
                t0 = time.perf_counter()
                sim.step()
                times.append(time.perf_counter() - t0)
        ms = np.array(times) * 1e3
        mean_agents = float(np.mean(agents))
        rows.append({"agents_requested": n, "agents": mean_agents, "steps_timed": len(ms),
                     "mean_ms": float(ms.mean()), "p50_ms": float(np.median(ms)),
                     "p90_ms": float(np.percentile(ms, 90)), "us_per_agent_step": 1e3 * float(ms.mean()) / mean_agents})
    a = np.log([r["agents"] for r in rows])
    t = np.log([r["mean_ms"] for r in rows])
    slope = float(np.polyfit(a, t, 1)[0]) if len(rows) > 1 else None
    return {"map_id": map_id, "spawn_radius_m": radius, "steps_per_seed": steps, "seeds": seeds, "rows": rows,
            "loglog_slope_ms_vs_agents": slope}


# ------------------------------------------------------------------------------------------ (c)/(d) end to end


def e2e_config(episodes: int):
    from core.data.generate import CONFIGS, GenConfig

    full = CONFIGS["full"]
    per = [episodes // len(E2E_TOWNS) + (1 if i < episodes % len(E2E_TOWNS) else 0) for i in range(len(E2E_TOWNS))]
    return GenConfig("bench", {m: k for m, k in zip(E2E_TOWNS, per, strict=True) if k}, full.episode,
                     full.density, seed=0)


def _child_generate(out: Path, workers: int, episodes: int) -> None:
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


def _child_ray_overhead(workers: int) -> None:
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
    p = subprocess.run([sys.executable, str(Path(__file__).resolve()), *args], capture_output=True, text=True,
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


# ------------------------------------------------------------------------------------------ full dataset run


def full_run(root: Path, log: Path, towns: list[dict]) -> dict:
    out: dict = {"manifest_path": str(root / "manifest.json"), "log_path": str(log)}
    mpath = root / "manifest.json"
    if mpath.exists():
        m = json.loads(mpath.read_text())
        out.update(available=True, dataset_id=m.get("dataset_id"), created=m.get("created"),
                   num_segments=m.get("num_segments"), code_version=m.get("code_version"),
                   split_counts=m.get("counts", {}).get("split"),
                   map_counts=m.get("counts", {}).get("map"), units=len(m.get("shards", [])),
                   bytes_on_disk=m.get("bytes_on_disk"),
                   bytes_per_10k_segments=1e4 * m["bytes_on_disk"] / m["num_segments"] if m.get("num_segments")
                   else None)
    else:
        out["available"] = False
    if log.exists():
        text = log.read_text(errors="replace")
        bars = re.findall(r"(\d+)/(\d+) \[(?:(\d+):)?(\d+):(\d+)<[^,]*,\s*([\d.]+)(episode/s|s/episode)"
                          r"(?:, segments=(\d+))?\]", text)
        if bars:
            done, total, h, mi, s, rate, unit, segs = bars[-1]
            out["log_tqdm_last"] = {"done": int(done), "total": int(total),
                                    "elapsed_s": int(h or 0) * 3600 + int(mi) * 60 + int(s),
                                    "episodes_per_s": float(rate) if unit == "episode/s" else 1 / float(rate),
                                    "segments": int(segs) if segs else None}
        summary = re.search(r"(\d+) segments \(.*\), ([\d.]+) GB, (\d+) s", text)
        if summary:
            out["log_summary"] = {"segments": int(summary.group(1)), "gb": float(summary.group(2)),
                                  "wall_s": int(summary.group(3)), "line": summary.group(0)}
        wall = out.get("log_summary", {}).get("wall_s") or out.get("log_tqdm_last", {}).get("elapsed_s")
        if wall and out.get("num_segments"):
            out["wall_s"] = wall
            out["segments_per_s"] = out["num_segments"] / wall
            out["episodes_per_s"] = out["units"] / wall
            # what one process would take for the full config at (a)'s per-town rates (+ one router per town)
            from core.data.generate import CONFIGS

            per_town = {t["map_id"]: t for t in towns}
            runs = CONFIGS["full"].runs_per_town
            if set(runs) <= set(per_town):
                est = sum(n * per_town[m]["summary"]["s_per_episode"] + per_town[m]["map_load_s"]
                          + per_town[m]["router_build_s"] for m, n in runs.items())
                out["single_process_estimate_s"] = est
                out["speedup_vs_single_process_estimate"] = est / wall
    return out


# ------------------------------------------------------------------------------------------ report


def markdown(r: dict) -> str:
    m = r["machine"]
    lines = [
        f"Command: `{r['command']}`  ",
        f"Date: {r['date']}; machine: {m['platform']}, {m['cpu_count']} CPUs, Python {m['python']}, numpy "
        f"{m['numpy']}, numba {m['numba']}, ray {m['ray']}; commit {m['git_commit']}"
        f"{' (dirty)' if m['git_dirty'] else ''}; load average (1/5/15 min) at start "
        f"{'/'.join(f'{x:.2f}' for x in m['loadavg_at_start'])}, at end "
        f"{'/'.join(f'{x:.2f}' for x in r['loadavg_at_end'])}.  ",
        f"Total benchmark wall time {r['total_wall_s']:.0f} s.",
        "",
        f"## (a) Single process, `full` episode config ({r['config']['episodes_per_town']} episodes per town)",
        "",
        "Agents per episode drawn from the config's density as `generate_unit` does. Phase columns are the share "
        "of episode time (spawn: agents' routes and paths; simulate: `Simulator.run`; alternatives: `Router.routes` "
        "per segment; other segment: trajectories, `remaining_route`, `road_route`, `Segment`). Map load (OpenDRIVE "
        "parse), router build (lane graph + landmarks) and warm-up (one short episode) happen once per town per "
        "process and are not in the per-episode numbers. CPU/wall: this process's CPU time over its wall time "
        f"(1.00 = it had a core to itself). Foreign load during (a): "
        f"{r['single_process']['foreign_load']['foreign_cores_busy']:.2f} cores.",
        "",
        "| town | map load s | router build s | warm-up s | agents | s/episode | segments/episode | segments/s "
        "| sim ms/step | spawn | simulate | alternatives | other segment | write_shard | CPU/wall |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for t in r["single_process"]["towns"] + [{"map_id": "**all**", **r["single_process"]["all_row"]}]:
        s = t["summary"]
        f = s["fraction"]
        mload = f"{t['map_load_s']:.2f}" if "map_load_s" in t else ""
        build = f"{t['router_build_s']:.2f}" if "router_build_s" in t else ""
        warm = f"{t['warmup_episode_s']:.2f}" if "warmup_episode_s" in t else ""
        lines.append(
            f"| {t['map_id']} | {mload} | {build} | {warm} | {s['mean_agents']:.1f} | {s['s_per_episode']:.2f} | "
            f"{s['segments_per_episode']:.1f} | {s['segments_per_s']:.1f} | {s['sim_ms_per_step']:.2f} | "
            f"{f['spawn']:.0%} | {f['simulate']:.0%} | {f['alternatives']:.0%} | "
            f"{f['segment_other'] + f['trajectories']:.0%} | {f['write_shard']:.0%} | {s['cpu_over_wall']:.2f} |")
    sc = r["sim_scaling"]
    lines += [
        "",
        f"## (b) Simulator step cost vs agents ({sc['map_id']}, spawn radius {sc['spawn_radius_m']} m as in `full`, "
        f"{sc['seeds']} scenarios x {sc['steps_per_seed']} steps each)",
        "",
        "| agents requested | agents spawned | mean ms/step | p50 ms/step | p90 ms/step | us per agent-step |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for row in sc["rows"]:
        lines.append(f"| {row['agents_requested']} | {row['agents']:.1f} | {row['mean_ms']:.2f} | {row['p50_ms']:.2f} "
                     f"| {row['p90_ms']:.2f} | {row['us_per_agent_step']:.0f} |")
    lines.append(f"\nLog-log slope of ms/step vs agents: {sc['loglog_slope_ms_vs_agents']:.2f} (1 = linear). "
                 f"Foreign load during (b): {sc['foreign_load']['foreign_cores_busy']:.2f} cores.")
    e = r["end_to_end"]
    towns_e2e = ", ".join(f"{k.removeprefix('carla_')} {v}" for k, v in e["config"]["runs_per_town"].items())
    lines += [
        "",
        f"## (c) End to end `generate()`, {sum(e['config']['runs_per_town'].values())} episodes "
        f"({towns_e2e})",
        "",
        "Each run in a fresh process: routers built and (for Ray) the cluster started inside the timing.",
        "",
        "| repeat | workers | segments | generate() wall s | process wall s | episodes/s | segments/s | speed-up vs "
        "paired 1 worker | first episode done s | steady episodes/s (first to last done) | after last done s | "
        "cores used by the run | foreign load (cores) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for run in e["runs"]:
        lines.append(f"| {run['repeat']} | {run['workers']} | {run['num_segments']} | {run['generate_wall_s']:.1f} | "
                     f"{run['process_wall_s']:.1f} | {run['episodes_per_s']:.2f} | {run['segments_per_s']:.1f} | "
                     f"{run['speedup_vs_paired_1_worker']:.2f}x | {run['first_episode_done_s']:.1f} | "
                     f"{run['steady_episodes_per_s']:.2f} | {run['finalize_and_shutdown_s']:.1f} | "
                     f"{run['tree_cores_used']:.2f} | "
                     f"{run['foreign_load']['foreign_cores_busy']:.2f} |")
    ro = e["ray_overhead_s"]
    lines += [
        "",
        f"Speed-up in the pair with the least foreign load (repeat {e['cleanest_pair']}, at most "
        f"{e['cleanest_pair_max_foreign_cores']:.2f} foreign cores): **{e['speedup_cleanest_pair']:.2f}x**. "
        f"Speed-up of the best {e['config']['workers']}-worker wall over the best 1-worker wall: "
        f"{e['speedup_best_walls']:.2f}x; with a bare Ray start-up + shutdown taken off the parallel run "
        f"(estimate): {e['speedup_excluding_ray_startup_estimate']:.2f}x. Bare Ray on its own: init "
        f"{ro['init_s']:.1f} s, first tasks {ro['first_tasks_s']:.2f} s, shutdown {ro['shutdown_s']:.1f} s. "
        f"Identical shard contents in every run: {e['same_content']}. Foreign load: CPU used by processes "
        "outside this benchmark (the machine is shared), averaged over the run; cores used: CPU time of the run's "
        "whole process tree (Ray included) over its wall time.",
        "",
        "## (d) Disk",
        "",
        f"Per 10k segments (from (c)'s shards): {e['disk']['manifest_bytes_per_10k_segments'] / 1e9:.3f} GB "
        f"(manifest `bytes_on_disk`), {e['disk']['file_bytes_per_10k_segments'] / 1e9:.3f} GB (all files in the "
        f"shard dirs), {e['disk']['allocated_bytes_per_10k_segments'] / 1e9:.3f} GB allocated.",
        "",
        "## Full dataset run",
        "",
    ]
    f = r["full_dataset_run"]
    if not f.get("available"):
        lines.append(f"Not available: no `{f['manifest_path']}` (the full run had not finished or was not run).")
    else:
        wall = f.get("wall_s")
        rate = f"{f['segments_per_s']:.1f}" if "segments_per_s" in f else "n/a"
        eps = f"{f['episodes_per_s']:.2f}" if "episodes_per_s" in f else "n/a"
        est = (f"; one process at (a)'s per-town rates would take an estimated "
               f"{f['single_process_estimate_s']:.0f} s, so the parallel run's speed-up is about "
               f"{f['speedup_vs_single_process_estimate']:.2f}x" if "single_process_estimate_s" in f else "")
        lines += [
            "| dataset | units | segments | train / val / test / unseen_town | bytes on disk | GB per 10k segments "
            "| wall s | episodes/s | segments/s |",
            "|---|---:|---:|---|---:|---:|---:|---:|---:|",
            f"| {f['dataset_id']} | {f['units']} | {f['num_segments']} | "
            f"{' / '.join(str(f['split_counts'].get(k, 0)) for k in ('train', 'val', 'test', 'unseen_town'))} | "
            f"{f['bytes_on_disk']} | {f['bytes_per_10k_segments'] / 1e9:.3f} | "
            f"{wall if wall is not None else 'n/a'} | {eps} | {rate} |",
            "",
            f"Wall time from `{f['log_path']}`: "
            + (f"summary line `{f['log_summary']['line']}`" if "log_summary" in f else
               f"last tqdm update {f['log_tqdm_last']}" if "log_tqdm_last" in f else "not parseable") + est
            + f". Generated by code {f['code_version']}; its wall time includes whatever else the shared machine ran "
            "meanwhile (not measured).",
        ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("bench/results/datagen.json"))
    ap.add_argument("--episodes", type=int, default=3, help="timed episodes per town in (a)")
    ap.add_argument("--workers", type=int, default=2, help="Ray workers for the parallel run in (c)")
    ap.add_argument("--towns", nargs="+", default=list(DEFAULT_TOWNS))
    ap.add_argument("--episodes-e2e", type=int, default=12, help="episodes in (c)")
    ap.add_argument("--e2e-repeats", type=int, default=1,
                    help="1-worker/N-worker pairs in (c), alternated (each pair ~60 s)")
    ap.add_argument("--e2e-retries", type=int, default=1,
                    help=f"extra pairs in (c) while the last ran under > {FOREIGN_RETRY_CORES} cores of foreign load")
    ap.add_argument("--scaling-steps", type=int, default=150, help="timed steps per scenario in (b)")
    ap.add_argument("--scaling-seeds", type=int, default=4, help="scenarios per agent count in (b)")
    ap.add_argument("--full-root", type=Path, default=REPO / "data/full")
    ap.add_argument("--full-log", type=Path, default=REPO / "data/full.log")
    ap.add_argument("--_child-generate", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--_child-ray-overhead", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args._child_generate is not None:
        _child_generate(args._child_generate, args.workers, args.episodes_e2e)
        return 0
    if args._child_ray_overhead:
        _child_ray_overhead(args.workers)
        return 0

    started = time.perf_counter()
    info = machine_info()
    tmp = Path(tempfile.mkdtemp(prefix="bench_datagen_"))
    try:
        print("(a) single process per town", file=sys.stderr, flush=True)
        with ForeignLoad() as load_a:
            single = bench_towns(args.towns, args.episodes, tmp)
        single["foreign_load"] = load_a.result()
        single["all_row"] = {"summary": single["all"]}
        print("(b) simulator scaling", file=sys.stderr, flush=True)
        with ForeignLoad() as load_b:
            scaling = bench_scaling("carla_Town03", AGENT_COUNTS, args.scaling_steps, args.scaling_seeds)
        scaling["foreign_load"] = load_b.result()
        print("(c) end to end generate()", file=sys.stderr, flush=True)
        e2e = bench_e2e(args.episodes_e2e, args.workers, args.e2e_repeats, args.e2e_retries, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    report = {
        "command": " ".join(shlex.quote(a) for a in [sys.executable.rsplit("/", 1)[-1], *sys.argv]),
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": info,
        "config": {
            "episodes_per_town": args.episodes, "towns": args.towns, "workers": args.workers,
            "episodes_e2e": args.episodes_e2e, "agent_counts": list(AGENT_COUNTS),
            "timer": "time.perf_counter around each call",
            "map_cache": os.environ.get("PLANNER_MAP_CACHE"),
        },
        "single_process": single,
        "sim_scaling": scaling,
        "end_to_end": e2e,
        "full_dataset_run": full_run(args.full_root, args.full_log, single["towns"]),
        "total_wall_s": time.perf_counter() - started,
        "loadavg_at_end": list(os.getloadavg()),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2, default=str) + "\n")
    md = markdown(report)
    args.out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
