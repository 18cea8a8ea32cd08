"""Resumable writing of a dataset root: one shard per work unit, then a manifest (``core.data.store``'s layout).

A generator works in units (e.g. runs); the unit's shard is ``shard_name_for_unit(unit_id)``. Opening a
:class:`ManifestBuilder` on an existing root removes what a killed writer left in ``_tmp/``, moves shards that
fail their checks to ``corrupt/`` and reports the units whose shards are complete, so they are skipped;
``finalize`` writes the manifest from the shards present, refusing duplicate units or segment ids.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import logging
import os
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import fsspec

from core.data.store import (
    CORRUPT_DIR,
    FORMAT_NAME,
    FORMAT_VERSION,
    GENERATION_FILE,
    LOCK_FILE,
    MANIFEST_FILE,
    SHARD_SUFFIX,
    SHARDS_DIR,
    SPLITS,
    TMP_DIR,
    DatasetError,
    ShardInfo,
    _json_roundtrips,
    check_shard,
    code_version,
    dataset_id_for,
    filesystem,
    is_local,
    manifest_checksum,
    open_parquet,
    read_json,
    sha256_of,
    shard_name_for_unit,
    write_bytes_atomic,
    write_shard,
)
from core.scene import SEGMENT_STEPS, Segment

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ScanResult:
    complete: dict[str, ShardInfo]            # shard name -> its record, checked
    stale_tmp: list[str]                      # files left in _tmp/ by a killed writer
    broken: dict[str, DatasetError]           # shard name -> why it is not complete


def scan_shards(root: str | os.PathLike, *, deep: bool = True) -> ScanResult:
    """Classify everything under ``root/shards`` and ``root/_tmp`` without changing anything."""
    fs, path = filesystem(root)
    complete: dict[str, ShardInfo] = {}
    broken: dict[str, DatasetError] = {}
    stale = sorted(fs.ls(f"{path}/{TMP_DIR}", detail=False)) if fs.isdir(f"{path}/{TMP_DIR}") else []
    if fs.isdir(f"{path}/{SHARDS_DIR}"):
        for p in sorted(fs.ls(f"{path}/{SHARDS_DIR}", detail=False)):
            base = os.path.basename(p.rstrip("/"))
            if not base.endswith(SHARD_SUFFIX):
                name = base
                broken[name] = DatasetError("not a shard file (a format-1 shard directory?)", shard=name)
                continue
            name = base[: -len(SHARD_SUFFIX)]
            try:
                complete[name] = check_shard(fs, p, name, deep=deep)
            except DatasetError as e:
                broken[name] = e
    return ScanResult(complete, stale, broken)


def _clean(fs: fsspec.AbstractFileSystem, path: str, scan: ScanResult) -> None:
    for p in scan.stale_tmp:
        log.info("removing unfinished shard %s", p)
        fs.rm(p, recursive=True)
    if scan.broken:
        stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S%f")
        fs.makedirs(f"{path}/{CORRUPT_DIR}", exist_ok=True)
        for name, err in scan.broken.items():
            log.warning("moving broken shard %s to %s/: %s", name, CORRUPT_DIR, err)
            src = f"{path}/{SHARDS_DIR}/{name}" + ("" if fs.exists(f"{path}/{SHARDS_DIR}/{name}") else SHARD_SUFFIX)
            fs.mv(src, f"{path}/{CORRUPT_DIR}/{os.path.basename(src)}-{stamp}", recursive=True)


class _WriterLock:
    """An exclusive flock on ``<root>/.writer.lock`` (local roots; an object store has no locks: one writer)."""

    def __init__(self, fs: fsspec.AbstractFileSystem, path: str):
        self._f = open(f"{path}/{LOCK_FILE}", "a+") if is_local(fs) else None  # held for the writer's lifetime
        if self._f is not None:
            try:
                fcntl.flock(self._f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                self._f.close()
                raise DatasetError(f"another generator is writing {path} (it holds {LOCK_FILE})") from None

    def release(self) -> None:
        if self._f is not None and not self._f.closed:
            fcntl.flock(self._f.fileno(), fcntl.LOCK_UN)
            self._f.close()


def completed_units(root: str | os.PathLike, *, deep: bool = True, clean: bool = True) -> frozenset[str]:
    """Unit ids whose shards under ``root`` are complete (``deep``: every page's checksum verified).

    ``clean``: also remove stale ``_tmp/`` files and move broken shards to ``corrupt/`` (taking the writer lock,
    so it refuses while a generator runs). Use :class:`ManifestBuilder` to resume; this is its first step.
    """
    fs, path = filesystem(root)
    if clean and fs.isdir(path):
        lock = _WriterLock(fs, path)
        try:
            scan = scan_shards(root, deep=deep)
            _clean(fs, path, scan)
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

    Opening takes an exclusive lock on a local ``root``, pins (or checks) config + seed + code version in
    ``generation.json`` (a resume with other inputs would mix datasets: refused), removes stale ``_tmp/`` files,
    moves shards failing their checks to ``corrupt/``. Worker processes (Ray tasks, on other machines for an
    object-store root) may write shards themselves with :func:`write_shard` into :attr:`shards_dir` under
    ``shard_name_for_unit(unit_id)``; ``finalize`` reads every complete shard present.
    """

    def __init__(self, root: str | os.PathLike, generator_config: Mapping[str, Any], seed: int,
                 code_version_str: str | None = None, *, deep_resume_check: bool = True,
                 extra: Mapping[str, Any] | None = None):
        self.root = os.fspath(root)
        self.fs, self._path = filesystem(root)
        self.generator_config = dict(generator_config)
        if not _json_roundtrips(self.generator_config):
            raise DatasetError("generator config must survive a JSON round trip")
        self.seed = int(seed)
        self.code_version = code_version_str if code_version_str is not None else code_version()
        self.dataset_id = dataset_id_for(self.generator_config, self.seed, self.code_version)
        self.extra = dict(extra or {})                 # more manifest keys (convert: where it came from)
        self.fs.makedirs(f"{self._path}/{SHARDS_DIR}", exist_ok=True)
        self.shards_dir = f"{self.root.rstrip('/')}/{SHARDS_DIR}"
        self._lock = _WriterLock(self.fs, self._path)
        try:
            self._pin_generation()
            scan = scan_shards(self.root, deep=deep_resume_check)
            _clean(self.fs, self._path, scan)
            self._complete: dict[str, ShardInfo] = dict(scan.complete)
        except BaseException:
            self._lock.release()
            raise
        self._manifest_removed = False

    def _pin_generation(self) -> None:
        body = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "dataset_id": self.dataset_id,
                "generator_config": self.generator_config, "seed": self.seed, "code_version": self.code_version}
        path = f"{self._path}/{GENERATION_FILE}"
        if self.fs.exists(path):
            old = read_json(self.fs, path, shard=None, file=GENERATION_FILE)
            if not isinstance(old, dict):
                raise DatasetError("not a JSON object", file=GENERATION_FILE)
            differ = [k for k in ("format_version", "generator_config", "seed", "code_version")
                      if old.get(k) != body[k]]
            if differ:
                raise DatasetError(f"{self.root} was generated with a different {', '.join(differ)} "
                                   f"(dataset {old.get('dataset_id')!r}, now {self.dataset_id!r}); use a new root "
                                   "or delete this one", file=GENERATION_FILE)
        else:
            write_bytes_atomic(self.fs, path, _pretty(body))

    # -- state

    @property
    def completed_units(self) -> frozenset[str]:
        return frozenset(i.unit_id for i in self._complete.values() if i.unit_id is not None)

    def is_complete(self, unit_id: str) -> bool:
        return shard_name_for_unit(unit_id) in self._complete

    def has_shard(self, name: str) -> bool:
        return name in self._complete

    # -- writing

    def add_shard(self, unit_id: str | None, segments: Sequence[Segment], splits: str | Sequence[str], *,
                  name: str | None = None) -> ShardInfo:
        """Write the unit's shard (atomically); refuses a unit that is complete already. ``name`` overrides
        ``shard_name_for_unit(unit_id)`` (convert keeps the old shards' names, so the global order stays)."""
        if name is None:
            if unit_id is None:
                raise DatasetError("a shard needs a unit id or a name")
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
                self.fs.rm(f"{self._path}/{MANIFEST_FILE}")
            self._manifest_removed = True

    def finalize(self, expected_units: Iterable[str] | None = None) -> dict[str, Any]:
        """Write ``manifest.json`` (atomically) from every complete shard present and return it.

        Refuses (``DatasetError``) if an unfinished or broken shard is present, a unit or segment id appears
        twice, or ``expected_units`` is given and the shards present are not exactly those units.
        """
        scan = scan_shards(self.root, deep=False)
        if scan.stale_tmp:
            raise DatasetError(f"unfinished shards present: {[os.path.basename(p) for p in scan.stale_tmp]}")
        if scan.broken:
            name, err = next(iter(scan.broken.items()))
            raise DatasetError(f"broken shard present: {err}", shard=name)
        infos = [scan.complete[k] for k in sorted(scan.complete)]
        units = Counter(i.unit_id for i in infos if i.unit_id is not None)
        if dup := sorted(u for u, c in units.items() if c > 1):
            raise DatasetError(f"units with more than one shard: {dup}")
        if expected_units is not None:
            expected, got = set(expected_units), set(units)
            no_unit = any(i.unit_id is None for i in infos)
            if expected != got or no_unit:
                raise DatasetError(f"shards do not match the expected units: missing {sorted(expected - got)[:10]}, "
                                   f"unexpected {sorted(got - expected)[:10]}"
                                   + (" and shards without a unit id" if no_unit else ""))
        seen: dict[str, str] = {}
        split_map: dict[str, Counter[str]] = {s: Counter() for s in SPLITS}
        for k, info in enumerate(infos):
            path = f"{self._path}/{info.file}"
            rows = open_parquet(self.fs, path, shard=info.name).read(columns=["segment_id", "split", "map_id"])
            for sid, sp, mp in zip(*(rows.column(c).to_pylist() for c in ("segment_id", "split", "map_id")),
                                   strict=True):
                if sid in seen:
                    raise DatasetError(f"segment id {sid!r} also in shard {seen[sid]!r}", shard=info.name,
                                       file=info.file)
                seen[sid] = info.name
                split_map[sp][mp] += 1
            infos[k] = replace(info, sha256=sha256_of(self.fs, path))
        split_counts = {s: sum(split_map[s].values()) for s in SPLITS}
        map_counts: Counter[str] = Counter()
        for c in split_map.values():
            map_counts.update(c)
        manifest: dict[str, Any] = {
            "format": FORMAT_NAME, "format_version": FORMAT_VERSION, "dataset_id": self.dataset_id,
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "generator_config": self.generator_config, "seed": self.seed, "code_version": self.code_version,
            "num_steps": SEGMENT_STEPS, "num_segments": sum(i.num_segments for i in infos),
            "counts": {"split": split_counts, "map": dict(sorted(map_counts.items())),
                       "split_map": {s: dict(sorted(c.items())) for s, c in split_map.items()}},
            "bytes_on_disk": sum(i.bytes for i in infos),
            **self.extra,
            "shards": [i.to_json() for i in infos],
        }
        manifest["checksum"] = manifest_checksum(manifest)
        write_bytes_atomic(self.fs, f"{self._path}/{MANIFEST_FILE}", _pretty(manifest))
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


def _pretty(obj: Any) -> bytes:
    import json

    return json.dumps(obj, indent=1, sort_keys=True, allow_nan=False).encode()
