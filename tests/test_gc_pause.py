"""hil/gc_pause.py: the start-up heap leaves the collector once (issue 25: full
collections of it stalled NatNet hardware trials by 0.6-1.1 s; the figures are
bench/bench_pose_source_jitter.py's)."""
from __future__ import annotations

import subprocess
import sys

from test_server_util import ROOT

SCRIPT = """
import gc
import hil.trial, hil.sources.natnet_live          # a server's imports
from hil.gc_pause import freeze_once
assert gc.get_freeze_count() == 0
assert freeze_once() is True
frozen = gc.get_freeze_count()
assert frozen > 10000, frozen                      # the imports are out of every collection
assert freeze_once() is False and gc.get_freeze_count() == frozen   # once only
junk = [[i] for i in range(1000)]
assert gc.get_count()[0] >= 0
del junk
print(frozen)
"""


def test_freeze_once_moves_the_start_up_heap_out_of_collections():
    r = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert int(r.stdout.strip()) > 10000
