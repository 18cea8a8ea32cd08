"""The on-disk segment dataset: sharded, memory-mapped storage (``storage``) and its generator (``generate``)."""

from core.data.storage import (
    SPLITS,
    DatasetError,
    DatasetReader,
    ManifestBuilder,
    ShardInfo,
    VerifyReport,
    completed_units,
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
    "completed_units",
    "load_manifest",
    "shard_name_for_unit",
    "verify",
    "write_shard",
]
