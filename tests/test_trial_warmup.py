"""The hardware trial warms the controller up before its wall clock starts
(a fresh server's first tick used to run 0.5-1 s late while numba loaded its
cached kernels), and the warm-up changes nothing in the trial."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil import grf_kernel
from hil.fallback import run_fallback_trial
from hil.scenarios import get_scenario
from hil.trial import TrialOptions

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("scenario", ["real-robot", "real-robot-paper-real"])
def test_warm_up_leaves_the_trial_unchanged(scenario):
    scn = get_scenario(scenario)
    opts = TrialOptions(seed=7, max_time_s=8.0)
    plain = run_fallback_trial(scn, opts).summary()
    warmed = run_fallback_trial(scn, opts, runner_hook=lambda runner, plant, io: runner.warm_up()).summary()
    for s in (plain, warmed):
        s.pop("wall_time_s", None)
    assert warmed == plain


PROBE = """
import json, sys
from hil import grf_kernel
from hil.fallback import run_fallback_trial
from hil.scenarios import get_scenario
from hil.trial import TrialOptions
seen = {}
def count():
    got = grf_kernel.loaded()       # ahead of time, or numba's cache
    return {"sense": int("sense_kernel" in got),
            "choose": int(bool(got & {"choose_kernel", "choose_kernel_real", "tick_kernel"}))}
def hook(runner, plant, io):
    if sys.argv[1] == "warm":
        runner.warm_up()
    seen.update(count())        # what is loaded before the first tick
run_fallback_trial(get_scenario(sys.argv[2]), TrialOptions(seed=1, max_time_s=0.3), runner_hook=hook)
print(json.dumps(seen))
"""


@pytest.mark.skipif(not grf_kernel.available(), reason="numba is not importable: no kernel to warm")
@pytest.mark.parametrize("scenario", ["real-robot", "real-robot-paper-real"])
def test_warm_up_loads_the_kernels_before_the_first_tick(scenario):
    """In a fresh process (as a freshly started server): without the warm-up no
    kernel is loaded when the first tick comes; with it, the sensing and the
    controller kernels are."""
    def probe(mode):
        p = subprocess.run([sys.executable, "-c", PROBE, mode, scenario], capture_output=True, text=True,
                           timeout=120, cwd=ROOT)
        assert p.returncode == 0, p.stderr[-2000:]
        return json.loads(p.stdout.strip().splitlines()[-1])
    assert probe("cold") == {"sense": 0, "choose": 0}
    warm = probe("warm")
    assert warm["sense"] >= 1 and warm["choose"] >= 1, warm
