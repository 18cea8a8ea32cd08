"""The segment dataset on disk (or object storage): Parquet shards (one per work unit) + a JSON manifest.

Layout (``root`` is a local path or an fsspec URL: ``s3://bucket/ds``, ``gs://…``, ``memory://ds`` in tests)::

    <root>/
      manifest.json        dataset id, created, generator config, seed, code version, counts, shards (name, unit,
                           counts, row groups, bytes, sha256), its own checksum; written last, atomically
      generation.json      config + seed + code version pinned by the first generator run (resume guard)
      .writer.lock         flock held by the one ManifestBuilder writing a local root
      _tmp/                shards being written (a kill leaves them here; resume removes them)
      corrupt/             complete-looking shards that failed their checks on resume, moved aside
      shards/<name>.parquet  a complete shard: one row per segment (``core.data.schema``), zstd, page checksums,
                           ``ROW_GROUP_SEGMENTS`` segments per row group, the shard's record in the footer

A shard appears under ``shards/`` only complete: it is written into ``_tmp/``, fsynced (local) and renamed (an
object store's PUT is atomic the same way), so ``shards/`` is always safe to hand to pyarrow, pandas or Ray Data.
Integrity: every Parquet page carries a CRC32 (checked on every read), the footer holds the shard's record
(name, unit, counts), and the manifest holds each file's size and sha256 (``verify(deep=True)`` recomputes them).
Every problem raises :class:`DatasetError` naming the shard and file.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import subprocess
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import fsspec
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from core.data.schema import SCHEMA, STATE_FIELDS, check_table, to_record_batch
from core.errors import PlannerError
from core.scene import SEGMENT_STEPS, Segment

log = logging.getLogger(__name__)

FORMAT_NAME = "mgail-segments"
FORMAT_VERSION = 2                     # 1: memory-mapped .npy shards (read only by core.data.legacy, for convert)
SPLITS = ("train", "val", "test", "unseen_town")
ROW_GROUP_SEGMENTS = 8                 # random access decodes one row group; bench/dataset.py --variants
ZSTD_LEVEL = 3                         # zstd's default; levels 1-9 are within 5 % in size (bench/dataset.py)
FOOTER_KEY = b"mgail.shard"

MANIFEST_FILE = "manifest.json"
GENERATION_FILE = "generation.json"
LOCK_FILE = ".writer.lock"
SHARDS_DIR = "shards"
TMP_DIR = "_tmp"
CORRUPT_DIR = "corrupt"
SHARD_SUFFIX = ".parquet"

_SHARD_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
_INT64 = np.iinfo(np.int64)


class DatasetError(PlannerError):
    """The dataset is missing, malformed or corrupt, or a write would break its invariants.

    ``shard`` and ``file`` name the culprit where there is one (both also appear in the message)."""

    code = "dataset_invalid"

    def __init__(self, message: str, *, shard: str | None = None, file: str | None = None):
        self.shard = shard
        self.file = file
        where = [f"shard {shard!r}"] if shard is not None else []
        if file is not None:
            where.append(f"file {file!r}")
        super().__init__(f"{', '.join(where)}: {message}" if where else message)


@dataclass(frozen=True)
class ShardInfo:
    """A shard's record: in its footer (without bytes/sha256) and in the manifest (with them)."""

    name: str
    unit_id: str | None
    num_segments: int
    split_counts: dict[str, int]
    map_counts: dict[str, int]
    num_row_groups: int = 0
    bytes: int = 0
    sha256: str | None = None

    @property
    def file(self) -> str:
        return f"{SHARDS_DIR}/{self.name}{SHARD_SUFFIX}"

    @property
    def split(self) -> str:
        """The shard's split, or ``"mixed"`` when its segments belong to several (``"empty"`` for none)."""
        present = [s for s, n in self.split_counts.items() if n]
        return present[0] if len(present) == 1 else ("empty" if not present else "mixed")

    def footer_json(self) -> dict[str, Any]:
        return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "name": self.name, "unit_id": self.unit_id,
                "num_segments": self.num_segments, "split_counts": dict(self.split_counts),
                "map_counts": dict(self.map_counts), "num_steps": SEGMENT_STEPS}

    def to_json(self) -> dict[str, Any]:
        return {**self.footer_json(), "file": self.file, "split": self.split, "num_row_groups": self.num_row_groups,
                "bytes": self.bytes, "sha256": self.sha256}

    @classmethod
    def from_json(cls, obj: Any, *, where: str) -> ShardInfo:
        """Parse and type-check a footer or manifest record; ``where`` names the source in errors."""
        name = obj.get("name") if isinstance(obj, dict) and isinstance(obj.get("name"), str) else None
        try:
            if not isinstance(obj, dict):
                raise TypeError("not an object")
            if obj.get("format") != FORMAT_NAME or obj.get("format_version") != FORMAT_VERSION:
                raise TypeError(f"format {obj.get('format')!r} v{obj.get('format_version')!r}")
            if not isinstance(name, str) or not _SHARD_NAME_RE.match(name):
                raise TypeError(f"bad shard name {name!r}")
            n = obj["num_segments"]
            if not isinstance(n, int) or isinstance(n, bool) or n < 0:
                raise TypeError("num_segments must be a non-negative int")
            unit_id = obj["unit_id"]
            if unit_id is not None and not isinstance(unit_id, str):
                raise TypeError("unit_id must be a string or null")
            split_counts = {str(k): int(v) for k, v in obj["split_counts"].items()}
            map_counts = {str(k): int(v) for k, v in obj["map_counts"].items()}
            if unknown := set(split_counts) - set(SPLITS):
                raise TypeError(f"unknown splits {sorted(unknown)}")
            if sum(split_counts.values()) != n or sum(map_counts.values()) != n:
                raise TypeError("split/map counts do not add up to num_segments")
            info = cls(name=name, unit_id=unit_id, num_segments=n, split_counts=split_counts, map_counts=map_counts)
            if where == MANIFEST_FILE:
                sha, size, groups = obj["sha256"], obj["bytes"], obj["num_row_groups"]
                if not isinstance(sha, str) or len(sha) != 64 or not isinstance(size, int) or size <= 0:
                    raise TypeError("bad sha256/bytes")
                if not isinstance(groups, int) or groups < 0:
                    raise TypeError("bad num_row_groups")
                info = replace(info, sha256=sha, bytes=size, num_row_groups=groups)
            return info
        except (KeyError, TypeError, AttributeError, ValueError) as e:
            raise DatasetError(f"malformed shard record in {where}: {e!r}", shard=name,
                               file=MANIFEST_FILE if where == MANIFEST_FILE else
                               f"{SHARDS_DIR}/{name}{SHARD_SUFFIX}") from None


