"""The segment dataset: Parquet shards + a manifest (``store``, ``builder``, ``reader``, the row ``schema``), the
generator (``generate``) and the migration from the format-1 .npy store (``convert``, ``legacy``)."""

from core.data.builder import ManifestBuilder, completed_units, scan_shards
from core.data.reader import DatasetReader, ray_dataset, segments_from_rows
from core.data.store import (
    SPLITS,
    DatasetError,
    ShardInfo,
    VerifyReport,
    code_version,
    load_manifest,
    shard_name_for_unit,
    verify,
    write_shard,
)

__all__ = [
    "SPLITS",
    "DatasetError",
    "DatasetReader",
    "ManifestBuilder",
    "ShardInfo",
    "VerifyReport",
    "code_version",
    "completed_units",
    "load_manifest",
    "ray_dataset",
    "scan_shards",
    "segments_from_rows",
    "shard_name_for_unit",
    "verify",
    "write_shard",
]
