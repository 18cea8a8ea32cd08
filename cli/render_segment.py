"""``planner render``: a dataset segment (agents, lights, routes, optionally the logged AV's first failures)
as a PNG, and optionally the whole segment as a GIF (``core.render``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cli.args import dataset_root, positive_float, positive_int
from core.errors import PlannerError


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=dataset_root, metavar="DIR",
                   help="dataset root (planner gen-data): a path or an fsspec URL")
    p.add_argument("--segment", required=True, metavar="ID",
                   help="segment id (e.g. carla_Town03-s1757385381-t0000-a02) or global index 0..N-1")
    p.add_argument("--out", required=True, type=Path, metavar="FILE.png", help="PNG file to write")
    p.add_argument("--step", type=int, metavar="K",
                   help="step drawn in the PNG, 0..150 (default 15, the current step)")
    p.add_argument("--gif", action="store_true",
                   help="also write an animation of the whole segment next to the PNG (same name, .gif)")
    p.add_argument("--every", type=positive_int, default=3, metavar="N", help="GIF: every N-th step (default 3)")
    p.add_argument("--checks", action="store_true",
                   help="score the logged AV (collision, off-road, route) and mark its first failures")
    p.add_argument("--view-m", type=positive_float, default=60.0, metavar="M",
                   help="half side of the view window around the AV's trajectory (default 60)")
    p.add_argument("--dpi", type=positive_int, default=120, help="PNG resolution (default 120; the GIF uses 72)")


def _find_segment(reader, key: str) -> int:
    """Global index of the segment whose id is ``key``, else ``key`` read as a global index."""
    import numpy as np

    n = len(reader)
    try:
        return int(reader.index_of(key))
    except KeyError:
        pass
    if key.isdigit() and int(key) < n:
        return int(key)
    ids = reader.segment_ids()
    examples = ", ".join(str(ids[i]) for i in np.unique(np.linspace(0, n - 1, min(n, 3)).astype(int))) if n else ""
    raise PlannerError(f"unknown segment {key!r} in {reader.root}: the dataset has {n} segments"
                       + (f" (ids such as {examples}; or a global index 0..{n - 1})" if n else ""))


def run(args: argparse.Namespace) -> int:
    from core.data.reader import DatasetReader
    from core.maps import load_map
    from core.render import render_segment, render_segment_gif
    from core.scene import CURRENT_STEP

    if args.out.suffix.lower() != ".png":
        raise PlannerError(f"--out must be a .png file, got {args.out}")
    if not args.out.parent.is_dir():
        raise PlannerError(f"--out: directory {args.out.parent} does not exist")
    reader = DatasetReader(args.data)
    segment = reader[_find_segment(reader, args.segment)]
    step = CURRENT_STEP if args.step is None else args.step
    if not 0 <= step < segment.agents.num_steps:
        raise PlannerError(f"--step must be in 0..{segment.agents.num_steps - 1}, got {step}")
    road_map = load_map(segment.map_id)
    rollout = segment if args.checks else None
    print(render_segment(segment, args.out, step=step, rollout=rollout, view_m=args.view_m, dpi=args.dpi,
                         road_map=road_map))
    if args.gif:
        print(render_segment_gif(segment, args.out.with_suffix(".gif"), every=args.every, rollout=rollout,
                                 view_m=args.view_m, road_map=road_map))
    return 0
