"""The error responses each operation documents (every status it can answer, so the OpenAPI contract
holds under fuzzing: ``tests/test_contract.py``)."""

from __future__ import annotations

from service.api.schemas import ErrorResponse

# any operation behind access control (PLANNER_API_KEYS; off by default)
AUTH: dict[int | str, dict] = {
    401: {"model": ErrorResponse, "description": "no API key (only when PLANNER_API_KEYS is set)"},
    403: {"model": ErrorResponse, "description": "unknown API key (only when PLANNER_API_KEYS is set)"},
    429: {"model": ErrorResponse, "description": "over the key's quota; Retry-After says when to retry "
                                                 "(only when PLANNER_QUOTA_RPS is set)",
          "headers": {"Retry-After": {"description": "seconds", "schema": {"type": "integer"}}}},
}
NOT_READY: dict[int | str, dict] = {503: {"model": ErrorResponse, "description": "still loading"}}
# a GET answered from the loaded state
READ: dict[int | str, dict] = {**AUTH, **NOT_READY}
# an operation with a JSON body
BODY: dict[int | str, dict] = {
    400: {"model": ErrorResponse, "description": "malformed JSON"},
    404: {"model": ErrorResponse, "description": "unknown map, or unknown options.model (unknown_model: the "
                                                 "served names in the message and details)"},
    413: {"model": ErrorResponse, "description": "body over the limit"},
    415: {"model": ErrorResponse, "description": "not application/json"},
    422: {"model": ErrorResponse, "description": "invalid request (schema), or a request the map or model "
                                                 "cannot serve: pose or goal off the map, goal unreachable, "
                                                 "unknown goal lane, current state marked invalid"},
    **READ,
}
# POST /plan: back-pressure (service.admission) on top of the body operations' answers
PLAN: dict[int | str, dict] = {
    **BODY,
    503: {"model": ErrorResponse, "description": "still loading (not_ready), or overloaded: the admitted plans "
                                                 "are at PLANNER_MAX_ADMITTED_PLANS; Retry-After says when to "
                                                 "retry",
          "headers": {"Retry-After": {"description": "seconds (overloaded only)", "schema": {"type": "integer"}}}},
    504: {"model": ErrorResponse, "description": "deadline_exceeded: options.deadline_ms passed before the plan "
                                                 "was answered (while queued: it was not computed)"},
}
