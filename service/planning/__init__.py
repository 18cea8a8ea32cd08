"""The /plan pipeline: request -> arrays (scene) -> core.planning (verify, rank, fallback) -> response (pipeline)."""
