"""The first ``hil demo`` on a fresh install, and kernel loading in later
processes (issue 25: <= 8 s wall for the first demo's trial; <= 0.3 s of
kernel loading later).

"Fresh install" is numba's cache emptied: every run here gets its own empty
``NUMBA_CACHE_DIR``, so nothing compiled before counts.  Measured, in one run
and with the load average printed:

* the first demo's trial (the wall time ``hil demo`` prints for it, and the
  process' wall time) with the default strategy: the kernels are compiled
  ahead of time in a background process (``hil.grf_kernel_build --aot``,
  ``hil.grf_kernel_aot``) while the trial runs the numpy path, whose results
  are the same, and used from the moment the build has ended;
* the same with ``HIL_GRF_BUILD=inline`` (compile in the trial's process at
  the first tick: the earlier behaviour), for comparison;
* whether both demos delivered at the same simulated time;
* kernel loading in a later process (the module the first demo's background
  build left): from the first kernel call (loading the module, or importing
  numba and loading its cache) to the loop's kernel having run once, wall
  and CPU, median over runs; and the same with HIL_GRF_AOT=0 (numba's cache
  only, the earlier way).

Exits 1 when a goal is missed.

    python bench/bench_first_demo.py [--quick]
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GOAL_TRIAL_S = 8.0
GOAL_LOAD_S = 0.3

PROBE = """
import json, time
import numpy as np
from hil.grf_controller import GRFParams
from hil.grf_tick import control_tick
pos = np.array([[0.0, 0.0], [0.2, 0.1]]); yaw = np.array([0.0, 1.0])
seg = np.array([[[0.3, -1.0], [0.3, 1.0]]])
w, c = time.perf_counter(), time.process_time()
control_tick(pos, yaw, np.zeros((2, 2)), seg, np.zeros((0, 2, 2)), (1.0, 0.0), np.zeros((2, 2)), GRFParams(),
             np.random.default_rng(0), object_centre=np.zeros(2), backend="kernel")
print(json.dumps({"wall": time.perf_counter() - w, "cpu": time.process_time() - c}))
"""


def demo(cache: str, out: str, inline: bool) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache)
    env.pop("HIL_GRF_BACKEND", None)
    if inline:
        env["HIL_GRF_BUILD"] = "inline"
    else:
        env.pop("HIL_GRF_BUILD", None)
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--quiet", "--out", out], capture_output=True,
                       text=True, env=env, cwd=ROOT, timeout=600)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise RuntimeError(f"hil demo failed: {p.stderr.strip()[-500:]}")
    m = re.search(r"sim-s in ([0-9.]+) s", p.stdout)
    summary = json.loads((Path(out) / "summary.json").read_text())
    return {"trial_s": float(m.group(1)), "process_s": wall, "delivered_at": summary["transport_time_s"]}


def wait_for_cache(cache: str, timeout_s: float = 300.0) -> float:
    """Seconds until the background build has written the loop's kernel."""
    t = time.perf_counter()
    while time.perf_counter() - t < timeout_s:
        built = (glob.glob(os.path.join(cache, "**", "hil_grf_kernels*.so"), recursive=True)
                 or glob.glob(os.path.join(cache, "**", "*tick_kernel*.nbi"), recursive=True))
        if built and not _builds_running():
            return time.perf_counter() - t
        time.sleep(0.25)
    raise RuntimeError("the background build did not fill the cache")


def _builds_running() -> bool:
    p = subprocess.run(["pgrep", "-f", "hil.grf_kernel_build"], capture_output=True, text=True)
    return bool(p.stdout.strip())


def load_time(cache: str, aot: bool = True) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache, HIL_GRF_BUILD="inline", HIL_GRF_AOT="1" if aot else "0")
    p = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, cwd=ROOT,
                       timeout=600)
    if p.returncode != 0:
        raise RuntimeError(p.stderr.strip()[-500:])
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    runs = 3 if args.quick else 7
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        bg_cache, in_cache = os.path.join(tmp, "cache-bg"), os.path.join(tmp, "cache-inline")
        bg = demo(bg_cache, os.path.join(tmp, "demo-bg"), inline=False)
        waited = wait_for_cache(bg_cache)
        inl = demo(in_cache, os.path.join(tmp, "demo-inline"), inline=True)
        warm = demo(bg_cache, os.path.join(tmp, "demo-warm"), inline=False)
        hit = bg["trial_s"] <= GOAL_TRIAL_S
        ok &= hit
        print(f"first demo, background build (default): trial {bg['trial_s']:.1f} s wall, process "
              f"{bg['process_s']:.1f} s; the build filled the cache {waited:.1f} s after the demo ended; "
              f"goal <= {GOAL_TRIAL_S:.0f} s: {'met' if hit else 'MISSED'}")
        print(f"first demo, inline compile (HIL_GRF_BUILD=inline): trial {inl['trial_s']:.1f} s wall, "
              f"process {inl['process_s']:.1f} s")
        print(f"second demo (cache filled): trial {warm['trial_s']:.1f} s wall, process {warm['process_s']:.1f} s")
        same = bg["delivered_at"] == inl["delivered_at"] == warm["delivered_at"]
        ok &= same
        print(f"delivered at {bg['delivered_at']} / {inl['delivered_at']} / {warm['delivered_at']} sim-s: "
              f"{'the same' if same else 'DIFFERENT'}")
        jit_cache = os.path.join(tmp, "cache-jit")
        load_time(jit_cache, aot=False)                # fills numba's cache (compiles once)
        for aot, cache, what in ((True, bg_cache, "ahead-of-time module (default)"),
                                 (False, jit_cache, "numba's cache, HIL_GRF_AOT=0")):
            loads = [load_time(cache, aot) for _ in range(runs)]
            w = float(np.median([x["wall"] for x in loads]))
            c = float(np.median([x["cpu"] for x in loads]))
            line = (f"kernel loading in a later process, {what}: median of {runs} {w:.3f} s wall "
                    f"(min {min(x['wall'] for x in loads):.3f}), {c:.3f} s CPU")
            if aot:
                hit = w <= GOAL_LOAD_S
                ok &= hit
                line += f"; goal <= {GOAL_LOAD_S} s: {'met' if hit else 'MISSED'}"
            print(line)
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
