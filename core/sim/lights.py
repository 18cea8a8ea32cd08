"""Traffic-light states over time from the map's controllers, each with its own phase offset."""

from __future__ import annotations

import numpy as np

from core.maps.types import RoadMap
from core.scene import LIGHT_CODES, LIGHT_UNKNOWN


class LightSchedule:
    """States of every controlled light at time t: ``states(t_s) -> (L,) int8`` in ``light_ids`` order."""

    def __init__(self, road_map: RoadMap, offsets_s: np.ndarray | None = None):
        self.controllers = road_map.light_controllers
        self.light_ids = np.array(sorted({i for c in self.controllers for i in c.light_ids}), dtype=np.int64)
        self._row = {int(lid): k for k, lid in enumerate(self.light_ids)}
        self.offsets_s = np.zeros(len(self.controllers)) if offsets_s is None else np.asarray(offsets_s, dtype=float)

    @staticmethod
    def random(road_map: RoadMap, rng: np.random.Generator) -> LightSchedule:
        return LightSchedule(road_map, rng.uniform(0, [c.cycle_s for c in road_map.light_controllers]))

    def states(self, t_s: float) -> np.ndarray:
        out = np.full(len(self.light_ids), LIGHT_UNKNOWN, dtype=np.int8)
        for c, off in zip(self.controllers, self.offsets_s, strict=True):
            for lid, st in c.phase_at(t_s, off).states.items():
                out[self._row[lid]] = LIGHT_CODES[st]
        return out

    def row(self, light_id: int) -> int:
        return self._row.get(int(light_id), -1)
