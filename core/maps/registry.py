"""Known maps by id: the seven CARLA towns (from the cache) and the synthetic test maps."""

from __future__ import annotations

import functools
from pathlib import Path

from core.errors import MapLoadError, UnknownMapError
from core.maps.fetch import TOWNS, default_cache_dir
from core.maps.types import RoadMap

SYNTHETIC_MAPS = ("synthetic_grid",)


def known_map_ids() -> list[str]:
    return [*TOWNS, *SYNTHETIC_MAPS]


@functools.lru_cache(maxsize=16)
def load_map(map_id: str, cache_dir: Path | None = None) -> RoadMap:
    """Load a map by id (cached per process). Raises UnknownMapError listing the known ids."""
    if map_id in SYNTHETIC_MAPS:
        from core.maps.synthetic import synthetic_grid_map

        return synthetic_grid_map()
    if map_id not in TOWNS:
        raise UnknownMapError(map_id, known_map_ids())
    from core.maps.lanelet_loader import load_carla_town

    town_dir = Path(cache_dir or default_cache_dir()) / map_id
    if not (town_dir / "metadata.json").exists():
        raise MapLoadError(f"map {map_id} is not in the cache {town_dir.parent}; run `planner maps fetch` first")
    return load_carla_town(town_dir)
