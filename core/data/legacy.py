"""Read-only decoder of the format-1 store (memory-mapped ``.npy`` shards + manifest), for ``planner data convert``.

Nothing writes this format any more; this module exists so datasets generated before the Parquet store
(``data/full`` of December 2026) can be migrated. Format 1, per finalized root::

    manifest.json                  format "mgail-segments" v1, dataset id, config, seed, code version, checksum,
                                   shards: [{name, unit_id, num_segments, ..., files: {file: {sha256, bytes}}}]
    shards/<name>/<array>.npy      agent_state (S, 6, A, T) float32 [x, y, heading, speed, length, width];
                                   agent_valid (S, A, T); num_agents, num_lights, ego_index (S,) int32; seed,
                                   start_step (S,) int64; agent_ids (S, A) int64; agent_type (S, A) int8;
                                   fully_observed (S, A); light_ids (S, L) int64; light_states (S, L, T) int8;
                                   route_offsets (S+1,), lane_offsets / point_offsets (R+1,), lane_ids (K,),
                                   points (P, 2) float32; segment_id, map_id, run_id, split (S,) unicode
    shards/<name>/meta.json        list of S JSON objects
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from core.data.store import DatasetError, manifest_checksum
from core.scene import AgentTrajectories, RouteRef, Segment

LEGACY_VERSION = 1
STATE_FIELDS = ("x", "y", "heading", "speed", "length", "width")
ARRAYS = ("agent_state", "agent_valid", "num_agents", "agent_ids", "agent_type", "fully_observed", "ego_index",
          "seed", "start_step", "num_lights", "light_ids", "light_states", "route_offsets", "lane_offsets",
          "lane_ids", "point_offsets", "points", "segment_id", "map_id", "run_id", "split")


@dataclass(frozen=True)
class LegacyShard:
    name: str
    unit_id: str | None
    num_segments: int
    files: dict[str, dict[str, Any]]            # file name -> {"sha256", "bytes"}


def is_legacy(root: str | os.PathLike) -> bool:
    """A finalized format-1 root (a manifest saying v1)."""
    path = Path(root) / "manifest.json"
    try:
        m = json.loads(path.read_bytes())
    except (OSError, ValueError):
        return False
    return isinstance(m, dict) and m.get("format_version") == LEGACY_VERSION


class LegacyDataset:
    """A finalized format-1 dataset on a local disk: the manifest checked at open, shards decoded one at a time."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        try:
            m = json.loads((self.root / "manifest.json").read_bytes())
        except FileNotFoundError:
            raise DatasetError(f"no manifest.json under {self.root} (a format-1 dataset is converted only once its "
                               "generator has finalized it)", file="manifest.json") from None
        except ValueError as e:
            raise DatasetError(f"not valid JSON: {e}", file="manifest.json") from None
        if not isinstance(m, dict) or m.get("format") != "mgail-segments" or m.get("format_version") != 1:
            raise DatasetError("not a format-1 dataset", file="manifest.json")
        if m.get("checksum") != manifest_checksum(m):
            raise DatasetError("manifest checksum mismatch", file="manifest.json")
        self.manifest = m
        self.shards = [LegacyShard(s["name"], s["unit_id"], int(s["num_segments"]), dict(s["files"]))
                       for s in m["shards"]]

    def __len__(self) -> int:
        return sum(s.num_segments for s in self.shards)

    def _arrays(self, shard: LegacyShard, check_sha256: bool) -> dict[str, np.ndarray]:
        d = self.root / "shards" / shard.name
        for fname, rec in shard.files.items():
            p = d / fname
            if not p.is_file():
                raise DatasetError("file is missing", shard=shard.name, file=fname)
            if p.stat().st_size != rec["bytes"]:
                raise DatasetError("file size differs from the manifest", shard=shard.name, file=fname)
            if check_sha256:
                with open(p, "rb") as f:
                    if hashlib.file_digest(f, "sha256").hexdigest() != rec["sha256"]:
                        raise DatasetError("sha256 mismatch", shard=shard.name, file=fname)
        out = {}
        for name in ARRAYS:
            try:
                out[name] = np.load(d / f"{name}.npy", mmap_mode="r", allow_pickle=False)
            except (ValueError, OSError, EOFError) as e:
                raise DatasetError(f"cannot open as .npy: {e}", shard=shard.name, file=f"{name}.npy") from e
            if len(out[name]) < (shard.num_segments if name not in ("lane_offsets", "lane_ids", "point_offsets",
                                                                     "points") else 0):
                raise DatasetError("fewer rows than segments", shard=shard.name, file=f"{name}.npy")
        return out

    def shard_segments(self, k: int, *, check_sha256: bool = True) -> tuple[list[Segment], list[str]]:
        """Shard ``k``'s segments and their splits, in order (``check_sha256``: every file's bytes first)."""
        shard = self.shards[k]
        z = self._arrays(shard, check_sha256)
        metas = json.loads((self.root / "shards" / shard.name / "meta.json").read_bytes())
        if not isinstance(metas, list) or len(metas) != shard.num_segments:
            raise DatasetError(f"expected a list of {shard.num_segments} objects", shard=shard.name, file="meta.json")
        segments = []
        for j in range(shard.num_segments):
            a, nl = int(z["num_agents"][j]), int(z["num_lights"][j])
            state = z["agent_state"][j]
            r0, r1 = int(z["route_offsets"][j]), int(z["route_offsets"][j + 1])
            lo, po = z["lane_offsets"], z["point_offsets"]
            routes = [RouteRef(lane_ids=np.array(z["lane_ids"][lo[r]:lo[r + 1]]),
                               polyline=np.array(z["points"][po[r]:po[r + 1]])) for r in range(r0, r1)]
            segments.append(Segment(
                segment_id=str(z["segment_id"][j]), map_id=str(z["map_id"][j]), run_id=str(z["run_id"][j]),
                seed=int(z["seed"][j]), start_step=int(z["start_step"][j]),
                agents=AgentTrajectories(**{n: np.array(state[c, :a]) for c, n in enumerate(STATE_FIELDS)},
                                         valid=np.array(z["agent_valid"][j, :a])),
                agent_ids=np.array(z["agent_ids"][j, :a]), agent_type=np.array(z["agent_type"][j, :a]),
                fully_observed=np.array(z["fully_observed"][j, :a]), ego_index=int(z["ego_index"][j]),
                light_ids=np.array(z["light_ids"][j, :nl]), light_states=np.array(z["light_states"][j, :nl]),
                logged_route=routes[0], alternative_routes=tuple(routes[1:]), meta=metas[j],
            ))
        return segments, [str(s) for s in np.asarray(z["split"])]

    def __iter__(self) -> Iterator[Segment]:
        for k in range(len(self.shards)):
            yield from self.shard_segments(k, check_sha256=False)[0]
