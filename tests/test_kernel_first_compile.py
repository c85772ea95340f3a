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
    env["HIL_GRF_AOT"] = "0"                    # the jit kernels' path (the ahead-of-time module: below)
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "numba-cache")          # nothing compiled yet
    p = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, cwd=ROOT,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["building_after_first"] == ["tick_kernel"] and not r["loaded_after_first"], r
    assert r["loaded_at_end"] and r["hits"] >= 1 and r["misses"] == 0, r   # loaded from the cache, not compiled here
    assert r["same"], r
    assert list((tmp_path / "numba-cache").rglob("*tick_kernel*.nbi"))


AOT_PROBE = r"""
import json, sys, time
import numpy as np
from hil import grf_kernel as K
from hil.grf_controller import GRFParams
from hil.grf_tick import control_tick
pos = np.array([[0.0, 0.0], [0.2, 0.1]]); yaw = np.array([0.0, 1.0]); seg = np.array([[[0.3, -1.0], [0.3, 1.0]]])
def tick(backend=None):
    return control_tick(pos, yaw, np.zeros((2, 2)), seg, np.zeros((0, 2, 2)), (1.0, 0.0), np.full((2, 2), 0.03),
                        GRFParams(), np.random.default_rng(0), object_centre=np.zeros(2), backend=backend)[1]
a = tick()
refused = []
m = K.aot()
ok = (np.zeros((2, 2)), np.zeros((2, 63, 2)), np.zeros((1, 2, 2)), 1, 0.5, np.zeros((2, 63, 2)),
      np.zeros((2, 63), bool), np.zeros((2, 63, 2)), np.zeros((2, 63), bool), np.zeros((2, 2), bool))
for k, bad in ((0, np.zeros((2, 2), np.float32)), (0, np.zeros((2, 4))[:, ::2]), (3, 1.0), (6, np.zeros((2, 63))),
               (9, np.zeros(4, bool))):
    args = list(ok)
    args[k] = bad
    try:
        m.sense_kernel(*args)
    except TypeError:
        refused.append(k)
m.sense_kernel(*ok)                      # the built types run
print(json.dumps({"aot": m is not None, "numba_imported": "numba" in sys.modules, "refused": refused,
                  "same": bool(np.array_equal(a.velocities, tick("numpy").velocities))}))
"""


@pytest.mark.skipif(not grf_kernel.available(), reason="numba is not importable: no kernel to build")
def test_ahead_of_time_module_runs_without_numba(tmp_path):
    """Built (python -m hil.grf_kernel_build --aot) into NUMBA_CACHE_DIR, the
    module is what a later process runs: the numpy path's results, and
    numba is not even imported; arguments of other types than it was built
    for are refused (a pycc function would reinterpret them), not run."""
    import os
    env = {k: v for k, v in os.environ.items() if k not in ("HIL_GRF_BACKEND", "HIL_GRF_BUILD", "HIL_GRF_AOT")}
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "cache")
    b = subprocess.run([sys.executable, "-m", "hil.grf_kernel_build", "--aot"], env=env, cwd=ROOT,
                       capture_output=True, text=True, timeout=900)
    if b.returncode != 0 and "pycc" in b.stderr:
        pytest.skip(f"numba.pycc cannot build here: {b.stderr.strip()[-200:]}")
    assert b.returncode == 0, b.stderr[-2000:]
    p = subprocess.run([sys.executable, "-c", AOT_PROBE], env=env, cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout.strip().splitlines()[-1]) == {"aot": True, "numba_imported": False, "same": True,
                                                             "refused": [0, 0, 3, 6, 9]}  # never reinterpreted


AUTO_PROBE = r"""
import json, sys, time
import numpy as np
from hil import grf_kernel as K
from hil.grf_controller import GRFParams
from hil.grf_tick import control_tick
pos = np.array([[0.0, 0.0], [0.2, 0.1]]); yaw = np.array([0.0, 1.0]); seg = np.array([[[0.3, -1.0], [0.3, 1.0]]])
def tick(backend=None):
    return control_tick(pos, yaw, np.zeros((2, 2)), seg, np.zeros((0, 2, 2)), (1.0, 0.0), np.full((2, 2), 0.03),
                        GRFParams(), np.random.default_rng(0), object_centre=np.zeros(2), backend=backend)[1]
first = tick()
out = {"building": K.building(), "aot_at_first": K.aot() is not None, "loaded_at_first": sorted(K.loaded())}
t = time.perf_counter()
while K.building() and time.perf_counter() - t < 900:
    time.sleep(0.2)
last = tick()
out.update(aot_at_end=K.aot() is not None, numba_compiled_here=sum(
    sum(d.stats.cache_misses.values()) for d in (K.jit().tick_kernel,)) if "numba" in sys.modules else 0,
    same=bool(np.array_equal(first.velocities, last.velocities)))
print(json.dumps(out))
"""


@pytest.mark.skipif(not grf_kernel.available(), reason="numba is not importable: no kernel to build")
def test_first_run_builds_the_ahead_of_time_module_in_the_background(tmp_path):
    """Nothing compiled yet: the first tick takes the numpy path while the
    module is built in the background; once built, the same process uses it
    (same velocities), having compiled nothing itself."""
    import os
    env = {k: v for k, v in os.environ.items() if k not in ("HIL_GRF_BACKEND", "HIL_GRF_BUILD", "HIL_GRF_AOT")}
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "cache")
    p = subprocess.run([sys.executable, "-c", AUTO_PROBE], env=env, cwd=ROOT, capture_output=True, text=True,
                       timeout=1200)
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r == {"building": ["aot"], "aot_at_first": False, "loaded_at_first": [], "aot_at_end": True,
                 "numba_compiled_here": 0, "same": True}, r
