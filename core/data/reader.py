"""Reading a finalized dataset (``core.data.store``'s layout): random access, splits, whole shards, Ray Data.

Segment ``i`` is in global order: shards in manifest order (sorted by name), segments in shard order — the same
order as the format-1 store, so a converted dataset keeps every index (and every test set drawn from them).
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from core.data.decode import DECODE_COLUMNS, Block, from_table
from core.data.store import (
    SPLITS,
    DatasetError,
    ShardInfo,
    check_files,
    filesystem,
    load_manifest,
    open_parquet,
)
from core.scene import Segment

MAX_OPEN_SHARDS = 32     # Parquet files kept open at once (each holds a descriptor or a memory map)
MAX_ROW_GROUPS = 16      # decoded row groups kept by default (a neighbour of the segment just read is then free)


class DatasetReader:
    """Random access to the segments of a finalized dataset (local path or fsspec URL).

    At open: the manifest (schema, own checksum) and every shard's presence and size are checked (one listing);
    a shard's footer is read when it is first touched, its pages' CRCs on every read; :func:`verify` hashes files.
    Picklable, and safe across ``fork``: a process reopens its own files.
    """

    def __init__(self, root: str | os.PathLike, cache_row_groups: int = MAX_ROW_GROUPS):
        self.root = os.fspath(root)
        self.cache_row_groups = cache_row_groups        # decoded row groups kept (LRU); a sampler may raise it
        self.fs, self._path = filesystem(root)
        self.manifest, self.shards = load_manifest(root)
        check_files(self.fs, self._path, self.shards)
        self._starts = np.zeros(len(self.shards) + 1, np.int64)
        self._starts[1:] = np.cumsum([s.num_segments for s in self.shards])
        self._split_of: np.ndarray | None = None
        self._ids: np.ndarray | None = None
        self._index_of: dict[str, int] | None = None
        self._row_groups: np.ndarray | None = None
        self._reset()

    def _reset(self) -> None:
        self._pid = os.getpid()
        self._files: OrderedDict[int, pq.ParquetFile] = OrderedDict()
        self._footers: dict[int, pq.FileMetaData] = {}   # kept after a file is closed: a reopen parses none
        self._groups: OrderedDict[tuple[int, int], Block] = OrderedDict()
        self._group_starts: dict[int, np.ndarray] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for k in ("_files", "_footers", "_groups", "_group_starts", "fs"):
            state.pop(k)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.fs, _ = filesystem(self.root)
        self._reset()

    @property
    def dataset_id(self) -> str:
        return str(self.manifest["dataset_id"])

    def __len__(self) -> int:
        return int(self._starts[-1])

    def locate(self, i: int) -> tuple[int, int]:
        """(shard index, index within the shard) of global segment ``i`` (negative counts from the end)."""
        n = len(self)
        if not isinstance(i, int | np.integer):
            raise TypeError(f"segment index must be an int, got {type(i).__name__}")
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"segment index {i} out of range for {n} segments")
        k = int(np.searchsorted(self._starts, i, side="right")) - 1
        return k, int(i - self._starts[k])

    # -- files and row groups

    def _file(self, k: int) -> pq.ParquetFile:
        if self._pid != os.getpid():                      # forked: never share a file position with the parent
            self._reset()
        if k in self._files:
            self._files.move_to_end(k)
            return self._files[k]
        info = self.shards[k]
        footer = self._footers.get(k)
        pf = open_parquet(self.fs, f"{self._path}/{info.file}", shard=info.name, metadata=footer)
        if footer is None:
            md = pf.metadata
            if md.num_rows != info.num_segments or md.num_row_groups != info.num_row_groups:
                raise DatasetError(f"{md.num_rows} rows in {md.num_row_groups} row groups, the manifest says "
                                   f"{info.num_segments} in {info.num_row_groups}", shard=info.name, file=info.file)
            rows = [md.row_group(g).num_rows for g in range(md.num_row_groups)]
            self._group_starts[k] = np.concatenate([[0], np.cumsum(rows)]).astype(np.int64)
            self._footers[k] = md
        self._files[k] = pf
        while len(self._files) > MAX_OPEN_SHARDS:       # the footers and group starts stay
            self._files.popitem(last=False)
        return pf

    def _group(self, k: int, g: int) -> Block:
        key = (k, g)
        if key in self._groups:
            self._groups.move_to_end(key)
            return self._groups[key]
        info = self.shards[k]
        try:
            block = Block(self._file(k).read_row_group(g, columns=DECODE_COLUMNS, use_threads=False))  # threads: slower
        except (OSError, pa.ArrowException) as e:
            raise DatasetError(f"cannot read row group {g}: {e}", shard=info.name, file=info.file) from e
        self._groups[key] = block
        while len(self._groups) > max(self.cache_row_groups, 1):
            self._groups.popitem(last=False)
        return block

    def shard_table(self, k: int, columns: Sequence[str] | None = None) -> pa.Table:
        """Shard ``k`` as one Arrow table (``columns``: a subset), for vectorised readers."""
        info = self.shards[k]
        try:
            return self._file(k).read(columns=list(columns) if columns is not None else None, use_threads=False)
        except (OSError, pa.ArrowException) as e:
            raise DatasetError(f"cannot read: {e}", shard=info.name, file=info.file) from e

    # -- segments

    def _starts_of(self, k: int) -> np.ndarray:
        if self._pid != os.getpid() or k not in self._group_starts:
            self._file(k)
        return self._group_starts[k]

    def __getitem__(self, i: int) -> Segment:
        k, j = self.locate(i)
        starts = self._starts_of(k)
        g = int(np.searchsorted(starts, j, side="right")) - 1
        return self._group(k, g).segment(j - int(starts[g]))

    def row_groups(self) -> np.ndarray:
        """(N,) int64 dataset-wide number of the Parquet row group holding each segment, in global order (reads
        every shard's footer once). Segments of one row group decode together: a sampler that visits them close
        in time (``training.data.GroupedSampler``) decodes each group once."""
        if self._row_groups is None:
            parts, first = [], 0
            for k in range(len(self.shards)):
                starts = self._starts_of(k)
                parts.append(first + np.repeat(np.arange(len(starts) - 1), np.diff(starts)))
                first += len(starts) - 1
            self._row_groups = np.concatenate(parts).astype(np.int64) if parts else np.zeros(0, np.int64)
        return self._row_groups

    def shard_segments(self, k: int) -> list[Segment]:
        """Every segment of shard ``k``, in order (one read, one decode)."""
        return from_table(self.shard_table(k, DECODE_COLUMNS))

    def __iter__(self) -> Iterator[Segment]:
        for k in range(len(self.shards)):
            yield from self.shard_segments(k)

    def splits(self) -> np.ndarray:
        """(N,) split name of every segment, in global order (a single-split shard is not even opened)."""
        if self._split_of is None:
            parts = []
            for k, info in enumerate(self.shards):
                if info.split in SPLITS:
                    parts.append(np.full(info.num_segments, info.split, dtype="<U11"))
                elif info.num_segments:
                    col = self.shard_table(k, ["split"]).column("split").to_pylist()
                    parts.append(np.array(col, dtype="<U11"))
            self._split_of = np.concatenate(parts) if parts else np.zeros(0, "<U11")
        return self._split_of

    def split_indices(self, split: str) -> np.ndarray:
        """(n,) int64 global indices of the segments in ``split``, ascending."""
        if split not in SPLITS:
            raise DatasetError(f"unknown split {split!r}; splits are {SPLITS}")
        return np.flatnonzero(self.splits() == split).astype(np.int64)

    def iter_split(self, split: str) -> Iterator[Segment]:
        for i in self.split_indices(split):
            yield self[int(i)]

    def segment_ids(self) -> np.ndarray:
        """(N,) segment id of every segment, in global order (reads one column of every shard once)."""
        if self._ids is None:
            parts = [np.array(self.shard_table(k, ["segment_id"]).column("segment_id").to_pylist(), dtype=object)
                     for k in range(len(self.shards))]
            self._ids = np.concatenate(parts) if parts else np.zeros(0, dtype=object)
        return self._ids

    def index_of(self, segment_id: str) -> int:
        """Global index of the segment ``segment_id`` (KeyError if there is none)."""
        if self._index_of is None:
            self._index_of = {str(s): i for i, s in enumerate(self.segment_ids())}
        return self._index_of[segment_id]

    def shard_urls(self) -> list[str]:
        """Full paths/URLs of the manifest's shard files, in global order (for pyarrow, pandas, Ray Data)."""
        prefix = self.root.rstrip("/")
        return [f"{prefix}/{info.file}" for info in self.shards]


def ray_dataset(root: str | os.PathLike, columns: Sequence[str] | None = None, **read_kwargs: Any):
    """The dataset as a ``ray.data.Dataset`` (one row per segment, ``core.data.schema``'s columns), read by Ray
    Data's own Parquet reader from exactly the manifest's shards. Needs ``ray[data]`` and a running or local Ray."""
    import ray.data

    reader = DatasetReader(root)
    return ray.data.read_parquet(reader.shard_urls(), columns=list(columns) if columns else None, **read_kwargs)


def segments_from_rows(batch: pa.Table | dict) -> list[Segment]:
    """A Ray Data batch (``batch_format="pyarrow"``) or any table of the format's rows -> ``Segment`` objects."""
    table = batch if isinstance(batch, pa.Table) else pa.table(batch)
    return from_table(table)


__all__ = ["MAX_OPEN_SHARDS", "DatasetReader", "ShardInfo", "ray_dataset", "segments_from_rows"]
