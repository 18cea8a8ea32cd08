"""On-disk dataset of :class:`core.scene.Segment`: memory-mappable shards of padded ``.npy`` arrays + a manifest.

Layout (``S`` segments in a shard, ``A`` = the shard's largest agent count, ``L`` = its largest light count,
``T`` = ``SEGMENT_STEPS`` = 151, ``R`` = routes in the shard (each segment's logged route first, then its
alternatives), ``K`` / ``P`` = lane ids / polyline points summed over those routes)::

    <root>/
      manifest.json         dataset id, created, generator config, seed, code version, counts, shards (below)
      generation.json       config + seed + code version pinned by the first generator run (resume guard)
      .writer.lock          flock held by the one ManifestBuilder writing this root
      corrupt/              complete-looking shards that failed verification on resume, moved aside
      shards/<name>/        a complete shard: written as shards/<name>.tmp/, fsynced, then renamed
        shard.json          name, unit id, counts, shapes, sha256 + bytes of every file below
        agent_state.npy     (S, 6, A, T) float32  rows x, y, heading, speed, length, width [m, rad, m/s]
        agent_valid.npy     (S, A, T) bool        False on padded agents
        num_agents.npy      (S,) int32            A of each segment; rows past it are padding
        agent_ids.npy       (S, A) int64
        agent_type.npy      (S, A) int8
        fully_observed.npy  (S, A) bool
        ego_index.npy       (S,) int32
        seed.npy            (S,) int64
        start_step.npy      (S,) int64
        num_lights.npy      (S,) int32
        light_ids.npy       (S, L) int64
        light_states.npy    (S, L, T) int8
        route_offsets.npy   (S+1,) int64          routes of segment s: [route_offsets[s], route_offsets[s+1])
        lane_offsets.npy    (R+1,) int64          lane ids of route r: lane_ids[lane_offsets[r]:lane_offsets[r+1]]
        lane_ids.npy        (K,) int64
        point_offsets.npy   (R+1,) int64
        points.npy          (P, 2) float32        route polylines [m]
        segment_id.npy, map_id.npy, run_id.npy, split.npy   (S,) fixed-width unicode
        meta.json           list of S JSON objects (each segment's ``meta``; must survive a JSON round trip)

Every array is opened with ``np.load(..., mmap_mode="r")``: a reader touches only the pages of the segments it
reads. Floats are stored as float32 (the writer casts), so a float32 segment round-trips bit for bit.

Integrity: a kill mid-write leaves only ``<name>.tmp/`` (never a complete-looking shard); the reader checks file
sizes, ``.npy`` headers, shapes and offsets at open and the manifest's own checksum; :func:`verify` with
``deep=True`` also recomputes every file's sha256. All problems raise :class:`DatasetError` naming the shard and file.

Resume: a generator works in units (e.g. runs); the unit's shard name is :func:`shard_name_for_unit` of its id.
:class:`ManifestBuilder` on an existing root removes stale ``.tmp`` dirs, moves shards that fail their checksums
to ``corrupt/``, and reports the units whose shards are complete, so they are skipped; ``finalize`` writes the
manifest from the shards on disk, refusing duplicate units or segment ids.

Size: a typical segment (24 agents, 151 steps, 16 lights, logged route + 2 alternatives of 300 points and 20
lanes each, short ids and meta) takes 101,359 bytes, i.e. **1.014 GB per 10k segments** (``TYPICAL_BYTES_PER_10K``;
``tests/test_storage.py::test_typical_size_matches_docstring`` measures it from written shards), plus about 5.7 kB
of headers and ``shard.json`` per shard. No compression (it would defeat memory mapping). The agent states
dominate: ``A * T * 25`` bytes (6 float32 + 1 bool per agent-step); padding to the shard's largest ``A`` costs the
same per padded row, so shards that mix small and large scenes pay for the large ones.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import datetime as _dt
import errno
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
import subprocess
from collections import Counter, OrderedDict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import PlannerError
from core.fileio import fsync_dir, sha256_file
from core.scene import SEGMENT_STEPS, AgentTrajectories, RouteRef, Segment

log = logging.getLogger(__name__)

FORMAT_NAME = "mgail-segments"
FORMAT_VERSION = 1
SPLITS = ("train", "val", "test", "unseen_town")
TYPICAL_BYTES_PER_10K = 1_013_594_500

MANIFEST_FILE = "manifest.json"
GENERATION_FILE = "generation.json"
LOCK_FILE = ".writer.lock"
SHARDS_DIR = "shards"
CORRUPT_DIR = "corrupt"
SHARD_FILE = "shard.json"
META_FILE = "meta.json"
TMP_SUFFIX = ".tmp"

STATE_FIELDS = ("x", "y", "heading", "speed", "length", "width")
ARRAY_FILES = (
    "agent_state", "agent_valid", "num_agents", "agent_ids", "agent_type", "fully_observed", "ego_index", "seed",
    "start_step", "num_lights", "light_ids", "light_states", "route_offsets", "lane_offsets", "lane_ids",
    "point_offsets", "points", "segment_id", "map_id", "run_id", "split",
)
DATA_FILES = (*(f"{n}.npy" for n in ARRAY_FILES), META_FILE)
SHARD_FILES = (*DATA_FILES, SHARD_FILE)

_SHARD_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
_INT64 = np.iinfo(np.int64)


class DatasetError(PlannerError):
    """The dataset on disk is missing, malformed or corrupt, or a write would break its invariants.

    ``shard`` and ``file`` name the culprit where there is one (both also appear in the message)."""

    code = "dataset_invalid"

    def __init__(self, message: str, *, shard: str | None = None, file: str | None = None):
        self.shard = shard
        self.file = file
        where = []
        if shard is not None:
            where.append(f"shard {shard!r}")
        if file is not None:
            where.append(f"file {file!r}")
        super().__init__(f"{', '.join(where)}: {message}" if where else message)


# ---------------------------------------------------------------------------------------------------- records


@dataclass(frozen=True)
class FileRecord:
    sha256: str
    bytes: int


@dataclass(frozen=True)
class ShardInfo:
    """What ``shard.json`` (and the manifest's entry for the shard) records."""

    name: str
    unit_id: str | None
    num_segments: int
    split_counts: dict[str, int]
    map_counts: dict[str, int]
    max_agents: int
    max_lights: int
    num_routes: int
    num_lane_ids: int
    num_points: int
    num_steps: int
    files: dict[str, FileRecord] = field(default_factory=dict)

    @property
    def bytes(self) -> int:
        return sum(f.bytes for f in self.files.values())

    @property
    def split(self) -> str:
        """The shard's split, or ``"mixed"`` when its segments belong to several (``"empty"`` for none)."""
        present = [s for s, n in self.split_counts.items() if n]
        return present[0] if len(present) == 1 else ("empty" if not present else "mixed")

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name, "unit_id": self.unit_id, "num_segments": self.num_segments, "split": self.split,
            "split_counts": dict(self.split_counts), "map_counts": dict(self.map_counts),
            "max_agents": self.max_agents, "max_lights": self.max_lights, "num_routes": self.num_routes,
            "num_lane_ids": self.num_lane_ids, "num_points": self.num_points, "num_steps": self.num_steps,
            "bytes": self.bytes,
            "files": {k: {"sha256": v.sha256, "bytes": v.bytes} for k, v in sorted(self.files.items())},
        }

    @classmethod
    def from_json(cls, obj: Any, *, where: str) -> ShardInfo:
        """Parse and type-check; ``where`` names the source in errors (shard name or manifest)."""
        try:
            if not isinstance(obj, dict):
                raise TypeError("not an object")
            ints = ("num_segments", "max_agents", "max_lights", "num_routes", "num_lane_ids", "num_points",
                    "num_steps")
            for k in ints:
                if not isinstance(obj[k], int) or isinstance(obj[k], bool) or obj[k] < 0:
                    raise TypeError(f"{k} must be a non-negative int")
            name = obj["name"]
            if not isinstance(name, str) or not _SHARD_NAME_RE.match(name) or name.endswith(TMP_SUFFIX):
                raise TypeError(f"bad shard name {name!r}")
            unit_id = obj["unit_id"]
            if unit_id is not None and not isinstance(unit_id, str):
                raise TypeError("unit_id must be a string or null")
            files = {}
            for fname, rec in obj["files"].items():
                sha, size = rec["sha256"], rec["bytes"]
                if not isinstance(sha, str) or len(sha) != 64 or not isinstance(size, int) or size < 0:
                    raise TypeError(f"bad file record for {fname!r}")
                files[fname] = FileRecord(sha, size)
            if set(files) != set(SHARD_FILES if where == "manifest" else DATA_FILES):
                missing = sorted(set(SHARD_FILES if where == "manifest" else DATA_FILES) - set(files))
                extra = sorted(set(files) - set(SHARD_FILES if where == "manifest" else DATA_FILES))
                raise TypeError(f"file list wrong (missing {missing}, unexpected {extra})")
            split_counts = {str(k): int(v) for k, v in obj["split_counts"].items()}
            map_counts = {str(k): int(v) for k, v in obj["map_counts"].items()}
            if unknown := set(split_counts) - set(SPLITS):
                raise TypeError(f"unknown splits {sorted(unknown)}")
            if sum(split_counts.values()) != obj["num_segments"] or sum(map_counts.values()) != obj["num_segments"]:
                raise TypeError("split/map counts do not add up to num_segments")
            return cls(name=name, unit_id=unit_id, split_counts=split_counts, map_counts=map_counts, files=files,
                       **{k: obj[k] for k in ints})
        except (KeyError, TypeError, AttributeError, ValueError) as e:
            shard = obj.get("name") if isinstance(obj, dict) and isinstance(obj.get("name"), str) else None
            raise DatasetError(f"malformed shard record in {where}: {e!r}", shard=shard,
                               file=MANIFEST_FILE if where == "manifest" else SHARD_FILE) from None


