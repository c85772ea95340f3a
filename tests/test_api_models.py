"""The server's request models: every field says what it is (the OpenAPI
document at /docs shows it), and the REST bounds are the command line's
(one module of bounds: hil.limits)."""
from __future__ import annotations

import inspect

import pytest
from pydantic import BaseModel, ValidationError

from hil import api_models, limits
from hil.api_models import TrialRequest
from hil.cli_args import MAX_ROBOTS, MAX_SEED, MAX_TIME_S


def _models():
    return [c for _, c in inspect.getmembers(api_models, inspect.isclass)
            if issubclass(c, BaseModel) and c.__module__ == api_models.__name__]


@pytest.mark.parametrize("cls", _models(), ids=lambda c: c.__name__)
def test_every_field_is_described(cls):
    props = cls.model_json_schema()["properties"]
    bare = [n for n, p in props.items() if not p.get("description")]
    assert not bare, f"{cls.__name__}: fields without a description: {bare}"


def test_rest_bounds_are_the_command_lines():
    assert (MAX_ROBOTS, MAX_SEED, MAX_TIME_S) == (limits.MAX_ROBOTS, limits.MAX_SEED, limits.MAX_TIME_S)
    TrialRequest.model_validate({"max_time_s": MAX_TIME_S, "robots": MAX_ROBOTS, "seed": MAX_SEED})
    for bad in ({"max_time_s": MAX_TIME_S * 1.001}, {"robots": MAX_ROBOTS + 1}, {"seed": MAX_SEED + 1},
                {"goal": [limits.COORD_M * 1.01, 0.0]}):
        with pytest.raises(ValidationError):
            TrialRequest.model_validate(bad)
    TrialRequest.model_validate({"goal": [limits.COORD_M, -limits.COORD_M]})
