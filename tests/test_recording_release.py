"""Issue 21 item 9 (memory): a trial's rerun stream lets go of everything
when its trial ends: the live gRPC server stops serving, rerun's threads end,
and rerun's allocator returns the pages of those ended threads."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import numpy as np

import hil.trial_manager as tm
from hil.recording import TrialRecorder, free_loopback_port


def os_threads() -> int:
    with open("/proc/self/status") as f:
        return next(int(ln.split()[1]) for ln in f if ln.startswith("Threads:"))


def serving(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1.0)
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_closed_recorder_stops_its_live_server_and_threads(tmp_path):
    """A recorder writing a file and serving live: after close and the
    manager's release step, the port refuses and the process's native
    threads are back to what they were before the recorder."""
    rng = np.random.default_rng(21)
    warm = TrialRecorder(tmp_path / "warm.rrd", "warm", serve=("127.0.0.1", free_loopback_port()))
    warm.close()
    warm.rec = None
    tm._release_rerun_streams()
    before = os_threads()
    port = free_loopback_port()
    r = TrialRecorder(tmp_path / "t.rrd", "t", serve=("127.0.0.1", port))
    assert r.live_url and serving(port)
    pos = rng.random((3, 2))
    for k in range(5):
        r.tick(k * 0.05, pos, ["searching"] * 3, pos, pos, pos, pos, 0.5, 0.1)
    r.close()
    r.rec = None
    tm._release_rerun_streams()
    assert not serving(port)
    # rerun's native threads end shortly after the release (seen: 2 of 12 runs still
    # had two a moment later): up to 3 s to wind down; a leaked thread never does
    deadline = time.monotonic() + 3.0
    while os_threads() > before and time.monotonic() < deadline:
        time.sleep(0.02)
    assert os_threads() <= before, (before, os_threads())
    assert (tmp_path / "t.rrd").stat().st_size > 0


def mimalloc_options(env: dict) -> str:
    """mimalloc's option report (MIMALLOC_VERBOSE) of a fresh process that imports hil.recording."""
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("MIMALLOC_")}, **env,
           "MIMALLOC_VERBOSE": "1"}
    out = subprocess.run([sys.executable, "-c", "import hil.recording"], env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stderr


def test_rerun_allocator_purges_pages_of_ended_threads():
    """Each trial's stream ends its threads; rerun's allocator (mimalloc)
    must give their pages back (else the idle server grows ~100 KB per
    hardware trial): importing the recorder turns that on before rerun loads."""
    assert "option 'abandoned_page_purge': 1" in mimalloc_options({})


def test_a_users_mimalloc_setting_wins():
    assert "option 'abandoned_page_purge': 0" in mimalloc_options({"MIMALLOC_ABANDONED_PAGE_PURGE": "0"})