@dataclass(frozen=True)
class VerifyReport:
    num_shards: int
    num_segments: int
    bytes_on_disk: int
    deep: bool


# ---------------------------------------------------------------------------------------------------- paths, json


def filesystem(root: str | os.PathLike) -> tuple[fsspec.AbstractFileSystem, str]:
    """(fsspec filesystem, path inside it) of a dataset root: a local path or any fsspec URL."""
    fs, path = fsspec.core.url_to_fs(os.fspath(root))
    return fs, path.rstrip("/") or "/"


def is_local(fs: fsspec.AbstractFileSystem) -> bool:
    return "file" in (fs.protocol if isinstance(fs.protocol, tuple) else (fs.protocol,))


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _json_roundtrips(obj: Any) -> bool:
    try:
        return json.loads(json.dumps(obj, allow_nan=False)) == obj
    except (TypeError, ValueError):
        return False


def _move(fs: fsspec.AbstractFileSystem, src: str, dst: str) -> None:
    """Rename ``src`` to ``dst``: atomic and durable on a local disk; an object store's copy is one PUT."""
    if is_local(fs):
        os.replace(src, dst)
        with contextlib.suppress(OSError):
            fd = os.open(os.path.dirname(dst), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    else:
        fs.mv(src, dst)


def write_bytes_atomic(fs: fsspec.AbstractFileSystem, path: str, data: bytes) -> None:
    tmp = f"{path}.{os.getpid()}.tmp"
    with fs.open(tmp, "wb") as f:
        f.write(data)
        if is_local(fs):
            f.flush()
            os.fsync(f.fileno())
    _move(fs, tmp, path)


def read_json(fs: fsspec.AbstractFileSystem, path: str, *, shard: str | None, file: str) -> Any:
    try:
        return json.loads(fs.cat_file(path))
    except FileNotFoundError:
        raise DatasetError("file is missing", shard=shard, file=file) from None
    except (ValueError, UnicodeDecodeError) as e:
        raise DatasetError(f"not valid JSON: {e}", shard=shard, file=file) from None


def sha256_of(fs: fsspec.AbstractFileSystem, path: str) -> str:
    with fs.open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def code_version() -> str:
    """``git describe --always --dirty`` of the checkout holding this package, else the installed version."""
    repo = Path(__file__).resolve().parents[2]
    if (repo / ".git").exists():
        try:
            out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], cwd=repo, check=True,
                                 capture_output=True, text=True, timeout=10)
            if out.stdout.strip():
                return f"git:{out.stdout.strip()}"
        except (OSError, subprocess.SubprocessError):
            pass
    try:
        from importlib.metadata import version

        return f"pkg:{version('mgail-planner')}"
    except Exception:  # not installed: still write a dataset, and say so
        return "unknown"


