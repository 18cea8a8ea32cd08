"""Checks of our own for the schemathesis run of tests/test_contract.py (loaded through ``hooks`` in
tests/contract/schemathesis.toml; ``--checks all`` includes them).

* ``positive_data_is_schema_valid``: the config lets /plan and /route answer schema-valid data with 422
  (off the map, unreachable, ...). This check takes back what that could hide: a schema-valid request
  must never be refused as malformed (400) or as a schema violation (``validation_error``) -- the schema
  and the server's validation must agree exactly, except for the rules between fields that JSON Schema
  cannot state (``service.api.schemas.CROSS_FIELD_ERRORS``: equal array lengths, unique agent ids,
  route_index < alternatives), which carry those error types.
* ``EveryOperationSucceedsOnce``: each operation answered 2xx at least once (the examples in the schema
  reach a real plan and a real route), so the run exercised the pipeline, not only its error paths.
"""

from __future__ import annotations

import schemathesis

from service.api.schemas import CROSS_FIELD_ERRORS


@schemathesis.check
def positive_data_is_schema_valid(ctx, response, case):
    meta = case.meta
    if meta is None or not meta.generation.mode.is_positive or response.status_code not in (400, 422):
        return None
    try:
        code = response.json()["error"]["code"]
    except Exception:          # not our error body: response_schema_conformance reports that
        return None
    details = response.json()["error"].get("details") or [{}]
    if code == "validation_error" and all(d.get("type") in CROSS_FIELD_ERRORS for d in details):
        return None
    if response.status_code == 400 or code == "validation_error":
        raise AssertionError(f"schema-valid data refused as {code} ({response.status_code}): the schema "
                             f"and the server's validation disagree: {response.text[:500]}")
    return None


@schemathesis.check
class EveryOperationSucceedsOnce:
    def __init__(self):
        self.tested: set[str] = set()
        self.succeeded: set[str] = set()

    def after_response(self, ctx, response, case):
        self.tested.add(case.operation.label)
        if 200 <= response.status_code < 300:
            self.succeeded.add(case.operation.label)

    def after_run(self, ctx):
        never = sorted(self.tested - self.succeeded)
        if never:
            raise AssertionError("never answered 2xx: " + ", ".join(never))