@dataclass(frozen=True)
class VerifyReport:
    num_shards: int
    num_files: int
    num_segments: int
    bytes_on_disk: int
    deep: bool


# ---------------------------------------------------------------------------------------------------- helpers


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _write_bytes_durable(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _atomic_write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + TMP_SUFFIX)
    _write_bytes_durable(tmp, json.dumps(obj, indent=1, sort_keys=True, allow_nan=False).encode())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def _json_roundtrips(obj: Any) -> bool:
    try:
        return json.loads(json.dumps(obj, allow_nan=False)) == obj
    except (TypeError, ValueError):
        return False


def _str_array(values: Sequence[str]) -> np.ndarray:
    width = max([1, *(len(v) for v in values)])
    return np.array(list(values), dtype=f"<U{width}").reshape(len(values))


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
    """Hash of generator config + code version + seed (+ format version): same inputs, same id."""
    body = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "generator_config": dict(generator_config),
            "seed": int(seed), "code_version": code_ver}
    return hashlib.sha256(_canonical(body)).hexdigest()[:16]


def shard_name_for_unit(unit_id: str) -> str:
    """Deterministic, filesystem-safe shard name for a work unit: readable prefix + hash of the full id."""
    if not isinstance(unit_id, str) or not unit_id:
        raise DatasetError(f"unit id must be a non-empty string, got {unit_id!r}")
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", unit_id).strip("._-")[:80] or "unit"
    return f"{safe}-{hashlib.sha256(unit_id.encode()).hexdigest()[:12]}"


