"""Property tests of the request models, in process (no server): any JSON is either a valid request or a
``ValidationError`` -- never another exception -- and pydantic's verdict agrees with the published JSON
Schema (the OpenAPI components, checked by ``jsonschema``, an independent validator) except for the rules
between fields that JSON Schema cannot state (``CROSS_FIELD_ERRORS``)."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from service.api.schemas import CROSS_FIELD_ERRORS, PLAN_EXAMPLE, ROUTE_EXAMPLE, PlanRequest, RouteRequest
from tests.json_strategies import JSON, apply_mutation, mutations
from tests.test_service import EXAMPLE

MODELS = {"PlanRequest": PlanRequest, "RouteRequest": RouteRequest}


@pytest.fixture(scope="module")
def validators():
    import jsonschema
    from fastapi.openapi.utils import get_openapi

    from service.main import create_app

    app = create_app()
    spec = get_openapi(title="t", version="0", routes=app.routes)
    out = {}
    for name in MODELS:
        schema = {"$ref": f"#/components/schemas/{name}", "components": spec["components"]}
        out[name] = jsonschema.Draft202012Validator(schema, format_checker=jsonschema.FormatChecker())
    return out


def verdicts(name: str, value, validators) -> tuple[bool, bool, list[str]]:
    """(JSON Schema says valid, pydantic says valid, pydantic's error types)."""
    by_schema = validators[name].is_valid(value)
    try:
        MODELS[name].model_validate(value)
        return by_schema, True, []
    except ValidationError as exc:
        return by_schema, False, [str(e["type"]) for e in exc.errors()]


def assert_agree(name: str, value, validators) -> None:
    by_schema, by_model, types = verdicts(name, value, validators)
    if by_schema and not by_model:
        assert all(t in CROSS_FIELD_ERRORS for t in types), (name, types, json.dumps(value)[:400])
    else:
        assert by_schema == by_model, (name, by_schema, by_model, types, json.dumps(value)[:400])


BASES = {"PlanRequest": [json.loads(EXAMPLE.read_text()), PLAN_EXAMPLE], "RouteRequest": [ROUTE_EXAMPLE]}


def test_the_examples_are_valid_both_ways(validators):
    for name, bodies in BASES.items():
        for body in bodies:
            assert verdicts(name, body, validators) == (True, True, [])


@settings(max_examples=300, deadline=None)
@given(value=JSON, name=st.sampled_from(sorted(MODELS)))
def test_any_json_is_a_request_or_a_validation_error(validators, value, name):
    assert_agree(name, value, validators)


@settings(max_examples=600, deadline=None)
@given(data=st.data())
def test_pydantic_and_the_json_schema_agree_on_changed_requests(validators, data):
    name = data.draw(st.sampled_from(sorted(MODELS)))
    base = data.draw(st.sampled_from(BASES[name]))
    where, value, drop = data.draw(mutations(base))
    assert_agree(name, apply_mutation(base, where, value, drop), validators)
