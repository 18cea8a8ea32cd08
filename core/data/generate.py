"""``planner gen-data``: expert demonstrations on the CARLA towns, in parallel, resumable, deterministic.

A work unit is one episode (map, seed); its segments go to one shard named after the unit, so an
interrupted run resumes by skipping units whose shard is complete (checksums verified). Splits are by run:
80/10/10 train/val/test, stratified per town (``GenConfig.units``), and every Town10HD run goes to
``unseen_town`` (held out of train and val entirely). Units run in Ray workers (local by default, a cluster with
``ray_address``: then the output must be where every node can write, an fsspec URL such as ``s3://bucket/ds``
or a shared filesystem); each task writes its own shard, the driver only the manifest. With one worker they run
inline.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from core.data.builder import ManifestBuilder
from core.data.episodes import EpisodeConfig, run_episode
from core.data.store import SHARDS_DIR, shard_name_for_unit, write_shard

UNSEEN_TOWN = "carla_Town10HD"
TRAIN_TOWNS = ("carla_Town01", "carla_Town02", "carla_Town03", "carla_Town04", "carla_Town06", "carla_Town07")


@dataclass(frozen=True)
class GenConfig:
    name: str
    runs_per_town: dict[str, int]
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    density: tuple[int, int] = (24, 44)          # agents per episode, drawn per run
    seed: int = 0

    def units(self) -> list[tuple[str, str, int, str]]:
        """(unit id, map id, episode seed, split) for every run, in a fixed order.

        Splits are by run and stratified per town: 10 % test, 10 % val (at least one each once a town has
        three runs), the rest train, chosen by a hash of the unit id; Town10HD runs are all unseen_town.
        """
        out = []
        for map_id, runs in sorted(self.runs_per_town.items()):
            ids = [f"{map_id}-run{k:05d}" for k in range(runs)]
            ranked = sorted(ids, key=lambda u: hashlib.sha256(f"{self.seed}:{u}".encode()).hexdigest())
            n_hold = max(1, round(0.1 * runs)) if runs >= 3 else 0
            split = {u: "test" if r < n_hold else "val" if r < 2 * n_hold else "train" for r, u in enumerate(ranked)}
            for k, unit_id in enumerate(ids):
                out.append((unit_id, map_id, _derive_seed(self.seed, map_id, k),
                            "unseen_town" if map_id == UNSEEN_TOWN else split[unit_id]))
        return out

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["density"] = list(self.density)
        return d


CONFIGS = {
    # tests and smoke runs: well under a minute on 2 cores
    "small": GenConfig("small", {"carla_Town03": 3, "carla_Town01": 1, UNSEEN_TOWN: 1},
                       EpisodeConfig(num_steps=240, egos_per_window=6, window_stride=45), density=(24, 36)),
    # >= 30,000 training segments in under 15 minutes on 2 cores
    "full": GenConfig("full", {"carla_Town01": 55, "carla_Town02": 35, "carla_Town03": 95, "carla_Town04": 95,
                               "carla_Town06": 85, "carla_Town07": 55, UNSEEN_TOWN: 30},
                      EpisodeConfig(num_steps=375, egos_per_window=24, window_stride=75), density=(24, 44)),
}


def _derive_seed(base: int, map_id: str, k: int) -> int:
    return int(hashlib.sha256(f"{base}:{map_id}:{k}".encode()).hexdigest()[:8], 16)


def generate_unit(out_dir: str, unit_id: str, map_id: str, seed: int, split: str, episode: dict,
                  density: tuple[int, int]) -> dict:
    """Run one episode and write its shard. Returns a small summary (what a Ray task sends back)."""
    import numpy as np

    t0 = time.perf_counter()
    num_agents = int(np.random.default_rng(seed).integers(density[0], density[1] + 1))
    cfg = EpisodeConfig(**{**episode, "num_agents": num_agents})
    segments = run_episode(map_id, seed, cfg)
    info = write_shard(f"{out_dir.rstrip('/')}/{SHARDS_DIR}", segments, shard_name_for_unit(unit_id), split,
                       unit_id=unit_id)
    return {"unit": unit_id, "segments": len(segments), "split": split, "seconds": time.perf_counter() - t0,
            "shard": info.name}


def generate(config: GenConfig, out: str | os.PathLike, workers: int = 2, ray_address: str | None = None,
             progress: Callable[[int, int, int], None] | None = None) -> dict:
    """Generate (or resume) the dataset at ``out`` (a local path or an fsspec URL); returns the manifest."""
    units = config.units()
    with ManifestBuilder(out, config.to_dict(), config.seed) as builder:
        todo = [u for u in units if not builder.is_complete(u[0])]
        episode = dataclasses.asdict(config.episode)
        done = len(units) - len(todo)
        segs = 0
        if progress:
            progress(done, len(units), segs)
        if workers <= 1 and ray_address is None:
            for unit_id, map_id, seed, split in todo:
                segs += generate_unit(str(builder.root), unit_id, map_id, seed, split, episode,
                                      config.density)["segments"]
                done += 1
                if progress:
                    progress(done, len(units), segs)
        else:
            import ray

            ray.init(address=ray_address, num_cpus=None if ray_address else workers, include_dashboard=False,
                     log_to_driver=False, ignore_reinit_error=True,
                     runtime_env=None if ray_address is None else {"working_dir": None})
            try:
                task = ray.remote(num_cpus=1)(generate_unit)
                pending = [task.remote(str(builder.root), u, m, s, sp, episode, config.density)
                           for u, m, s, sp in todo]
                while pending:
                    ready, pending = ray.wait(pending, num_returns=1)
                    segs += ray.get(ready[0])["segments"]
                    done += 1
                    if progress:
                        progress(done, len(units), segs)
            finally:
                ray.shutdown()
        return builder.finalize(expected_units=[u[0] for u in units])
