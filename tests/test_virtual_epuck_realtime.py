"""The twin plays hardware: robots (and their radios, and the tracker) that the
PC's load cannot stop.  On the shared 2-core machine a twin at normal priority
got no CPU at all for 0.5-1.8 s at a time while other jobs ran (measured with
``bench/bench_twin_radio.py --probe``: both the twin and the server got
~0.02 CPU-s over such a gap, the machine 93-100 % busy elsewhere), so every
robot fell silent at the same instant and the server -- rightly, from what
it saw -- reported every link lost.  A real robot runs on its own processor
and goes on answering.  So a process that plays robots runs in the real-time
round-robin class (``run_as_hardware``), the server it starts at normal
priority (``run_as_pc``), and the robots' loop reports how late it ran its
timers (a twin that falls behind shows there, not as a radio fault).
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sim_fallback.realtime import is_hardware_thread, run_as_hardware, run_as_pc
from sim_fallback.server_loop import ServerLoop

ROOT = Path(__file__).resolve().parents[1]


def _policy_of_threads(pid: int) -> dict[int, bool]:
    return {int(t): is_hardware_thread(int(t)) for t in os.listdir(f"/proc/{pid}/task")}


def test_run_as_hardware_covers_the_threads_it_starts_and_not_the_server():
    out = {}

    def twin():
        out["set"] = run_as_hardware()
        if not out["set"]:
            return
        inner = threading.Thread(target=lambda: out.setdefault("inner", is_hardware_thread()))
        inner.start()
        inner.join()
        out["self"] = is_hardware_thread()
        # the PC side it starts runs at normal priority
        p = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                           capture_output=True, text=True, preexec_fn=run_as_pc, timeout=30)
        out["server_policy"] = int(p.stdout)
    t = threading.Thread(target=twin)
    t.start()
    t.join()
    if not out["set"]:
        pytest.skip("the system refuses the real-time class here (no CAP_SYS_NICE)")
    assert out["self"] and out["inner"]
    assert out["server_policy"] == os.SCHED_OTHER
    assert not is_hardware_thread()                 # the test's own thread is untouched


def _rt_allowed() -> bool:
    p = subprocess.run([sys.executable, "-c", "import os; os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(1))"],
                       capture_output=True, timeout=30)
    return p.returncode == 0


def test_lab_sim_realtime_runs_every_twin_thread_as_hardware(tmp_path):
    if not _rt_allowed():
        pytest.skip("the system refuses the real-time class here (no CAP_SYS_NICE)")
    lab = tmp_path / "lab.yaml"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        pose_port = s.getsockname()[1]
    p = subprocess.Popen([sys.executable, "-m", "sim_fallback.lab_sim", "--robots", "2", "--pose-port", str(pose_port),
                          "--radio", "realistic", "--realtime", "--write-lab", str(lab)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        ready = json.loads(p.stdout.readline())
        assert set(ready["ports"]) == {"e1", "e2"}
        policies = _policy_of_threads(p.pid)
        assert len(policies) >= 3 and all(policies.values()), policies    # main, robots' loop, plant, http
    finally:
        p.terminate()
        p.wait(10)
        p.stdout.close()
        p.stderr.close()


def test_the_robot_loop_reports_how_late_it_ran_its_timers(no_leaks):
    loop = ServerLoop()
    try:
        fired = threading.Event()
        loop.call_soon(lambda: time.sleep(0.25))       # the loop is held (as a starved twin is)
        loop.call_at(time.monotonic() + 0.01, fired.set)
        assert fired.wait(2)
        assert loop.max_lateness_s >= 0.2
        assert len(loop.late) == 1 and loop.late[0][1] >= 0.2
        loop.call_at(time.monotonic() + 0.01, fired.clear)
        time.sleep(0.1)
        assert len(loop.late) == 1                      # an on-time timer adds nothing
    finally:
        loop.close()
