"""Hypothesis strategies for request fuzzing: any JSON value, and a valid body with one part changed."""

from __future__ import annotations

import json

from hypothesis import strategies as st

JSON = st.recursive(st.none() | st.booleans() | st.integers(-2**70, 2**70)
                    | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=12),
                    lambda inner: (st.lists(inner, max_size=4)
                                   | st.dictionaries(st.text(max_size=10), inner, max_size=4)),
                    max_leaves=20)


def mutations(draw_body: dict):
    """A valid body with one subtree (any depth) replaced by arbitrary JSON, or a key dropped."""
    paths = []

    def walk(node, path):
        paths.append(path)
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, (*path, k))
        elif isinstance(node, list) and node:
            walk(node[0], (*path, 0))
            walk(node[-1], (*path, len(node) - 1))

    walk(draw_body, ())
    return st.tuples(st.sampled_from(paths[1:]), JSON, st.booleans())


def apply_mutation(body: dict, path: tuple, value, drop: bool) -> dict:
    out = json.loads(json.dumps(body))
    node = out
    for p in path[:-1]:
        node = node[p]
    if drop and isinstance(node, dict):
        node.pop(path[-1], None)
    else:
        node[path[-1]] = value
    return out
