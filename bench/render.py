"""Benchmark segment pictures: seconds per PNG frame and per GIF frame (the issue's budget: <= 0.5 s).

    python bench/render.py --data data/full --out bench/results/render.json [--segments 8]

For ``--segments`` test segments (seeded draw): ``render_segment`` to PNG at 120 dpi, timed per call with
the map already loaded (the map's first load is reported apart); ``render_segment_gif`` at 72 dpi over
every 3rd step, timed as a whole and per frame. Baseline in the same run: the same GIF written by a
plain redraw-every-frame loop (``savefig`` per step), the way a naive renderer works, as a ratio.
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--segments", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    from core.data import DatasetReader
    from core.maps import load_map
    from core.render import SEGMENT_VIEW_M, _SegmentFigure, render_segment, render_segment_gif

    reader = DatasetReader(args.data)
    rng = np.random.default_rng(args.seed)
    picks = rng.choice(reader.split_indices("test"), size=min(args.segments, len(reader.split_indices("test"))),
                       replace=False)
    map_load = {}
    png, gif_frame, naive_frame = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in picks.tolist():
            seg = reader[i]
            if seg.map_id not in map_load:
                t0 = time.perf_counter()
                load_map(seg.map_id)
                map_load[seg.map_id] = time.perf_counter() - t0
            road_map = load_map(seg.map_id)
            t0 = time.perf_counter()
            render_segment(seg, Path(tmp) / "a.png", road_map=road_map)
            png.append(time.perf_counter() - t0)
            frames = len(range(0, seg.agents.num_steps, 3))
            t0 = time.perf_counter()
            render_segment_gif(seg, Path(tmp) / "a.gif", every=3, road_map=road_map)
            gif_frame.append((time.perf_counter() - t0) / frames)
            # naive baseline: rebuild nothing, but redraw and encode the whole figure for every frame
            from matplotlib.animation import PillowWriter

            fig = _SegmentFigure(seg, rollout=None, checks=None, view_m=SEGMENT_VIEW_M, view=None, road_map=road_map)
            fig.figure.set_dpi(72)
            t0 = time.perf_counter()
            writer = PillowWriter(fps=5)
            with writer.saving(fig.figure, str(Path(tmp) / "b.gif"), 72):
                for k in range(0, seg.agents.num_steps, 3):
                    fig.set_step(k)
                    writer.grab_frame()
            naive_frame.append((time.perf_counter() - t0) / frames)
            import matplotlib.pyplot as plt

            plt.close("all")
    out = {
        "command": shlex.join([Path(sys.executable).name, *sys.argv]),
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": _machine.machine_info("matplotlib", "pillow"),
        "segments": [reader[int(i)].segment_id for i in picks],
        "map_first_load_s": map_load,
        "png_s": {"mean": float(np.mean(png)), "p90": float(np.quantile(png, 0.9)), "max": float(np.max(png))},
        "gif_s_per_frame": {"mean": float(np.mean(gif_frame)), "max": float(np.max(gif_frame))},
        "naive_gif_s_per_frame": {"mean": float(np.mean(naive_frame)), "max": float(np.max(naive_frame))},
        "gif_speedup_over_naive": float(np.mean(naive_frame) / np.mean(gif_frame)),
        "budget_s_per_frame": 0.5,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    md = (f"# Render benchmark\n\nCommand: `{out['command']}` ({out['created']}), {len(png)} test segments.\n\n"
          "| what | mean s | worst s |\n|---|---:|---:|\n"
          f"| `render_segment` PNG, 120 dpi (map loaded) | {out['png_s']['mean']:.3f} | {out['png_s']['max']:.3f} |\n"
          f"| `render_segment_gif` per frame, 72 dpi (blitted, encoding included) | "
          f"{out['gif_s_per_frame']['mean']:.3f} | {out['gif_s_per_frame']['max']:.3f} |\n"
          f"| baseline: redraw the whole figure per frame | {out['naive_gif_s_per_frame']['mean']:.3f} | "
          f"{out['naive_gif_s_per_frame']['max']:.3f} |\n\n"
          f"GIF frames are {out['gif_speedup_over_naive']:.1f}x faster than the redraw-everything baseline; the "
          f"budget is {out['budget_s_per_frame']} s per frame.\n")
    args.out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
