"""Benchmark the dataset store: the format-1 .npy store (before issue 15) vs the Parquet store, same segments.

    nice -n 19 python bench/dataset.py --source /work/main/data/full --shards 120 --batches 16 --random 100 \
        --out bench/results/dataset_120shards.json

``--shards`` should exceed the shards both readers keep open (``MAX_OPEN_SHARDS``, 32 each) as ``data/full``'s
332 train shards do: with 12 the old reader keeps every shard memory-mapped, which training on ``data/full``
never sees (each miss re-maps ~24 ``.npy`` files; more are not kept open because each holds a descriptor).

The source is a format-1 root or a Parquet root (finalized or still being generated: only complete shards are
read, a format-1 shard directory with its ``shard.json``, a Parquet shard under ``shards/``, which is complete
by construction); ``--shards`` of them, evenly spread over the sorted shard names (so over the towns), are the
corpus. The old
store is today's ``core/data/storage.py`` at ``--old-rev`` (git show; it is deleted from the tree), loaded as a
module, so both stores run in this one process on the same segments in memory:

* bytes per 10k segments: each store's bytes on disk for the corpus, scaled;
* write segments/s: ``write_shard`` of every corpus shard into a fresh temporary root (+ finalize), wall time;
* training read segments/s: the batches ``planner train`` builds (``training.data.SegmentExamples.batch``: read,
  feature packing, collate; example cache off), and the raw reads alone, in both orders of ``training.data``:
  ``uniform`` (``epoch_indices``, what training used before) and ``grouped`` (``GroupedSampler``, what
  ``StepBatches`` uses now; the new store's reader then keeps ``cache_groups`` decoded row groups). The
  headline ratio is new store + grouped order over old store + uniform order (training now vs before);
  ``--batches`` should cover a window (``WINDOW_GROUPS`` row groups = 512 segments = 16 batches of 32) so the
  grouped order reaches its steady state; every shard is touched once before timing (one-time costs such as the
  old reader's per-shard meta JSON, kept forever, are not timed);
* the same batches built by one DataLoader worker process ahead of the loop (``planner train --workers 1``):
  old store uniform, new store grouped; wall segments/s as the loop receives them, CPU of both processes;
* random access by segment id: ``reader[index_of[id]]`` for ``--random`` ids drawn uniformly, p50 / p90 ms.
Both roots are read right after writing (page cache warm for both). ``--variants`` also writes the Parquet store
with other zstd levels / row-group sizes (size and random-access p50 only).
Writes the JSON to ``--out`` and the markdown next to it; prints the markdown. Ratios are new / old.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import _machine  # bench/_machine.py
import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

OLD_REV = "da45839"          # the last commit with core/data/storage.py (format 1)


def old_storage(rev: str) -> types.ModuleType:
    src = subprocess.run(["git", "show", f"{rev}:core/data/storage.py"], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout
    mod = types.ModuleType("old_storage")
    mod.__file__ = str(REPO / "core" / "data" / "storage.py")     # its code_version() looks for the checkout
    sys.modules["old_storage"] = mod
    exec(compile(src, f"{rev}:core/data/storage.py", "exec"), mod.__dict__)
    return mod


def corpus(source: Path, shards: int) -> list[tuple[str, str | None, list, list[str]]]:
    """(shard name, unit id, segments, splits) of ``shards`` complete shards of ``source`` (format 1 or Parquet)."""
    from core.data.legacy import LegacyDataset, LegacyShard

    parquet = sorted((source / "shards").glob("*.parquet"))
    if parquet:
        return _parquet_corpus(parquet, shards)
    names = sorted(p.name for p in (source / "shards").iterdir() if (p / "shard.json").is_file())
    picks = [names[int(i)] for i in np.unique(np.linspace(0, len(names) - 1, min(shards, len(names))).astype(int))]
    reader = LegacyDataset.__new__(LegacyDataset)                  # no manifest while a generator still runs
    reader.root = source
    out = []
    for name in picks:
        rec = json.loads((source / "shards" / name / "shard.json").read_text())
        reader.shards = [LegacyShard(name, rec["unit_id"], rec["num_segments"], rec["files"])]
        segments, splits = reader.shard_segments(0, check_sha256=True)
        out.append((name, rec["unit_id"], segments, splits))
    return out


def _parquet_corpus(files: list[Path], shards: int) -> list[tuple[str, str | None, list, list[str]]]:
    import fsspec
    import pyarrow.parquet as pq

    from core.data.decode import from_table
    from core.data.store import check_shard

    picks = [files[int(i)] for i in np.unique(np.linspace(0, len(files) - 1, min(shards, len(files))).astype(int))]
    out = []
    for path in picks:
        name = path.name[: -len(".parquet")]
        info = check_shard(fsspec.filesystem("file"), str(path), name, deep=True)     # page CRCs, row invariants
        table = pq.read_table(path)
        out.append((name, info.unit_id, from_table(table), table.column("split").to_pylist()))
    return out


def write_old(storage, root: Path, shards) -> float:
    t0 = time.perf_counter()
    with storage.ManifestBuilder(root, {"bench": "dataset"}, 0, "bench") as b:
        for name, unit, segs, splits in shards:
            storage.write_shard(b.shards_dir, segs, name, splits, unit_id=unit)
        b.finalize()
    return time.perf_counter() - t0


def write_new(root: Path, shards) -> float:
    from core.data.builder import ManifestBuilder

    t0 = time.perf_counter()
    with ManifestBuilder(root, {"bench": "dataset"}, 0, "bench") as b:
        for name, unit, segs, splits in shards:
            b.add_shard(unit, segs, splits, name=name)
        b.finalize()
    return time.perf_counter() - t0


def random_access_ms(readers: dict, ids: list[str]) -> dict:
    """``reader[index of id]`` for every id, the stores alternating read by read (same load on both)."""
    index = {name: {str(sid): i for i, sid in enumerate(_all_ids(r))} for name, r in readers.items()}
    times: dict[str, list[float]] = {name: [] for name in readers}
    cpu: dict[str, list[float]] = {name: [] for name in readers}
    for sid in ids:
        for name, reader in readers.items():
            c, t0 = time.thread_time(), time.perf_counter()
            seg = reader[index[name][sid]]
            times[name].append(time.perf_counter() - t0)
            cpu[name].append(time.thread_time() - c)
            assert seg.segment_id == sid
    out = {}
    for name, t in times.items():
        ms, cpu_ms = 1e3 * np.array(t), 1e3 * np.array(cpu[name])
        out[name] = {"n": len(ids), "p50_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
                     "mean_ms": float(ms.mean()), "cpu_p50_ms": float(np.median(cpu_ms))}
    return out


def _all_ids(reader) -> list:
    if hasattr(reader, "segment_ids"):
        return list(reader.segment_ids())
    return [s for k in range(len(reader.shards)) for s in np.asarray(reader.shard_arrays(k)["segment_id"])]


def training_reads(readers: dict, batches: int, batch_size: int, horizon: int) -> dict:
    """The batches ``planner train`` builds, in both orders, batch by batch alternating between the stores and
    orders (same indices for both stores: the format-1 and Parquet roots hold the same shards in the same order);
    wall and process CPU time. ``readers``: {"old": .., "new": .., "new_grouped": a second reader of the new root
    (its row-group cache sized for the grouped order)}."""
    from core.maps import load_map
    from training.data import GroupedSampler, SegmentExamples, epoch_indices

    first = readers["old"]
    pool = first.split_indices("train")
    if len(pool) == 0:
        pool = np.arange(len(first))
    sampler = GroupedSampler(pool, readers["new"].row_groups()[pool])
    readers["new_grouped"].cache_row_groups = sampler.cache_groups(batch_size)
    orders = {"uniform": lambda seed, step: epoch_indices(seed, step, batch_size, pool),
              "grouped": lambda seed, step: sampler.indices(seed, step, batch_size)}
    runs = {("old", "uniform"): "old", ("new", "uniform"): "new", ("old", "grouped"): "old",
            ("new", "grouped"): "new_grouped"}
    examples = {name: SegmentExamples("unused", horizon, cache_size=0, reader=r) for name, r in readers.items()}
    first_of_town: dict[str, int] = {}
    for i in pool:
        first_of_town.setdefault(str(first[int(i)].map_id), int(i))
    for town in sorted(first_of_town):                                 # maps and their indexes built untimed
        load_map(town)
    for ex in examples.values():
        ex.batch(np.array(sorted(first_of_town.values())))
    for reader in readers.values():        # one-time costs untimed: every shard touched once (old: its meta JSON)
        for k in range(len(reader.shards)):
            reader[int(reader._starts[k])]
    _drop_caches(readers)                                               # no row group decoded before timing
    clocks = {run: {"batch_wall": 0.0, "batch_cpu": 0.0, "raw_wall": 0.0, "raw_cpu": 0.0} for run in runs}
    for step in range(batches):
        for run, name in runs.items():                                  # the batches (seed 1)
            idx = orders[run[1]](1, step)
            w, c = time.perf_counter(), time.process_time()
            examples[name].batch(idx)
            clocks[run]["batch_wall"] += time.perf_counter() - w
            clocks[run]["batch_cpu"] += time.process_time() - c
    _drop_caches(readers)
    for step in range(batches):
        for run, name in runs.items():                                  # raw reads of other batches (seed 2)
            idx = orders[run[1]](2, step)
            reader = readers[name]
            w, c = time.perf_counter(), time.process_time()
            for i in idx:
                reader[int(i)]
            clocks[run]["raw_wall"] += time.perf_counter() - w
            clocks[run]["raw_cpu"] += time.process_time() - c
    n = batches * batch_size
    out: dict = {"segments": n, "pool": len(pool), "window_groups": sampler.window,
                 "cache_row_groups_grouped": readers["new_grouped"].cache_row_groups, "shards": len(first.shards),
                 "open_shards_kept": {"old": sys.modules[type(first).__module__].MAX_OPEN_SHARDS,
                                      "new": sys.modules[type(readers["new"]).__module__].MAX_OPEN_SHARDS}}
    for (store, order), clock in clocks.items():
        out.setdefault(store, {})[order] = {
            f"{k.replace('_wall', '').replace('_cpu', '')}_segments_per_{'cpu_s' if k.endswith('cpu') else 's'}":
                n / v for k, v in clock.items()}
    return out


def worker_batches(reader, order: str, batches: int, batch_size: int, horizon: int) -> dict:
    """``StepBatches`` (seed 1, ``order``) built by one DataLoader worker process ahead of the loop
    (``step_loader(.., workers=1)``, ``planner train --workers 1``): wall segments/s as the loop receives them,
    and CPU per segment of both processes (the worker's from ``RUSAGE_CHILDREN`` once it has exited)."""
    import resource

    from core.maps import load_map
    from training.data import SegmentExamples, StepBatches, step_loader

    pool = reader.split_indices("train")
    if len(pool) == 0:
        pool = np.arange(len(reader))
    examples = SegmentExamples("unused", horizon, cache_size=0, reader=reader)
    for town in sorted({str(reader[int(i)].map_id) for i in pool[:: max(len(pool) // 64, 1)]}):
        examples._maps[town] = load_map(town)                       # inherited by the forked worker
    _drop_caches({"r": reader})
    step_batches = StepBatches(examples, pool, batch_size, seed=1, steps=batches, order=order)

    def children_cpu() -> float:
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        return ru.ru_utime + ru.ru_stime

    w, c, cc = time.perf_counter(), time.process_time(), children_cpu()
    got = sum(len(b.segment_ids) for b in step_loader(step_batches, 0, workers=1))
    wall, cpu = time.perf_counter() - w, time.process_time() - c + children_cpu() - cc
    return {"segments": got, "batch_segments_per_s": got / wall, "batch_segments_per_cpu_s": got / cpu,
            "wall_s": wall, "cpu_s": cpu}


def _drop_caches(readers: dict) -> None:
    for r in readers.values():
        if isinstance(getattr(r, "_groups", None), dict):
            r._groups.clear()


def variants(shards, ids: list[str]) -> list[dict]:
    import core.data.store as store
    from core.data.reader import DatasetReader

    rows = []
    saved = (store.ZSTD_LEVEL, store.ROW_GROUP_SEGMENTS)
    try:
        for level, group in ((1, 8), (3, 8), (6, 8), (9, 8), (6, 1), (6, 2), (6, 4), (6, 16), (6, 32)):
            store.ZSTD_LEVEL, store.ROW_GROUP_SEGMENTS = level, group
            with tempfile.TemporaryDirectory(dir=REPO / "data") as tmp:
                seconds = write_new(Path(tmp) / "v", shards)
                reader = DatasetReader(Path(tmp) / "v")
                rows.append({"zstd_level": level, "row_group_segments": group,
                             "bytes": int(reader.manifest["bytes_on_disk"]), "write_s": seconds,
                             "random_access": random_access_ms({"v": reader}, ids)["v"]})
    finally:
        store.ZSTD_LEVEL, store.ROW_GROUP_SEGMENTS = saved
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", type=Path, required=True, help="a format-1 dataset root")
    p.add_argument("--shards", type=int, default=12)
    p.add_argument("--old-rev", default=OLD_REV)
    p.add_argument("--random", type=int, default=300, help="random-access reads per store")
    p.add_argument("--batches", type=int, default=6)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--variants", action="store_true")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "dataset.json")
    args = p.parse_args()

    from core.data.reader import DatasetReader

    storage = old_storage(args.old_rev)
    shards = corpus(args.source, args.shards)
    n = sum(len(s[2]) for s in shards)
    rng = np.random.default_rng(0)
    all_ids = [seg.segment_id for s in shards for seg in s[2]]
    ids = [all_ids[i] for i in rng.integers(0, n, size=args.random)]
    (REPO / "data").mkdir(exist_ok=True)
    result: dict = {"command": "python bench/" + " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
                    "machine": _machine.machine_info("pyarrow", "fsspec", "torch"), "old_rev": args.old_rev,
                    "corpus": {"source": str(args.source), "shards": [s[0] for s in shards], "segments": n,
                               "mean_agents": float(np.mean([seg.agents.num_agents for s in shards for seg in s[2]]))}}
    with tempfile.TemporaryDirectory(dir=REPO / "data") as tmp:
        roots = {"old": Path(tmp) / "old", "new": Path(tmp) / "new"}
        write_s = {"old": write_old(storage, roots["old"], shards), "new": write_new(roots["new"], shards)}
        readers = {"old": storage.DatasetReader(roots["old"]), "new": DatasetReader(roots["new"]),
                   "new_grouped": DatasetReader(roots["new"])}
        for i in rng.integers(0, n, size=20):                       # same segments from both
            a, b = readers["old"][int(i)], readers["new"][int(i)]
            assert a.segment_id == b.segment_id and np.array_equal(a.agents.x, b.agents.x, equal_nan=True)
        access = random_access_ms({k: readers[k] for k in ("old", "new")}, ids)
        training = training_reads(readers, args.batches, args.batch_size, args.horizon)
        result["training_setup"] = {k: training.pop(k) for k in list(training) if k not in ("old", "new")}
        for name, order in (("old", "uniform"), ("new", "grouped")):     # what training used before / uses now
            training[name]["worker"] = worker_batches(readers[name], order, args.batches, args.batch_size,
                                                      args.horizon)
        for name in ("old", "new"):
            reader = readers[name]
            size = int(reader.manifest["bytes_on_disk"])
            result[name] = {"bytes": size, "bytes_per_10k_segments": size * 1e4 / n,
                            "write_segments_per_s": n / write_s[name], "write_s": write_s[name],
                            "random_access": access[name], "training": training[name]}
        shutil.rmtree(roots["old"])
    o, w = result["old"], result["new"]
    result["ratios_new_over_old"] = {
        "bytes": w["bytes"] / o["bytes"], "write_segments_per_s": w["write_segments_per_s"] / o["write_segments_per_s"],
        **{f"training_{order}_{k}": w["training"][order][k] / o["training"][order][k]
           for order in ("uniform", "grouped") for k in o["training"][order]},
        **{f"training_now_over_before_{k}": w["training"]["grouped"][k] / o["training"]["uniform"][k]
           for k in o["training"]["uniform"]},
        **{f"training_worker_{k}": w["training"]["worker"][k] / o["training"]["worker"][k]
           for k in ("batch_segments_per_s", "batch_segments_per_cpu_s")},
        "random_access_p50": w["random_access"]["p50_ms"] / o["random_access"]["p50_ms"],
        "random_access_cpu_p50": w["random_access"]["cpu_p50_ms"] / max(o["random_access"]["cpu_p50_ms"], 1e-6),
    }
    if args.variants:
        result["variants"] = variants(shards, ids[:100])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    md = markdown(result)
    args.out.with_suffix(".md").write_text(md)
    print(md)


def markdown(r: dict) -> str:
    o, w, q = r["old"], r["new"], r["ratios_new_over_old"]
    lines = [f"# Dataset store: format 1 (.npy, {r['old_rev']}) vs Parquet", "", f"`{r['command']}`", "",
             f"Corpus: {r['corpus']['segments']} segments ({len(r['corpus']['shards'])} shards of "
             f"{r['corpus']['source']}, {r['corpus']['mean_agents']:.1f} agents on average); machine load at start "
             f"{r['machine']['loadavg_at_start']}.", "",
             "| | old (.npy) | new (Parquet) | new / old |", "|---|---|---|---|",
             f"| bytes per 10k segments | {o['bytes_per_10k_segments'] / 1e9:.3f} GB | "
             f"{w['bytes_per_10k_segments'] / 1e9:.3f} GB | {q['bytes']:.3f} |",
             f"| write segments/s | {o['write_segments_per_s']:.0f} | {w['write_segments_per_s']:.0f} | "
             f"{q['write_segments_per_s']:.2f} |",
             *(f"| {label}, {order} order | {o['training'][order][k]:.1f} | {w['training'][order][k]:.1f} | "
               f"{q[f'training_{order}_{k}']:.2f} |"
               for k, label in (("batch_segments_per_s", "training batches, segments/s (read + pack + collate)"),
                                ("batch_segments_per_cpu_s", "training batches, segments per CPU s"),
                                ("raw_segments_per_s", "raw reads, segments/s"),
                                ("raw_segments_per_cpu_s", "raw reads, segments per CPU s"))
               for order in ("uniform", "grouped")),
             *(f"| training batches in 1 worker process, {label} (old uniform, new grouped) | "
               f"{o['training']['worker'][k]:.1f} | {w['training']['worker'][k]:.1f} | "
               f"{q[f'training_worker_{k}']:.2f} |"
               for k, label in (("batch_segments_per_s", "segments/s"),
                                ("batch_segments_per_cpu_s", "segments per CPU s (both processes)"))),
             f"| random access by id, p50 ms (p90) | {o['random_access']['p50_ms']:.2f} "
             f"({o['random_access']['p90_ms']:.2f}) | {w['random_access']['p50_ms']:.2f} "
             f"({w['random_access']['p90_ms']:.2f}) | {q['random_access_p50']:.2f} |",
             f"| random access by id, CPU p50 ms | {o['random_access']['cpu_p50_ms']:.2f} | "
             f"{w['random_access']['cpu_p50_ms']:.2f} | {q['random_access_cpu_p50']:.2f} |",
             "", "**Training now vs before** (new store + grouped order, `StepBatches`' default, over old store + "
             "uniform order, what training used before): batches "
             f"{q['training_now_over_before_batch_segments_per_cpu_s']:.2f}x the segments per CPU s "
             f"({q['training_now_over_before_batch_segments_per_s']:.2f}x wall), raw reads "
             f"{q['training_now_over_before_raw_segments_per_cpu_s']:.2f}x per CPU s. "
             f"{r['training_setup']['segments']} segments per run of a train pool of {r['training_setup']['pool']}; "
             "grouped order: windows of "
             f"{r['training_setup']['window_groups']} row groups, the new reader keeping "
             f"{r['training_setup']['cache_row_groups_grouped']} decoded. {r['training_setup']['shards']} shards; the "
             f"readers keep {r['training_setup']['open_shards_kept']['old']} (old) and "
             f"{r['training_setup']['open_shards_kept']['new']} (new) shards open, every shard touched once before "
             "timing (one-time costs untimed).",
             "", "Wall-clock rows depend on the machine's load (shared; the stores alternate read by read and batch "
             "by batch, so both see the same load); the CPU rows are this process's CPU time."]
    if "variants" in r:
        lines += ["", "Parquet variants (same corpus):", "", "| zstd level | segments per row group | bytes / old | "
                  "write s | random access p50 ms |", "|---|---|---|---|---|"]
        lines += [f"| {v['zstd_level']} | {v['row_group_segments']} | {v['bytes'] / o['bytes']:.3f} | "
                  f"{v['write_s']:.2f} | {v['random_access']['p50_ms']:.2f} |" for v in r["variants"]]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
