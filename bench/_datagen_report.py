"""The report of ``bench/datagen.py``: the full dataset run's numbers (its manifest and log) and the markdown
of every phase."""

from __future__ import annotations

import json
import re
from pathlib import Path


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
