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
import datetime as dt
import json
import os
import shlex
import shutil
import sys
import tempfile
import time
from pathlib import Path

import _machine  # bench/_machine.py: shared by every benchmark
from _datagen_e2e import FOREIGN_RETRY_CORES, bench_e2e, child_generate, child_ray_overhead
from _datagen_in_process import bench_scaling, bench_towns
from _datagen_report import full_run, markdown
from _foreign_load import ForeignLoad

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

DEFAULT_TOWNS = ("carla_Town01", "carla_Town02", "carla_Town03", "carla_Town04", "carla_Town06", "carla_Town07",
                 "carla_Town10HD")
AGENT_COUNTS = (8, 16, 24, 32, 40)


def machine_info() -> dict:
    return _machine.machine_info("numba", "ray")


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
        child_generate(args._child_generate, args.workers, args.episodes_e2e)
        return 0
    if args._child_ray_overhead:
        child_ray_overhead(args.workers)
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
