"""Lane-level HD maps: containers, loaders (CARLA towns via Lanelet2, synthetic grid), fetching."""

from core.maps.registry import known_map_ids, load_map
from core.maps.types import Lane, LightPhase, RoadMap, StopLine, TrafficLightController

__all__ = ["Lane", "LightPhase", "RoadMap", "StopLine", "TrafficLightController", "known_map_ids", "load_map"]
