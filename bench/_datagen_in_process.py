"""Phases (a) and (b) of ``bench/datagen.py``, in this process: instrumented episodes per town (each call of
``run_episode`` timed) and the simulator's step cost against the number of agents."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np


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
