"""The /plan pipeline in small steps: request -> arrays (scene), verify, rank, fallback, pipeline."""
