"""A server process imports no physics (DESIGN.md decision 13): `import
hil.grf_server`, building the app and answering requests load neither pymunk
nor numba (nor OpenCV or rerun) until a trial needs them, and a running `hil
serve` process has none of their libraries mapped."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from test_server_util import Server

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("pymunk", "numba", "cv2", "rerun", "sim_fallback")


def test_importing_and_serving_loads_no_physics(tmp_path):
    code = f"""
import sys
import hil.grf_server as g
print(sorted(m for m in {HEAVY!r} if m in sys.modules))
from fastapi.testclient import TestClient
with TestClient(g.create_app(g.ServerSettings(data_dir={str(tmp_path / 'data')!r}))) as c:
    for path in ("/api", "/config", "/robots", "/trials", "/recordings", "/calibrations", "/openapi.json"):
        assert c.get(path).status_code == 200, path
print(sorted(m for m in {HEAVY!r} if m in sys.modules))
"""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["[]", "[]"], out.stdout


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc (Linux)")
def test_a_running_hil_serve_maps_no_physics_library(tmp_path):
    with Server(tmp_path / "data") as srv:
        srv.client().get("/api")
        maps = Path(f"/proc/{srv.proc.pid}/maps").read_text()
    libs = sorted({line.split()[-1] for line in maps.splitlines() if any(h in line for h in HEAVY)})
    assert not libs, libs


def test_hil_help_loads_no_physics():
    # `hil --help` builds every subcommand's parser (the experiments' `--set`
    # sections among them): none may load pymunk or numba (hil/experiments/spec.py
    # once imported sim_fallback.plant at module level for PlantSettings)
    code = f"""
import sys
import hil.cli
try:
    hil.cli.main(["--help"])
except SystemExit:
    pass
print("LOADED", sorted(m for m in {HEAVY!r} if m in sys.modules))
"""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "usage" in out.stdout
    assert out.stdout.strip().splitlines()[-1] == "LOADED []", out.stdout[-500:]


def test_the_experiment_sections_still_type_the_plant():
    from hil.experiments import spec
    assert list(spec.SECTIONS) == ["controller", "plant", "trial"]
    assert spec.SECTIONS["plant"].__name__ == "PlantSettings"
    assert "traction_force_n" in spec.settable_keys()["plant"]
