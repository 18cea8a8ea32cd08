"""Service settings and shared runtime objects (metrics)."""