def dataset_id_for(generator_config: Mapping[str, Any], seed: int, code_ver: str) -> str:
    """Hash of generator config + code version + seed: same inputs, same id.

    The id names the content, not the encoding: it hashes format version 1 as it always did, so a dataset
    converted from the .npy store (``planner data convert``) keeps its id, and models trained on it still match."""
    body = {"format": FORMAT_NAME, "format_version": 1, "generator_config": dict(generator_config),
            "seed": int(seed), "code_version": code_ver}
    return hashlib.sha256(_canonical(body)).hexdigest()[:16]


def shard_name_for_unit(unit_id: str) -> str:
    """Deterministic, filesystem-safe shard name for a work unit: readable prefix + hash of the full id."""
    if not isinstance(unit_id, str) or not unit_id:
        raise DatasetError(f"unit id must be a non-empty string, got {unit_id!r}")
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", unit_id).strip("._-")[:80] or "unit"
    return f"{safe}-{hashlib.sha256(unit_id.encode()).hexdigest()[:12]}"


# ---------------------------------------------------------------------------------------------------- writing


def _check_segments(segments: Sequence[Segment], splits: Sequence[str]) -> None:
    seen: set[str] = set()
    for i, seg in enumerate(segments):
        if not isinstance(seg, Segment):
            raise DatasetError(f"item {i} is a {type(seg).__name__}, not a Segment")
        try:
            seg.validate()
        except ValueError as e:
            raise DatasetError(f"segment {seg.segment_id!r} is invalid: {e}") from e
        for name in ("segment_id", "map_id", "run_id"):
            v = getattr(seg, name)
            if not isinstance(v, str) or not v:
                raise DatasetError(f"segment {i}: {name} must be a non-empty string, got {v!r}")
        for name in ("seed", "start_step", "ego_index"):
            v = getattr(seg, name)
            if not isinstance(v, int | np.integer) or not _INT64.min <= int(v) <= _INT64.max:
                raise DatasetError(f"segment {seg.segment_id!r}: {name} must be an int64, got {v!r}")
        for name in STATE_FIELDS:
            if getattr(seg.agents, name).dtype != np.float32:
                raise DatasetError(f"segment {seg.segment_id!r}: agents.{name} must be float32 (storage precision, "
                                   f"AgentTrajectories.as_float32), got {getattr(seg.agents, name).dtype}")
        if not isinstance(seg.meta, dict) or not _json_roundtrips(seg.meta):
            raise DatasetError(f"segment {seg.segment_id!r}: meta must survive a JSON round trip (str keys; "
                               "lists, not tuples; no numpy values or NaN)")
        if seg.segment_id in seen:
            raise DatasetError(f"duplicate segment id {seg.segment_id!r} in one shard")
        seen.add(seg.segment_id)
    for sp in splits:
        if sp not in SPLITS:
            raise DatasetError(f"unknown split {sp!r}; splits are {SPLITS}")


