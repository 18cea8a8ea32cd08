"""numpy-only foundation: maps, lane graph, routing, geometry, rendering. Never imports torch."""
