"""Robot naming, the tick period / rate and the coordinate bound come from one
place, hil/limits.py (issue 22 item 9): walked over the tree as
tests/test_lab_model.py walks it for the marker dictionary.

Before: ``f"r{i}"`` in hil/link_io.py, hil/campaign_rigs.py and
calibration/cli.py; a 0.1 s tick default in hil/goto_pose.py; the 10 Hz
defaults of the lab file's ``tick_rate_hz`` and GRFParams' ``control_rate_hz``;
``COORD = 100.0`` in hil/lab_config.py beside limits.COORD_M, and the twin's
arena bound twice the lab file's."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

from hil.limits import COORD_M, SIZE_M, TICK_PERIOD_S, TICK_RATE_HZ

ROOT = Path(__file__).resolve().parents[1]
LIMITS = "hil/limits.py"
NAME_PREFIXES = ("r", "e", "epuck")             # robot_name, twin_robot_name, twin_tracking_name
PERIOD_NAMES = ("period_s", "tick_s", "tick_period_s", "control_period_s", "dt_s")
RATE_NAMES = ("tick_rate_hz", "control_rate_hz")


def _sources():
    for d in ("hil", "calibration", "sim_fallback"):
        for p in sorted((ROOT / d).rglob("*.py")):
            rel = p.relative_to(ROOT).as_posix()
            if rel != LIMITS:
                yield rel, ast.parse(p.read_text(encoding="utf-8"))


def _num(node, value) -> bool:
    return (isinstance(node, ast.Constant) and isinstance(node.value, (int, float))
            and not isinstance(node.value, bool) and float(node.value) == value)


def _field_default(node):
    """``x`` of ``Field(x, ...)``, else the node itself."""
    if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Field" and node.args:
        return node.args[0]
    return node


def robot_name_literals(tree) -> list[int]:
    """Lines of f"r{i}" / f"e{i + 1}" / f"epuck{i + 1}" (a prefix and one formatted value)."""
    out = []
    for n in ast.walk(tree):
        if (isinstance(n, ast.JoinedStr) and len(n.values) == 2 and isinstance(n.values[0], ast.Constant)
                and n.values[0].value in NAME_PREFIXES and isinstance(n.values[1], ast.FormattedValue)):
            out.append(n.lineno)
        if (isinstance(n, ast.BinOp) and isinstance(n.op, ast.Add) and isinstance(n.left, ast.Constant)
                and n.left.value in NAME_PREFIXES):
            out.append(n.lineno)
    return out


def tick_literals(tree) -> list[int]:
    """Lines where the tick period (0.1 s) or the tick rate (10 Hz) is written as a number."""
    out = []
    for n in ast.walk(tree):
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            a = n.args
            pos = a.posonlyargs + a.args
            pairs = list(zip(pos[len(pos) - len(a.defaults):], a.defaults))
            pairs += [(k, d) for k, d in zip(a.kwonlyargs, a.kw_defaults) if d is not None]
            out += [d.lineno for k, d in pairs if k.arg in PERIOD_NAMES and _num(d, TICK_PERIOD_S)]
            out += [d.lineno for k, d in pairs if k.arg in RATE_NAMES and _num(d, TICK_RATE_HZ)]
        elif isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name) and n.value is not None:
            v = _field_default(n.value)
            if (n.target.id in PERIOD_NAMES and _num(v, TICK_PERIOD_S)) or \
                    (n.target.id in RATE_NAMES and _num(v, TICK_RATE_HZ)):
                out.append(n.lineno)
        elif isinstance(n, ast.Call):
            f = n.func
            fname = f.id if isinstance(f, ast.Name) else getattr(f, "attr", "")
            if fname == "getattr" and len(n.args) == 3 and isinstance(n.args[1], ast.Constant) \
                    and n.args[1].value in PERIOD_NAMES and _num(n.args[2], TICK_PERIOD_S):
                out.append(n.lineno)            # getattr(clock, "period_s", 0.1)
            if fname.endswith("Clock") and n.args and _num(n.args[0], TICK_PERIOD_S):
                out.append(n.lineno)            # SimClock(0.1, ...)
            out += [k.value.lineno for k in n.keywords if k.arg in PERIOD_NAMES and _num(k.value, TICK_PERIOD_S)]
        elif isinstance(n, ast.BinOp) and isinstance(n.op, ast.Div) and _num(n.right, TICK_PERIOD_S):
            out.append(n.lineno)                # t / 0.1 (ticks from seconds)
    return out


def coord_literals(tree) -> list[int]:
    """Lines binding a top-level name to a number (the coordinate bound's kind)."""
    out = []
    for n in tree.body:
        targets = n.targets if isinstance(n, ast.Assign) else [n.target] if isinstance(n, ast.AnnAssign) else []
        value = getattr(n, "value", None)
        for t in targets:
            if isinstance(t, ast.Name) and "COORD" in t.id and value is not None and _num(value, COORD_M):
                out.append(n.lineno)
    return out


@pytest.mark.parametrize("finder", [robot_name_literals, tick_literals, coord_literals])
def test_only_hil_limits_writes_the_constant(finder):
    found = [f"{rel}:{line}" for rel, tree in _sources() for line in finder(tree)]
    assert found == [], f"take these from {LIMITS}: {found}"


@pytest.mark.parametrize("finder, code", [
    (robot_name_literals, 'names = [f"r{i}" for i in range(3)]'),
    (robot_name_literals, 'n = f"epuck{i + 1}"'),
    (tick_literals, 'period = float(getattr(clock, "period_s", 0.1))'),
    (tick_literals, 'def f(period_s: float = 0.1): pass'),
    (tick_literals, 'c = SimClock(0.1, plant.step)'),
    (tick_literals, 'ticks = dt / 0.1'),
    (tick_literals, 'class M:\n    tick_rate_hz: float = Field(10.0, ge=1)'),
    (tick_literals, 'class P:\n    control_rate_hz: float = 10.0'),
    (coord_literals, 'COORD = 100.0'),
])
def test_the_walk_finds_each_kind_of_literal(finder, code):
    # the walk itself can fail: each pattern it looks for is found in a snippet
    assert finder(ast.parse(code)) == [code.count("\n") + 1 if "class" in code else 1]


def test_one_coordinate_bound_for_the_lab_file_the_twin_and_the_requests():
    """COORD_M accepted, just past it refused, by the lab file, the twin's world and a REST request."""
    from hil.api_models import ObjectRequest
    from hil.lab_config import LabConfigError, parse_lab_config
    from sim_fallback.world_settings import WorldError, parse_world
    from pydantic import ValidationError

    def lab(x):
        return parse_lab_config({"arena": {"width_m": COORD_M, "height_m": 2.0},
                                 "objects": [{"name": "object", "pose": [x, 0.0, 0.0]}]})

    def twin(x):
        return parse_world({"arena": {"width_m": COORD_M, "height_m": 2.0},
                            "object": {"pose": [x, 0.0, 0.0], "size": [SIZE_M, 0.1]},
                            "robots": [{"name": "e1", "pose": [0.0, 0.0, 0.0]}]})

    lab(COORD_M), twin(COORD_M), ObjectRequest(pose=(COORD_M, 0.0, 0.0))
    past = COORD_M * 1.001
    with pytest.raises(LabConfigError):
        lab(past)
    with pytest.raises(WorldError):
        twin(past)
    with pytest.raises(ValidationError):
        ObjectRequest(pose=(past, 0.0, 0.0))
    with pytest.raises(WorldError, match="width_m"):      # the twin's arena: the lab file's bound, not twice it
        parse_world({"arena": {"width_m": COORD_M * 1.5, "height_m": 2.0}, "object": {},
                     "robots": [{"name": "e1", "pose": [0.0, 0.0, 0.0]}]})