def write_shard(shards_dir: str | os.PathLike, segments: Sequence[Segment], shard_name: str,
                splits: str | Sequence[str], *, unit_id: str | None = None) -> ShardInfo:
    """Write ``segments`` as ``shards_dir/shard_name.parquet``, atomically; returns its record.

    ``shards_dir`` is ``<root>/shards`` (local or fsspec URL). ``splits``: one split for all segments or one per
    segment. The file is written into ``<root>/_tmp/``, fsynced and renamed into place: a kill at any point
    leaves either nothing or a file in ``_tmp/`` (which resume removes). Safe from several processes at once for
    distinct names. Raises :class:`DatasetError` if the shard exists already or a segment cannot be stored exactly.
    """
    if not _SHARD_NAME_RE.match(shard_name):
        raise DatasetError(f"bad shard name {shard_name!r}: use [A-Za-z0-9_.-]")
    segments = list(segments)
    split_list = [splits] * len(segments) if isinstance(splits, str) else list(splits)
    if len(split_list) != len(segments):
        raise DatasetError(f"{len(split_list)} splits for {len(segments)} segments", shard=shard_name)
    _check_segments(segments, split_list)
    fs, shards_path = filesystem(shards_dir)
    final = f"{shards_path}/{shard_name}{SHARD_SUFFIX}"
    if fs.exists(final):
        raise DatasetError("shard exists already; remove it to rewrite", shard=shard_name)
    tmp_dir = f"{shards_path.rsplit('/', 1)[0]}/{TMP_DIR}"
    fs.makedirs(tmp_dir, exist_ok=True)
    fs.makedirs(shards_path, exist_ok=True)
    info = ShardInfo(name=shard_name, unit_id=unit_id, num_segments=len(segments),
                     split_counts=dict(sorted(Counter(split_list).items())),
                     map_counts=dict(sorted(Counter(seg.map_id for seg in segments).items())))
    table = pa.Table.from_batches([to_record_batch(segments, split_list)], schema=SCHEMA)
    table = table.replace_schema_metadata({FOOTER_KEY: json.dumps(info.footer_json(), sort_keys=True)})
    tmp = f"{tmp_dir}/{shard_name}{SHARD_SUFFIX}.{os.getpid()}"
    with fs.open(tmp, "wb") as f:
        pq.write_table(table, f, row_group_size=ROW_GROUP_SEGMENTS, compression="zstd",
                       compression_level=ZSTD_LEVEL, use_dictionary=["split", "map_id", "run_id"],
                       use_byte_stream_split=False, column_encoding=_FLOAT_ENCODING, write_page_checksum=True,
                       write_statistics=["segment_id", "split", "map_id", "run_id", "seed", "start_step"])
        if is_local(fs):
            f.flush()
            os.fsync(f.fileno())
    if fs.exists(final):
        fs.rm(tmp)
        raise DatasetError("shard was written concurrently by someone else", shard=shard_name)
    _move(fs, tmp, final)
    return replace(info, num_row_groups=-(-len(segments) // ROW_GROUP_SEGMENTS), bytes=int(fs.size(final)))


# floats (the agent states, the route polylines): byte-stream-split puts the exponent bytes together (lossless)
_FLOAT_ENCODING = {**{f"{n}.list.element.list.element": "BYTE_STREAM_SPLIT" for n in STATE_FIELDS},
                   "route_polylines.list.element.list.element.list.element": "BYTE_STREAM_SPLIT"}


# ---------------------------------------------------------------------------------------------------- checking


def open_parquet(fs: fsspec.AbstractFileSystem, path: str, *, shard: str,
                 metadata: pq.FileMetaData | None = None) -> pq.ParquetFile:
    """A Parquet file with page-checksum verification on; a local file is memory-mapped. ``metadata``: its footer,
    parsed when it was opened before (a reopen then reads no footer)."""
    try:
        source = pa.memory_map(path) if is_local(fs) else fs.open(path, "rb")
        return pq.ParquetFile(source, metadata=metadata, page_checksum_verification=True,
                              pre_buffer=not is_local(fs))
    except FileNotFoundError:
        raise DatasetError("file is missing", shard=shard, file=f"{SHARDS_DIR}/{shard}{SHARD_SUFFIX}") from None
    except (OSError, pa.ArrowException) as e:
        raise DatasetError(f"cannot open as Parquet: {e}", shard=shard,
                           file=f"{SHARDS_DIR}/{shard}{SHARD_SUFFIX}") from e


def check_shard(fs: fsspec.AbstractFileSystem, path: str, name: str, *, deep: bool) -> ShardInfo:
    """Footer record, schema and row count (cheap); ``deep``: every page's CRC and the rows' invariants too."""
    file = f"{SHARDS_DIR}/{name}{SHARD_SUFFIX}"
    pf = open_parquet(fs, path, shard=name)
    md = pf.schema_arrow.metadata or {}
    if FOOTER_KEY not in md:
        raise DatasetError("footer has no shard record", shard=name, file=file)
    try:
        info = ShardInfo.from_json(json.loads(md[FOOTER_KEY]), where=file)
    except ValueError as e:
        raise DatasetError(f"footer record is not JSON: {e}", shard=name, file=file) from None
    if info.name != name:
        raise DatasetError(f"footer names shard {info.name!r}", shard=name, file=file)
    if pf.metadata.num_rows != info.num_segments:
        raise DatasetError(f"{pf.metadata.num_rows} rows, the record says {info.num_segments}", shard=name, file=file)
    if not pf.schema_arrow.remove_metadata().equals(SCHEMA):
        raise DatasetError("schema differs from the format's", shard=name, file=file)
    info = replace(info, num_row_groups=pf.metadata.num_row_groups, bytes=int(fs.size(path)))
    if deep:
        try:
            table = pf.read()
        except (OSError, pa.ArrowException) as e:
            raise DatasetError(f"cannot read: {e}", shard=name, file=file) from e
        why = check_table(table.replace_schema_metadata(None))
        if why is not None:
            raise DatasetError(why, shard=name, file=file)
        splits = dict(Counter(table.column("split").to_pylist()))
        maps = dict(Counter(table.column("map_id").to_pylist()))
        if splits != {k: v for k, v in info.split_counts.items() if v} or maps != info.map_counts:
            raise DatasetError(f"rows hold splits {splits} and maps {maps}; the footer record says "
                               f"{info.split_counts}, {info.map_counts}", shard=name, file=file)
    return info


def manifest_checksum(manifest: Mapping[str, Any]) -> str:
    return hashlib.sha256(_canonical({k: v for k, v in manifest.items() if k != "checksum"})).hexdigest()


def load_manifest(root: str | os.PathLike) -> tuple[dict[str, Any], list[ShardInfo]]:
    """Read and check ``manifest.json`` (schema, own checksum, counts adding up); no shard is touched."""
    fs, path = filesystem(root)
    if not fs.exists(f"{path}/{MANIFEST_FILE}"):
        legacy = " (a format-1 dataset of .npy shards: `planner data convert OLD NEW`)" if fs.exists(
            f"{path}/{SHARDS_DIR}") and any(fs.isdir(p) for p in fs.ls(f"{path}/{SHARDS_DIR}", detail=False)[:1]) \
            else ""
        raise DatasetError(f"no {MANIFEST_FILE} under {root} (not a dataset, or its generator has not "
                           f"finalized){legacy}", file=MANIFEST_FILE)
    m = read_json(fs, f"{path}/{MANIFEST_FILE}", shard=None, file=MANIFEST_FILE)

    def bad(why: str) -> DatasetError:
        return DatasetError(f"malformed manifest: {why}", file=MANIFEST_FILE)

    if not isinstance(m, dict):
        raise bad("not a JSON object")
    required = ("format", "format_version", "dataset_id", "created", "generator_config", "seed", "code_version",
                "num_segments", "counts", "shards", "bytes_on_disk", "checksum")
    if missing := [k for k in required if k not in m]:
        raise bad(f"missing keys {missing}")
    if m["format"] != FORMAT_NAME or m["format_version"] != FORMAT_VERSION:
        hint = "; convert it with `planner data convert OLD NEW`" if m["format_version"] == 1 else ""
        raise bad(f"format {m['format']!r} v{m['format_version']!r}, this reader reads {FORMAT_NAME!r} "
                  f"v{FORMAT_VERSION}{hint}")
    if m["checksum"] != manifest_checksum(m):
        raise DatasetError("manifest checksum mismatch: manifest.json was edited or damaged after finalize",
                           file=MANIFEST_FILE)
    if not isinstance(m["shards"], list):
        raise bad("shards must be a list")
    shards = [ShardInfo.from_json(s, where=MANIFEST_FILE) for s in m["shards"]]
    if len({s.name for s in shards}) != len(shards):
        raise bad("a shard is listed twice")
    try:
        split_counts = {k: int(v) for k, v in m["counts"]["split"].items() if v}
        map_counts = {k: int(v) for k, v in m["counts"]["map"].items()}
    except (KeyError, TypeError, AttributeError, ValueError) as e:
        raise bad(f"counts: {e!r}") from None
    summed_splits: Counter[str] = Counter()
    summed_maps: Counter[str] = Counter()
    for s in shards:
        summed_splits.update({k: v for k, v in s.split_counts.items() if v})
        summed_maps.update(s.map_counts)
    if (m["num_segments"] != sum(s.num_segments for s in shards) or split_counts != dict(summed_splits)
            or map_counts != dict(summed_maps)):
        raise bad("counts do not match the shards' counts")
    return m, shards


def check_files(fs: fsspec.AbstractFileSystem, path: str, shards: Sequence[ShardInfo]) -> None:
    """Every shard of the manifest present under ``shards/`` with its recorded size (one listing)."""
    try:
        listing = {os.path.basename(e["name"].rstrip("/")): int(e["size"] or 0)
                   for e in fs.ls(f"{path}/{SHARDS_DIR}", detail=True)}
    except FileNotFoundError:
        listing = {}
    for info in shards:
        size = listing.get(f"{info.name}{SHARD_SUFFIX}")
        if size is None:
            raise DatasetError("file is missing", shard=info.name, file=info.file)
        if size != info.bytes:
            raise DatasetError(f"file has {size} bytes, the manifest says {info.bytes} (truncated or rewritten)",
                               shard=info.name, file=info.file)


def verify(root: str | os.PathLike, deep: bool = True) -> VerifyReport:
    """Check a finalized dataset; raise :class:`DatasetError` naming the first bad shard/file.

    Shallow: manifest schema + own checksum, every shard present with its recorded size, footers and schemas.
    Deep (default): also every file's sha256 against the manifest, every page's CRC, the rows' invariants, the
    splits and maps in the rows against the records, and segment ids unique across the dataset.
    """
    fs, path = filesystem(root)
    manifest, shards = load_manifest(root)
    check_files(fs, path, shards)
    seen: dict[str, str] = {}
    for info in shards:
        shard_path = f"{path}/{info.file}"
        if deep and (digest := sha256_of(fs, shard_path)) != info.sha256:
            raise DatasetError(f"sha256 mismatch (file {digest[:12]}…, manifest {str(info.sha256)[:12]}…)",
                               shard=info.name, file=info.file)
        got = check_shard(fs, shard_path, info.name, deep=deep)
        if (got.unit_id, got.split_counts, got.map_counts) != (info.unit_id, info.split_counts, info.map_counts):
            raise DatasetError("footer record disagrees with the manifest", shard=info.name, file=info.file)
        if deep:
            ids = open_parquet(fs, shard_path, shard=info.name).read(columns=["segment_id"])
            for sid in ids.column("segment_id").to_pylist():
                if sid in seen:
                    raise DatasetError(f"segment id {sid!r} also in shard {seen[sid]!r}", shard=info.name,
                                       file=info.file)
                seen[sid] = info.name
    return VerifyReport(num_shards=len(shards), num_segments=int(manifest["num_segments"]),
                        bytes_on_disk=sum(s.bytes for s in shards), deep=deep)