# ---------------------------------------------------------------------------------------------------- writing


def _pack(segments: Sequence[Segment], splits: Sequence[str]) -> tuple[dict[str, np.ndarray], list[dict]]:
    s = len(segments)
    t = SEGMENT_STEPS
    a_max = max([0, *(seg.agents.num_agents for seg in segments)])
    l_max = max([0, *(len(seg.light_ids) for seg in segments)])
    state = np.zeros((s, len(STATE_FIELDS), a_max, t), np.float32)
    valid = np.zeros((s, a_max, t), np.bool_)
    agent_ids = np.zeros((s, a_max), np.int64)
    agent_type = np.zeros((s, a_max), np.int8)
    fully = np.zeros((s, a_max), np.bool_)
    light_ids = np.zeros((s, l_max), np.int64)
    light_states = np.zeros((s, l_max, t), np.int8)
    num_agents = np.zeros(s, np.int32)
    num_lights = np.zeros(s, np.int32)
    ego = np.zeros(s, np.int32)
    seeds = np.zeros(s, np.int64)
    start = np.zeros(s, np.int64)
    routes: list[RouteRef] = []
    route_offsets = np.zeros(s + 1, np.int64)
    metas = []
    for i, seg in enumerate(segments):
        a = seg.agents.num_agents
        num_agents[i] = a
        for k, name in enumerate(STATE_FIELDS):
            state[i, k, :a] = getattr(seg.agents, name)
        valid[i, :a] = seg.agents.valid
        agent_ids[i, :a] = seg.agent_ids
        agent_type[i, :a] = seg.agent_type
        fully[i, :a] = seg.fully_observed
        nl = len(seg.light_ids)
        num_lights[i] = nl
        light_ids[i, :nl] = seg.light_ids
        light_states[i, :nl] = seg.light_states
        ego[i] = seg.ego_index
        seeds[i] = seg.seed
        start[i] = seg.start_step
        routes.append(seg.logged_route)
        routes.extend(seg.alternative_routes)
        route_offsets[i + 1] = len(routes)
        metas.append(seg.meta)
    lane_offsets = np.zeros(len(routes) + 1, np.int64)
    point_offsets = np.zeros(len(routes) + 1, np.int64)
    lane_offsets[1:] = np.cumsum([len(r.lane_ids) for r in routes], dtype=np.int64)
    point_offsets[1:] = np.cumsum([len(r.polyline) for r in routes], dtype=np.int64)
    lane_ids = (np.concatenate([np.asarray(r.lane_ids, np.int64) for r in routes]) if routes
                else np.zeros(0, np.int64))
    points = (np.concatenate([np.asarray(r.polyline, np.float32).reshape(-1, 2) for r in routes]) if routes
              else np.zeros((0, 2), np.float32))
    arrays = {
        "agent_state": state, "agent_valid": valid, "num_agents": num_agents, "agent_ids": agent_ids,
        "agent_type": agent_type, "fully_observed": fully, "ego_index": ego, "seed": seeds, "start_step": start,
        "num_lights": num_lights, "light_ids": light_ids, "light_states": light_states,
        "route_offsets": route_offsets, "lane_offsets": lane_offsets, "lane_ids": lane_ids,
        "point_offsets": point_offsets, "points": points,
        "segment_id": _str_array([seg.segment_id for seg in segments]),
        "map_id": _str_array([seg.map_id for seg in segments]),
        "run_id": _str_array([seg.run_id for seg in segments]),
        "split": _str_array(list(splits)),
    }
    return arrays, metas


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
            if not isinstance(v, str) or not v or v.endswith("\x00"):
                raise DatasetError(f"segment {i}: {name} must be a non-empty string without trailing NULs, "
                                   f"got {v!r}")
        for name in ("seed", "start_step", "ego_index"):
            v = getattr(seg, name)
            if not isinstance(v, int | np.integer) or not _INT64.min <= int(v) <= _INT64.max:
                raise DatasetError(f"segment {seg.segment_id!r}: {name} must be an int64, got {v!r}")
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
    """Write ``segments`` as the shard ``shards_dir/shard_name/``, atomically; returns what ``shard.json`` holds.

    ``splits``: one split for all segments or one per segment (each in ``SPLITS``). Files go into
    ``shard_name.tmp/`` (cleared first), are fsynced and hashed, ``shard.json`` is written last, and the directory
    is renamed into place: a kill at any point leaves either nothing or ``.tmp`` (which resume removes).
    Safe to call from several processes at once for distinct names. Raises :class:`DatasetError` if the shard
    exists already or a segment breaks the ``Segment`` contract or cannot be stored exactly.
    """
    shards_dir = Path(shards_dir)
    if not _SHARD_NAME_RE.match(shard_name) or shard_name.endswith(TMP_SUFFIX):
        raise DatasetError(f"bad shard name {shard_name!r}: use [A-Za-z0-9_.-], not ending in {TMP_SUFFIX}")
    segments = list(segments)
    split_list = [splits] * len(segments) if isinstance(splits, str) else list(splits)
    if len(split_list) != len(segments):
        raise DatasetError(f"{len(split_list)} splits for {len(segments)} segments", shard=shard_name)
    _check_segments(segments, split_list)
    final = shards_dir / shard_name
    if final.exists():
        raise DatasetError("shard exists already; remove it to rewrite", shard=shard_name)
    shards_dir.mkdir(parents=True, exist_ok=True)
    tmp = shards_dir / (shard_name + TMP_SUFFIX)
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()

    arrays, metas = _pack(segments, split_list)
    files: dict[str, FileRecord] = {}
    for name, arr in arrays.items():
        path = tmp / f"{name}.npy"
        with open(path, "wb") as f:
            np.save(f, arr, allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
        files[path.name] = FileRecord(sha256_file(path), path.stat().st_size)
    meta_bytes = json.dumps(metas, sort_keys=True, allow_nan=False).encode()
    _write_bytes_durable(tmp / META_FILE, meta_bytes)
    files[META_FILE] = FileRecord(hashlib.sha256(meta_bytes).hexdigest(), len(meta_bytes))

    info = ShardInfo(
        name=shard_name, unit_id=unit_id, num_segments=len(segments),
        split_counts=dict(sorted(Counter(split_list).items())),
        map_counts=dict(sorted(Counter(seg.map_id for seg in segments).items())),
        max_agents=int(arrays["agent_valid"].shape[1]), max_lights=int(arrays["light_ids"].shape[1]),
        num_routes=len(arrays["lane_offsets"]) - 1, num_lane_ids=len(arrays["lane_ids"]),
        num_points=len(arrays["points"]), num_steps=SEGMENT_STEPS, files=files,
    )
    _write_bytes_durable(tmp / SHARD_FILE, json.dumps(info.to_json(), indent=1, sort_keys=True).encode())
    fsync_dir(tmp)
    try:
        os.rename(tmp, final)
    except OSError as e:
        if e.errno in (errno.EEXIST, errno.ENOTEMPTY):
            shutil.rmtree(tmp, ignore_errors=True)
            raise DatasetError("shard was written concurrently by someone else", shard=shard_name) from e
        raise
    fsync_dir(shards_dir)
    return _with_shard_json_record(info, final)


def _with_shard_json_record(info: ShardInfo, shard_dir: Path) -> ShardInfo:
    """The manifest lists shard.json too (so a tampered shard.json is caught)."""
    p = shard_dir / SHARD_FILE
    files = dict(info.files)
    files[SHARD_FILE] = FileRecord(sha256_file(p), p.stat().st_size)
    return dataclasses.replace(info, files=files)


# ---------------------------------------------------------------------------------------------------- checking


def _expected_shapes(info: ShardInfo) -> dict[str, tuple[tuple[int, ...], str]]:
    s, a, l, t = info.num_segments, info.max_agents, info.max_lights, info.num_steps
    r = info.num_routes
    return {
        "agent_state": ((s, len(STATE_FIELDS), a, t), "float32"), "agent_valid": ((s, a, t), "bool"),
        "num_agents": ((s,), "int32"), "agent_ids": ((s, a), "int64"), "agent_type": ((s, a), "int8"),
        "fully_observed": ((s, a), "bool"), "ego_index": ((s,), "int32"), "seed": ((s,), "int64"),
        "start_step": ((s,), "int64"), "num_lights": ((s,), "int32"), "light_ids": ((s, l), "int64"),
        "light_states": ((s, l, t), "int8"), "route_offsets": ((s + 1,), "int64"),
        "lane_offsets": ((r + 1,), "int64"), "lane_ids": ((info.num_lane_ids,), "int64"),
        "point_offsets": ((r + 1,), "int64"), "points": ((info.num_points, 2), "float32"),
        "segment_id": ((s,), "U"), "map_id": ((s,), "U"), "run_id": ((s,), "U"), "split": ((s,), "U"),
    }


def _check_sizes(shard_dir: Path, info: ShardInfo) -> None:
    for fname, rec in info.files.items():
        p = shard_dir / fname
        if not p.is_file():
            raise DatasetError("file is missing", shard=info.name, file=fname)
        size = p.stat().st_size
        if size != rec.bytes:
            raise DatasetError(f"file has {size} bytes, the record says {rec.bytes} (truncated or rewritten)",
                               shard=info.name, file=fname)


def _check_checksums(shard_dir: Path, info: ShardInfo) -> None:
    for fname, rec in info.files.items():
        digest = sha256_file(shard_dir / fname)
        if digest != rec.sha256:
            raise DatasetError(f"sha256 mismatch (file {digest[:12]}…, record {rec.sha256[:12]}…)",
                               shard=info.name, file=fname)


def _open_arrays(shard_dir: Path, info: ShardInfo) -> dict[str, np.ndarray]:
    """mmap every array; check dtypes, shapes, offsets and per-segment counts (all cheap: headers + small arrays)."""
    out: dict[str, np.ndarray] = {}
    for name, (shape, dtype) in _expected_shapes(info).items():
        fname = f"{name}.npy"
        try:
            arr = np.load(shard_dir / fname, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise DatasetError(f"cannot open as .npy: {e}", shard=info.name, file=fname) from e
        ok_dtype = arr.dtype.kind == "U" if dtype == "U" else arr.dtype == np.dtype(dtype)
        if arr.shape != shape or not ok_dtype:
            raise DatasetError(f"has shape {arr.shape} {arr.dtype}, expected {shape} {dtype}",
                               shard=info.name, file=fname)
        out[name] = arr

    def bad(fname: str, why: str) -> DatasetError:
        return DatasetError(why, shard=info.name, file=fname)

    for name, total in (("route_offsets", info.num_routes), ("lane_offsets", info.num_lane_ids),
                        ("point_offsets", info.num_points)):
        off = np.asarray(out[name])
        if off[0] != 0 or off[-1] != total or np.any(np.diff(off) < 0):
            raise bad(f"{name}.npy", f"offsets are not a monotone 0..{total} sequence")
    if info.num_segments and np.any(np.diff(np.asarray(out["route_offsets"])) < 1):
        raise bad("route_offsets.npy", "a segment without its logged route")
    na, nl = np.asarray(out["num_agents"]), np.asarray(out["num_lights"])
    if np.any(na < 0) or np.any(na > info.max_agents):
        raise bad("num_agents.npy", f"agent counts outside 0..{info.max_agents}")
    if np.any(nl < 0) or np.any(nl > info.max_lights):
        raise bad("num_lights.npy", f"light counts outside 0..{info.max_lights}")
    ego = np.asarray(out["ego_index"])
    if np.any(ego < 0) or np.any(ego >= np.maximum(na, 1)):
        raise bad("ego_index.npy", "ego index outside its segment's agents")
    return out


def _read_json(path: Path, *, shard: str | None, file: str) -> Any:
    try:
        return json.loads(path.read_bytes())
    except FileNotFoundError:
        raise DatasetError("file is missing", shard=shard, file=file) from None
    except (ValueError, UnicodeDecodeError) as e:
        raise DatasetError(f"not valid JSON: {e}", shard=shard, file=file) from None


def manifest_checksum(manifest: Mapping[str, Any]) -> str:
    return hashlib.sha256(_canonical({k: v for k, v in manifest.items() if k != "checksum"})).hexdigest()


def load_manifest(root: str | os.PathLike) -> tuple[dict[str, Any], list[ShardInfo]]:
    """Read and check ``manifest.json`` (schema, own checksum, counts adding up); no shard files are touched."""
    path = Path(root) / MANIFEST_FILE
    if not path.exists():
        raise DatasetError(f"no {MANIFEST_FILE} under {Path(root)} (not a dataset, or its generator has not "
                           "finalized)", file=MANIFEST_FILE)
    m = _read_json(path, shard=None, file=MANIFEST_FILE)

    def bad(why: str) -> DatasetError:
        return DatasetError(f"malformed manifest: {why}", file=MANIFEST_FILE)

    if not isinstance(m, dict):
        raise bad("not a JSON object")
    required = ("format", "format_version", "dataset_id", "created", "generator_config", "seed", "code_version",
                "num_segments", "counts", "shards", "bytes_on_disk", "checksum")
    if missing := [k for k in required if k not in m]:
        raise bad(f"missing keys {missing}")
    if m["format"] != FORMAT_NAME or m["format_version"] != FORMAT_VERSION:
        raise bad(f"format {m['format']!r} v{m['format_version']!r}, this reader reads {FORMAT_NAME!r} "
                  f"v{FORMAT_VERSION}")
    if m["checksum"] != manifest_checksum(m):
        raise DatasetError("manifest checksum mismatch: manifest.json was edited or damaged after finalize",
                           file=MANIFEST_FILE)
    if not isinstance(m["shards"], list):
        raise bad("shards must be a list")
    shards = [ShardInfo.from_json(s, where="manifest") for s in m["shards"]]
    names = [s.name for s in shards]
    if len(set(names)) != len(names):
        raise bad("a shard is listed twice")
    try:
        split_counts = {k: int(v) for k, v in m["counts"]["split"].items()}
        map_counts = {k: int(v) for k, v in m["counts"]["map"].items()}
    except (KeyError, TypeError, AttributeError, ValueError) as e:
        raise bad(f"counts: {e!r}") from None
    total = sum(s.num_segments for s in shards)
    summed_splits: Counter[str] = Counter()
    summed_maps: Counter[str] = Counter()
    for s in shards:
        summed_splits.update(s.split_counts)
        summed_maps.update(s.map_counts)
    if (m["num_segments"] != total or {k: v for k, v in split_counts.items() if v} != dict(summed_splits)
            or map_counts != dict(summed_maps)):
        raise bad("counts do not match the shards' counts")
    return m, shards


# ---------------------------------------------------------------------------------------------------- reading


MAX_OPEN_SHARDS = 32     # memory-mapped shards kept open at once (file descriptors: ~24 per shard)


class DatasetReader:
    """Random access to the segments of a finalized dataset, through memory maps.

    At open: the manifest (schema, own checksum), every file's presence and size, every array's header, shape and
    dtype, and the offset arrays are checked; file contents are hashed only by :func:`verify`.
    Segment ``i`` is in global order: shards in manifest order, segments in shard order.
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.manifest, self.shards = load_manifest(self.root)
        # Every shard is checked at open, but only the most recently used ones stay mapped: each memory map
        # holds a file descriptor, and a full dataset has ~17k files (over a default ulimit of 1024).
        self._open: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        split_parts = []
        for k, info in enumerate(self.shards):
            shard_dir = self.root / SHARDS_DIR / info.name
            _check_sizes(shard_dir, info)
            arrays = _open_arrays(shard_dir, info)
            split_parts.append(np.array(arrays["split"]).astype(f"<U{max(map(len, SPLITS))}"))
            self._remember(k, arrays)
        self._split_parts = split_parts
        self._metas: list[list[dict] | None] = [None] * len(self.shards)
        self._starts = np.zeros(len(self.shards) + 1, np.int64)
        self._starts[1:] = np.cumsum([s.num_segments for s in self.shards])
        self._split_of: np.ndarray | None = None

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

    def _remember(self, k: int, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        self._open[k] = arrays
        self._open.move_to_end(k)
        while len(self._open) > MAX_OPEN_SHARDS:
            self._open.popitem(last=False)
        return arrays

    def shard_arrays(self, k: int) -> Mapping[str, np.ndarray]:
        """The memory-mapped arrays of shard ``k`` (read-only ``np.memmap``), for vectorised readers."""
        if k in self._open:
            self._open.move_to_end(k)
            return self._open[k]
        info = self.shards[k]
        return self._remember(k, _open_arrays(self.root / SHARDS_DIR / info.name, info))

    def _meta(self, k: int) -> list[dict]:
        if self._metas[k] is None:
            info = self.shards[k]
            metas = _read_json(self.root / SHARDS_DIR / info.name / META_FILE, shard=info.name, file=META_FILE)
            if not isinstance(metas, list) or len(metas) != info.num_segments:
                raise DatasetError(f"expected a list of {info.num_segments} objects", shard=info.name,
                                   file=META_FILE)
            self._metas[k] = metas
        return self._metas[k]  # type: ignore[return-value]

    def __getitem__(self, i: int) -> Segment:
        k, j = self.locate(i)
        z = self.shard_arrays(k)
        a = int(z["num_agents"][j])
        nl = int(z["num_lights"][j])
        state = z["agent_state"][j]
        agents = AgentTrajectories(
            **{name: np.array(state[c, :a]) for c, name in enumerate(STATE_FIELDS)},
            valid=np.array(z["agent_valid"][j, :a]),
        )
        r0, r1 = int(z["route_offsets"][j]), int(z["route_offsets"][j + 1])
        lane_off = np.asarray(z["lane_offsets"][r0:r1 + 1])
        point_off = np.asarray(z["point_offsets"][r0:r1 + 1])
        lane_ids, points = z["lane_ids"], z["points"]
        routes = [RouteRef(lane_ids=np.array(lane_ids[lane_off[r]:lane_off[r + 1]]),
                           polyline=np.array(points[point_off[r]:point_off[r + 1]]))
                  for r in range(r1 - r0)]
        return Segment(
            segment_id=str(z["segment_id"][j]), map_id=str(z["map_id"][j]), run_id=str(z["run_id"][j]),
            seed=int(z["seed"][j]), start_step=int(z["start_step"][j]), agents=agents,
            agent_ids=np.array(z["agent_ids"][j, :a]), agent_type=np.array(z["agent_type"][j, :a]),
            fully_observed=np.array(z["fully_observed"][j, :a]), ego_index=int(z["ego_index"][j]),
            light_ids=np.array(z["light_ids"][j, :nl]), light_states=np.array(z["light_states"][j, :nl]),
            logged_route=routes[0], alternative_routes=tuple(routes[1:]), meta=copy.deepcopy(self._meta(k)[j]),
        )

    def splits(self) -> np.ndarray:
        """(N,) split name of every segment, in global order."""
        if self._split_of is None:
            parts = self._split_parts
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

    def __iter__(self) -> Iterator[Segment]:
        for i in range(len(self)):
            yield self[i]


def verify(root: str | os.PathLike, deep: bool = True) -> VerifyReport:
    """Check a finalized dataset; raise :class:`DatasetError` naming the first bad shard/file.

    Shallow: manifest schema + own checksum, every file present with its recorded size, headers/shapes/offsets.
    Deep (default): also recompute every file's sha256, and check that the splits and maps stored in the
    shards agree with the manifest's counts and that segment ids are unique across the dataset.
    """
    root = Path(root)
    manifest, shards = load_manifest(root)
    seen: dict[str, str] = {}
    n_files = 0
    for info in shards:
        shard_dir = root / SHARDS_DIR / info.name
        if not shard_dir.is_dir():
            raise DatasetError("shard directory is missing", shard=info.name)
        _check_sizes(shard_dir, info)
        if deep:
            _check_checksums(shard_dir, info)
        arrays = _open_arrays(shard_dir, info)
        n_files += len(info.files)
        if deep:
            got_splits = dict(Counter(map(str, np.asarray(arrays["split"]))))
            got_maps = dict(Counter(map(str, np.asarray(arrays["map_id"]))))
            if got_splits != {k: v for k, v in info.split_counts.items() if v}:
                raise DatasetError(f"split labels {got_splits} disagree with the record {info.split_counts}",
                                   shard=info.name, file="split.npy")
            if got_maps != info.map_counts:
                raise DatasetError(f"map ids {got_maps} disagree with the record {info.map_counts}",
                                   shard=info.name, file="map_id.npy")
            for sid in map(str, np.asarray(arrays["segment_id"])):
                if sid in seen:
                    raise DatasetError(f"segment id {sid!r} also in shard {seen[sid]!r}", shard=info.name,
                                       file="segment_id.npy")
                seen[sid] = info.name
    return VerifyReport(num_shards=len(shards), num_files=n_files, num_segments=int(manifest["num_segments"]),
                        bytes_on_disk=sum(s.bytes for s in shards), deep=deep)


# ---------------------------------------------------------------------------------------------------- resuming


def _read_shard_json(shard_dir: Path) -> ShardInfo:
    obj = _read_json(shard_dir / SHARD_FILE, shard=shard_dir.name, file=SHARD_FILE)
    info = ShardInfo.from_json(obj, where=SHARD_FILE)
    if info.name != shard_dir.name:
        raise DatasetError(f"shard.json names {info.name!r}", shard=shard_dir.name, file=SHARD_FILE)
    return _with_shard_json_record(info, shard_dir)


def _check_complete_shard(shard_dir: Path, deep: bool) -> ShardInfo:
    info = _read_shard_json(shard_dir)
    _check_sizes(shard_dir, info)
    if deep:
        _check_checksums(shard_dir, info)
    _open_arrays(shard_dir, info)
    return info


@dataclass(frozen=True)
class ScanResult:
    complete: dict[str, ShardInfo]            # shard name -> info, checked
    stale_tmp: list[Path]                     # <name>.tmp dirs left by a killed writer
    broken: dict[str, DatasetError]           # shard name -> why it is not complete


def scan_shards(root: str | os.PathLike, *, deep: bool = True) -> ScanResult:
    """Classify everything under ``root/shards`` without changing anything."""
    shards_dir = Path(root) / SHARDS_DIR
    complete: dict[str, ShardInfo] = {}
    stale: list[Path] = []
    broken: dict[str, DatasetError] = {}
    if shards_dir.is_dir():
        for p in sorted(shards_dir.iterdir()):
            if p.name.endswith(TMP_SUFFIX):
                stale.append(p)
                continue
            if not p.is_dir():
                continue
            try:
                complete[p.name] = _check_complete_shard(p, deep)
            except DatasetError as e:
                broken[p.name] = e
    return ScanResult(complete, stale, broken)


def _clean(root: Path, scan: ScanResult) -> None:
    for p in scan.stale_tmp:
        log.info("removing unfinished shard %s", p)
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    if scan.broken:
        stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S%f")
        corrupt = root / CORRUPT_DIR
        corrupt.mkdir(exist_ok=True)
        for name, err in scan.broken.items():
            log.warning("moving broken shard %s to %s/: %s", name, CORRUPT_DIR, err)
            os.rename(root / SHARDS_DIR / name, corrupt / f"{name}-{stamp}")


class _WriterLock:
    def __init__(self, root: Path):
        self._f = open(root / LOCK_FILE, "a+")  # held for the writer's lifetime
        try:
            fcntl.flock(self._f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._f.close()
            raise DatasetError(f"another generator is writing {root} (it holds {LOCK_FILE})") from None

    def release(self) -> None:
        if not self._f.closed:
            fcntl.flock(self._f.fileno(), fcntl.LOCK_UN)
            self._f.close()


def completed_units(root: str | os.PathLike, *, deep: bool = True, clean: bool = True) -> frozenset[str]:
    """Unit ids whose shards under ``root`` are complete (``deep``: checksum-verified).

    ``clean``: also remove stale ``.tmp`` dirs and move broken shards to ``corrupt/`` (taking the writer lock,
    so it refuses while a generator runs). Use :class:`ManifestBuilder` to resume; this is its first step.
    """
    root = Path(root)
    if clean and root.is_dir():
        lock = _WriterLock(root)
        try:
            scan = scan_shards(root, deep=deep)
            _clean(root, scan)
        finally:
            lock.release()
    else:
        scan = scan_shards(root, deep=deep)
    return frozenset(i.unit_id for i in scan.complete.values() if i.unit_id is not None)


class ManifestBuilder:
    """Resumable writer of a dataset root: one shard per work unit, then :meth:`finalize`.

    ``with ManifestBuilder(root, config, seed) as b:
        for unit in units:
            if b.is_complete(unit.id): continue
            b.add_shard(unit.id, segments_of(unit), splits)
        b.finalize(expected_units=[u.id for u in units])``

    Opening takes an exclusive lock on ``root``, pins (or checks) config + seed + code version in
    ``generation.json`` (a resume with other inputs would mix datasets: refused), removes stale ``.tmp`` dirs,
    moves shards failing their checksums to ``corrupt/`` and verifies the complete ones. Worker processes may
    write shards themselves with :func:`write_shard` into :attr:`shards_dir` under
    ``shard_name_for_unit(unit_id)``; ``finalize`` reads every complete shard on disk.
    """

    def __init__(self, root: str | os.PathLike, generator_config: Mapping[str, Any], seed: int,
                 code_version_str: str | None = None, *, deep_resume_check: bool = True):
        self.root = Path(root)
        self.generator_config = dict(generator_config)
        if not _json_roundtrips(self.generator_config):
            raise DatasetError("generator config must survive a JSON round trip")
        self.seed = int(seed)
        self.code_version = code_version_str if code_version_str is not None else code_version()
        self.dataset_id = dataset_id_for(self.generator_config, self.seed, self.code_version)
        self.root.mkdir(parents=True, exist_ok=True)
        self.shards_dir = self.root / SHARDS_DIR
        self.shards_dir.mkdir(exist_ok=True)
        self._lock = _WriterLock(self.root)
        try:
            self._pin_generation()
            scan = scan_shards(self.root, deep=deep_resume_check)
            _clean(self.root, scan)
            self._complete: dict[str, ShardInfo] = dict(scan.complete)
        except BaseException:
            self._lock.release()
            raise
        self._manifest_removed = False

    def _pin_generation(self) -> None:
        body = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "dataset_id": self.dataset_id,
                "generator_config": self.generator_config, "seed": self.seed, "code_version": self.code_version}
        path = self.root / GENERATION_FILE
        if path.exists():
            old = _read_json(path, shard=None, file=GENERATION_FILE)
            if not isinstance(old, dict):
                raise DatasetError("not a JSON object", file=GENERATION_FILE)
            differ = [k for k in ("format_version", "generator_config", "seed", "code_version")
                      if old.get(k) != body[k]]
            if differ:
                raise DatasetError(f"{self.root} was generated with a different {', '.join(differ)} "
                                   f"(dataset {old.get('dataset_id')!r}, now {self.dataset_id!r}); use a new root "
                                   "or delete this one", file=GENERATION_FILE)
        else:
            _atomic_write_json(path, body)

    # -- state

    @property
    def completed_units(self) -> frozenset[str]:
        return frozenset(i.unit_id for i in self._complete.values() if i.unit_id is not None)

    def is_complete(self, unit_id: str) -> bool:
        return shard_name_for_unit(unit_id) in self._complete

    # -- writing

    def add_shard(self, unit_id: str, segments: Sequence[Segment], splits: str | Sequence[str]) -> ShardInfo:
        """Write the unit's shard (atomically); refuses a unit that is complete already."""
        name = shard_name_for_unit(unit_id)
        if name in self._complete:
            raise DatasetError(f"unit {unit_id!r} is complete already", shard=name)
        self._invalidate_manifest()
        info = write_shard(self.shards_dir, segments, name, splits, unit_id=unit_id)
        self._complete[name] = info
        return info

    def _invalidate_manifest(self) -> None:
        # The dataset is changing: a reader must not trust the old manifest meanwhile.
        if not self._manifest_removed:
            with contextlib.suppress(FileNotFoundError):
                (self.root / MANIFEST_FILE).unlink()
            self._manifest_removed = True

    def finalize(self, expected_units: Iterable[str] | None = None) -> dict[str, Any]:
        """Write ``manifest.json`` (atomically) from every complete shard on disk and return it.

        Refuses (``DatasetError``) if a ``.tmp`` or broken shard is present, a unit or segment id appears twice,
        or ``expected_units`` is given and the shards on disk are not exactly those units.
        """
        scan = scan_shards(self.root, deep=False)
        if scan.stale_tmp:
            raise DatasetError(f"unfinished shards present: {[p.name for p in scan.stale_tmp]}")
        if scan.broken:
            name, err = next(iter(scan.broken.items()))
            raise DatasetError(f"broken shard present: {err}", shard=name)
        infos = [scan.complete[k] for k in sorted(scan.complete)]
        units = Counter(i.unit_id for i in infos if i.unit_id is not None)
        if dup := sorted(u for u, c in units.items() if c > 1):
            raise DatasetError(f"units with more than one shard: {dup}")
        if expected_units is not None:
            expected = set(expected_units)
            got = set(units)
            if expected != got or any(i.unit_id is None for i in infos):
                raise DatasetError(f"shards do not match the expected units: missing {sorted(expected - got)[:10]}, "
                                   f"unexpected {sorted(got - expected)[:10]}"
                                   + (" and shards without a unit id" if any(i.unit_id is None for i in infos)
                                      else ""))
        seen: dict[str, str] = {}
        for info in infos:
            ids = np.load(self.shards_dir / info.name / "segment_id.npy", mmap_mode="r", allow_pickle=False)
            for sid in map(str, np.asarray(ids)):
                if sid in seen:
                    raise DatasetError(f"segment id {sid!r} also in shard {seen[sid]!r}", shard=info.name,
                                       file="segment_id.npy")
                seen[sid] = info.name
        split_counts = {s: 0 for s in SPLITS}
        map_counts: Counter[str] = Counter()
        split_map: dict[str, Counter[str]] = {s: Counter() for s in SPLITS}
        for info in infos:
            for s, n in info.split_counts.items():
                split_counts[s] += n
            map_counts.update(info.map_counts)
        # per (split, map): the shards store both per segment; a mixed shard needs its arrays
        for info in infos:
            d = self.shards_dir / info.name
            sp = np.asarray(np.load(d / "split.npy", mmap_mode="r", allow_pickle=False))
            mp = np.asarray(np.load(d / "map_id.npy", mmap_mode="r", allow_pickle=False))
            for s, m in zip(map(str, sp), map(str, mp), strict=True):
                split_map[s][m] += 1
        manifest: dict[str, Any] = {
            "format": FORMAT_NAME, "format_version": FORMAT_VERSION, "dataset_id": self.dataset_id,
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "generator_config": self.generator_config, "seed": self.seed, "code_version": self.code_version,
            "num_steps": SEGMENT_STEPS, "num_segments": sum(i.num_segments for i in infos),
            "counts": {"split": split_counts, "map": dict(sorted(map_counts.items())),
                       "split_map": {s: dict(sorted(c.items())) for s, c in split_map.items()}},
            "bytes_on_disk": sum(i.bytes for i in infos),
            "shards": [i.to_json() for i in infos],
        }
        manifest["checksum"] = manifest_checksum(manifest)
        _atomic_write_json(self.root / MANIFEST_FILE, manifest)
        return manifest

    # -- lifetime

    def close(self) -> None:
        self._lock.release()

    def __enter__(self) -> ManifestBuilder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()
