"""Every request and lab-file model refuses a value of the wrong JSON type:
``false`` / ``true`` / ``"1"`` for a number, ``0`` / ``"true"`` for a boolean
(the lax coercions schemathesis reported as ST201 on PUT /config,
POST /calibrations/* and POST /trials).  An int stays a fine float, so YAML
lab files written with ``width_m: 2`` still load."""
from __future__ import annotations

import inspect

import pytest
from pydantic import BaseModel, ValidationError

from hil import api_models, calibration_jobs, lab_config, trial_manager

BAD = {"number": [False, True, "1", "0.5"], "integer": [False, True, "1"], "boolean": [0, 1, "true", "yes"]}


def _models():
    seen = []
    for mod in (lab_config, calibration_jobs, trial_manager, api_models):
        for _, cls in inspect.getmembers(mod, inspect.isclass):
            if (issubclass(cls, BaseModel) and cls.__module__ == mod.__name__ and cls.model_fields
                    and cls.model_config.get("extra") == "forbid" and cls not in seen):
                seen.append(cls)
    return seen


def _scalar_type(prop: dict) -> str | None:
    types = {p.get("type") for p in prop.get("anyOf", [prop])} - {"null"}
    return types.pop() if len(types) == 1 and types <= set(BAD) else None


def _cases():
    for cls in _models():
        props = cls.model_json_schema()["properties"]
        for name, prop in props.items():
            kind = _scalar_type(prop)
            if kind:
                for bad in BAD[kind]:
                    yield pytest.param(cls, name, bad, id=f"{cls.__name__}.{name}={bad!r}")


CASES = list(_cases())


def test_every_model_is_covered():
    names = {c.values[0].__name__ for c in CASES}
    assert {"LabConfig", "ArenaModel", "PoseSourceModel", "TrialRequest", "ControllerRequest",
            "BoardParams", "CameraParams", "ArenaParams", "SelftestParams"} <= names, names


@pytest.mark.parametrize("cls, field, bad", CASES)
def test_wrong_json_type_is_refused(cls, field, bad):
    with pytest.raises(ValidationError) as e:
        cls.model_validate({field: bad})
    assert any(err["loc"][:1] == (field,) and err["type"] != "missing" for err in e.value.errors()), \
        e.value.errors()


def test_ints_for_floats_still_load_from_yaml(tmp_path):
    p = tmp_path / "lab.yaml"
    p.write_text("arena:\n  width_m: 2\n  height_m: 3\n  goal: [1, 0]\ntick_rate_hz: 10\n")
    cfg = lab_config.load_lab_config(p)
    assert cfg.arena.width_m == 2.0 and isinstance(cfg.arena.width_m, float) and cfg.tick_rate_hz == 10.0
    assert cfg.arena.goal == (1.0, 0.0)
    req = trial_manager.TrialRequest.model_validate({"goal": [1, 0], "max_time_s": 5})
    assert req.goal == (1.0, 0.0) and req.max_time_s == 5.0
    with pytest.raises(ValidationError):
        trial_manager.TrialRequest.model_validate({"goal": [False, 0]})
