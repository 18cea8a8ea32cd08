"""``planner gen-data``, ``planner data convert OLD NEW`` and ``planner data info DIR``: make, migrate and inspect
demonstration datasets."""

from __future__ import annotations

import argparse
import json
import os

from cli.args import dataset_root, positive_int


def configure_gen_data(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, choices=("small", "full"),
                   help="small: a few episodes (tests, < 1 min); full: >= 30,000 training segments")
    p.add_argument("--out", required=True, type=dataset_root, metavar="DIR",
                   help="dataset root, a path or an fsspec URL such as s3://bucket/ds (resumes if present)")
    p.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1, metavar="N",
                   help="parallel episode workers (Ray; 1 runs inline)")
    p.add_argument("--ray-address", metavar="ADDR", help="an existing Ray cluster (default: start a local one)")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0); same seed, same dataset")


def run_gen_data(args: argparse.Namespace) -> int:
    import dataclasses
    import time

    from tqdm import tqdm

    from core.data.generate import CONFIGS, generate

    config = dataclasses.replace(CONFIGS[args.config], seed=args.seed)
    bar = tqdm(total=len(config.units()), unit="episode", dynamic_ncols=True)
    t0 = time.perf_counter()

    def progress(done: int, total: int, segments: int) -> None:
        bar.n = done
        bar.set_postfix(segments=segments, refresh=False)
        bar.refresh()

    manifest = generate(config, args.out, workers=args.workers, ray_address=args.ray_address, progress=progress)
    bar.close()
    counts = manifest["counts"]["split"]
    print(f"{args.out}: dataset {manifest['dataset_id']}, {manifest['num_segments']} segments "
          f"({', '.join(f'{k} {v}' for k, v in counts.items())}), {manifest['bytes_on_disk'] / 1e9:.2f} GB, "
          f"{time.perf_counter() - t0:.0f} s")
    return 0


def configure_convert(p: argparse.ArgumentParser) -> None:
    p.add_argument("old", type=dataset_root, metavar="OLD", help="a finalized format-1 dataset (.npy shards)")
    p.add_argument("new", type=dataset_root, metavar="NEW",
                   help="the Parquet dataset to write: a local path or an fsspec URL (resumes if present)")
    p.add_argument("--no-sha256", action="store_true",
                   help="skip checking every old file's sha256 before converting it (sizes are still checked)")


def run_convert(args: argparse.Namespace) -> int:
    import time

    from tqdm import tqdm

    from core.data.convert import convert, format_info, info

    t0 = time.perf_counter()
    bar = tqdm(unit="shard", dynamic_ncols=True)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    manifest = convert(args.old, args.new, check_sha256=not args.no_sha256, progress=progress)
    bar.close()
    old_bytes = manifest["converted_from"]["bytes_on_disk"]
    print(f"{args.old} -> {args.new}: {manifest['num_segments']} segments, {old_bytes / 1e9:.2f} GB -> "
          f"{manifest['bytes_on_disk'] / 1e9:.2f} GB ({manifest['bytes_on_disk'] / old_bytes:.1%}), "
          f"{time.perf_counter() - t0:.0f} s")
    print(format_info(info(args.new, deep=False)))
    return 0


def configure_info(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", type=dataset_root, metavar="DIR", help="a dataset root: local path or fsspec URL")
    p.add_argument("--shallow", action="store_true",
                   help="check sizes, footers and schemas only (default: also every shard's sha256 and page CRCs)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")


def run_info(args: argparse.Namespace) -> int:
    from core.data.convert import format_info, info

    report = info(args.root, deep=not args.shallow)
    print(json.dumps(report, indent=1, default=str) if args.json else format_info(report))
    return 0
