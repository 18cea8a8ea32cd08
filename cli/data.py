"""``planner data convert OLD NEW`` and ``planner data info DIR``: the dataset store's own tools."""

from __future__ import annotations

import argparse
import json

from cli.args import dataset_root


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
