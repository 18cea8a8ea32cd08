"""``planner data convert OLD NEW`` (format 1 -> the Parquet store) and ``planner data info DIR``."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

from core.data.builder import ManifestBuilder
from core.data.legacy import LegacyDataset
from core.data.store import DatasetError, filesystem, load_manifest, verify


def convert(old: str | os.PathLike, new: str | os.PathLike, *, check_sha256: bool = True,
            progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Write the format-1 dataset ``old`` as a Parquet dataset at ``new`` (local or fsspec URL); returns the new
    manifest. Resumable (shards already converted are skipped). Keeps shard names, their order, unit ids, splits,
    generator config, seed, code version and so the dataset id; every old file's sha256 is checked first."""
    src = LegacyDataset(old)
    m = src.manifest
    extra = {"converted_from": {"root": os.path.abspath(os.fspath(old)), "format_version": m["format_version"],
                                "dataset_id": m["dataset_id"], "created": m["created"],
                                "bytes_on_disk": m["bytes_on_disk"]}}
    with ManifestBuilder(new, m["generator_config"], m["seed"], m["code_version"], extra=extra) as builder:
        if builder.dataset_id != m["dataset_id"]:
            raise DatasetError(f"dataset id {m['dataset_id']!r} of {old} does not follow from its config, seed and "
                               f"code version (they give {builder.dataset_id!r}); refusing to relabel it")
        for k, shard in enumerate(src.shards):
            if not builder.has_shard(shard.name):
                segments, splits = src.shard_segments(k, check_sha256=check_sha256)
                builder.add_shard(shard.unit_id, segments, splits, name=shard.name)
            if progress:
                progress(k + 1, len(src.shards))
        new_manifest = builder.finalize()
    if new_manifest["num_segments"] != m["num_segments"] or new_manifest["counts"]["split"] != {
            s: m["counts"]["split"].get(s, 0) for s in new_manifest["counts"]["split"]}:
        raise DatasetError(f"converted counts {new_manifest['counts']['split']} differ from {m['counts']['split']}")
    return new_manifest


def info(root: str | os.PathLike, *, deep: bool = True) -> dict[str, Any]:
    """What ``planner data info`` prints: id, format, counts per split and town, size, and a verification
    (``deep``: every shard's sha256 and page checksums; raises :class:`DatasetError` naming the bad shard)."""
    t0 = time.perf_counter()
    report = verify(root, deep=deep)
    manifest, shards = load_manifest(root)
    fs, _ = filesystem(root)
    n = int(manifest["num_segments"])
    return {
        "root": os.fspath(root), "protocol": fs.protocol if isinstance(fs.protocol, str) else fs.protocol[0],
        "dataset_id": manifest["dataset_id"], "format": f"{manifest['format']} v{manifest['format_version']}",
        "created": manifest["created"], "code_version": manifest["code_version"], "seed": manifest["seed"],
        "generator": manifest["generator_config"].get("name"), "num_segments": n, "num_shards": len(shards),
        "counts": manifest["counts"], "bytes_on_disk": int(manifest["bytes_on_disk"]),
        "bytes_per_10k_segments": round(manifest["bytes_on_disk"] * 1e4 / n) if n else None,
        "converted_from": manifest.get("converted_from"),
        "verified": {"deep": report.deep, "shards": report.num_shards, "seconds": round(time.perf_counter() - t0, 2)},
    }


def format_info(d: dict[str, Any]) -> str:
    """``info`` as the text ``planner data info`` prints."""
    counts = d["counts"]
    towns = sorted(counts["map"])
    splits = [s for s in counts["split"] if counts["split"][s]]
    width = max([5, *(len(t) for t in towns)])
    lines = [f"{d['root']}: dataset {d['dataset_id']} ({d['format']}, {d['generator']!r} config, seed {d['seed']}, "
             f"code {d['code_version']}, created {d['created']})",
             f"{d['num_segments']} segments in {d['num_shards']} shards, {d['bytes_on_disk'] / 1e6:.1f} MB"
             + (f" ({d['bytes_per_10k_segments'] / 1e9:.3f} GB per 10k segments)" if d["num_segments"] else ""),
             "", f"{'town':<{width}} " + " ".join(f"{s:>11}" for s in [*splits, "total"])]
    for t in towns:
        row = [counts["split_map"].get(s, {}).get(t, 0) for s in splits]
        lines.append(f"{t:<{width}} " + " ".join(f"{v:>11}" for v in [*row, sum(row)]))
    lines.append(f"{'total':<{width}} " + " ".join(f"{counts['split'][s]:>11}" for s in splits)
                 + f" {d['num_segments']:>11}")
    if d.get("converted_from"):
        c = d["converted_from"]
        lines.append(f"\nconverted from {c['root']} (format v{c['format_version']}, {c['bytes_on_disk'] / 1e6:.1f} MB)")
    v = d["verified"]
    lines.append(f"\nverified: {v['shards']} shards, " + ("sha256 + page checksums + rows" if v["deep"] else
                                                          "sizes + footers") + f" ok ({v['seconds']} s)")
    return "\n".join(lines)
