"""The layers of DESIGN.md decision 13, as import-linter contracts (.importlinter).

``lint-imports`` runs in .ci/run before pytest; these tests run it too, so the
README's test command covers the contracts, and check that the contracts name
every module (an unnamed module would be unconstrained)."""
from __future__ import annotations

import ast
import configparser
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / ".importlinter"
PACKAGES = ("hil", "calibration", "sim_fallback")

pytest.importorskip("importlinter", reason="import-linter is in the 'test' extra: pip install -e '.[test]'")


def _lint(config: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("lint-imports") or sys.executable
    cmd = [exe] if exe != sys.executable else [exe, "-c", "from importlinter.cli import lint_imports_command as c; c()"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([*cmd, "--config", str(config), "--no-cache"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)


def _modules() -> list[str]:
    out = []
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out.append(".".join(parts))
    return sorted(out)


def _layers() -> list[list[str]]:
    cp = configparser.ConfigParser()
    cp.read(CONFIG)
    lines = [ln.strip() for ln in cp["importlinter:contract:layers"]["layers"].splitlines() if ln.strip()]
    return [[m.strip() for m in ln.split(":")] for ln in lines]


def _package_imports_only_layered(mod: str, named: set[str]) -> bool:
    # a package __init__ that imports nothing of ours but layered modules (or
    # only documents its modules) needs no layer of its own
    init = ROOT / mod.replace(".", "/") / "__init__.py"
    if not init.exists():
        return False
    for n in ast.walk(ast.parse(init.read_text())):
        if isinstance(n, ast.ImportFrom):
            base = mod if n.level else ""
            target = ".".join(x for x in (base, n.module or "") if x)
            targets = [target] if n.module else [f"{target}.{a.name}" for a in n.names]
        elif isinstance(n, ast.Import):
            targets = [a.name for a in n.names]
        else:
            continue
        for t in targets:
            if t.split(".")[0] in PACKAGES and not any(t == m or t.startswith(m + ".") for m in named):
                return False
    return True


def test_lint_imports_keeps_every_contract():
    r = _lint(CONFIG)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout


def test_lint_imports_fails_when_a_layer_is_broken(tmp_path):
    # the same contracts with the layers upside down: the CI step must fail
    text = CONFIG.read_text()
    cp = configparser.ConfigParser()
    cp.read_string(text)
    layers = cp["importlinter:contract:layers"]["layers"]
    upside_down = "\n".join(reversed([ln for ln in layers.splitlines() if ln.strip()]))
    cp["importlinter:contract:layers"]["layers"] = "\n" + upside_down
    bad = tmp_path / "contracts.ini"
    with open(bad, "w") as f:
        cp.write(f)
    r = _lint(bad)
    assert r.returncode != 0
    assert "BROKEN" in r.stdout


def test_every_module_is_named_in_a_layer():
    named = {m for layer in _layers() for m in layer}
    unnamed = [m for m in _modules() if not _package_imports_only_layered(m, named)
               and not any(m == n or m.startswith(n + ".") for n in named)]
    assert unnamed == [], f"add these modules to a layer in .importlinter: {unnamed}"


def test_no_private_name_is_imported_from_another_package():
    # e.g. calibration/cli.py once took the server's private calibration_jobs._grab
    found = []
    for mod in _modules():
        path = ROOT / (mod.replace(".", "/") + ".py")
        if not path.exists():
            path = ROOT / mod.replace(".", "/") / "__init__.py"
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                top = node.module.split(".")[0]
                if top in PACKAGES and top != mod.split(".")[0]:
                    found += [f"{mod}: {node.module}.{a.name}" for a in node.names if a.name.startswith("_")]
    assert found == []


def _top_level_definitions(name: str) -> list[str]:
    found = []
    for mod in _modules():
        path = ROOT / (mod.replace(".", "/") + ".py")
        if not path.exists():
            path = ROOT / mod.replace(".", "/") / "__init__.py"
        for n in ast.parse(path.read_text()).body:
            if isinstance(n, (ast.ClassDef, ast.FunctionDef)) and n.name == name:
                found.append(mod)
            elif isinstance(n, ast.Assign) and any(isinstance(t, ast.Name) and t.id == name for t in n.targets):
                found.append(mod)
    return found


@pytest.mark.parametrize("name", ["Hub", "Task", "PROFILES", "NotFound", "XY", "write_report"])
def test_each_name_means_one_thing(name):
    # issue 22: each of these once meant two things (e.g. Hub: the live status
    # fan-out and the link I/O thread, now LinkHub)
    where = _top_level_definitions(name)
    assert len(where) == 1, where
