"""A kernel numba's cache does not hold is compiled in a background process
while the caller runs the numpy path (same results); once built it is
loaded from the cache, not compiled in the caller's process."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil import grf_kernel

ROOT = Path(__file__).resolve().parents[1]

PROBE = r"""
import json, sys, time
import numpy as np
from hil import grf_kernel as K
from hil.grf_controller import GRFParams, draw
from hil.grf_tick import control_tick
pos = np.array([[0.0, 0.0], [0.2, 0.1], [0.1, -0.25]]); yaw = np.array([0.0, 1.0, 2.0])
seg = np.array([[[0.3, -1.0], [0.3, 1.0]], [[0.3, 1.0], [0.5, 1.0]]])
obs = np.array([[[-1.0, -1.0], [-1.0, 1.0]]])
vel = np.full((3, 2), 0.02)
P = GRFParams()
d = draw(np.random.default_rng(3), 3, P)
def tick(backend=None):
    return control_tick(pos, yaw, vel, seg, obs, (1.0, 0.0), vel, P, draws=d, object_centre=np.zeros(2),
                        backend=backend)[1]
first = tick()
out = {"building_after_first": K.building(), "loaded_after_first": "tick_kernel" in K._LOADED}
t = time.perf_counter()
while K.building() and time.perf_counter() - t < 300:
    tick()
    time.sleep(0.05)
last = tick()
disp = K.jit().tick_kernel
out.update(loaded_at_end="tick_kernel" in K._LOADED, hits=sum(disp.stats.cache_hits.values()),
           misses=sum(disp.stats.cache_misses.values()),
           same=bool(np.array_equal(first.velocities, last.velocities)
                     and np.array_equal(first.velocities, tick("numpy").velocities)))
print(json.dumps(out))
"""


@pytest.mark.skipif(not grf_kernel.available(), reason="numba is not importable: no kernel to build")
def test_uncached_kernel_is_built_in_the_background(tmp_path):
    env = {k: v for k, v in __import__("os").environ.items() if k not in ("HIL_GRF_BACKEND", "HIL_GRF_BUILD")}
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "numba-cache")          # nothing compiled yet
    p = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, cwd=ROOT,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["building_after_first"] == ["tick_kernel"] and not r["loaded_after_first"], r
    assert r["loaded_at_end"] and r["hits"] >= 1 and r["misses"] == 0, r   # loaded from the cache, not compiled here
    assert r["same"], r
    assert list((tmp_path / "numba-cache").rglob("*tick_kernel*.nbi"))
