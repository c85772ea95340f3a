"""Issue 21 item 9 (memory): a trial's rerun stream lets go of everything
when its trial ends: the live gRPC server stops serving, rerun's threads end,
and the freed native heap is handed back to the system."""
from __future__ import annotations

import socket
import threading
import types

import numpy as np
import pytest

import hil.trial_manager as tm
from hil.heap_trim import release_free_heap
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
    assert os_threads() <= before, (before, os_threads())
    assert (tmp_path / "t.rrd").stat().st_size > 0


def test_release_of_a_recorded_trial_returns_the_free_heap(monkeypatch):
    """TrialManager._release drops the recorder and then trims the C heap
    (the freed memory of the stream's threads goes back: RSS stays flat over
    hundreds of trials, see bench/bench_trial_leak.py); a trial without a
    recorder (fallback: recorded in its child process) does not trim."""
    calls = []
    monkeypatch.setattr(tm, "release_free_heap", lambda: calls.append(1) or True)
    monkeypatch.setattr(tm, "_release_rerun_streams", lambda: None)

    def handle(recorder):
        runner = types.SimpleNamespace(recorder=recorder)
        return types.SimpleNamespace(id="t1", store_error=None, runner=runner, io=1, latest=1, clock=1,
                                     csv=1, proc=1, ctrl=1, extra={})
    rec = types.SimpleNamespace(rec=object())
    h = handle(rec)
    mgr = types.SimpleNamespace(_lock=threading.Lock(), handles={"t1": h})
    tm.TrialManager._release(mgr, h)
    assert calls == [1] and mgr.handles == {} and rec.rec is None and h.runner is None
    h2 = handle(None)
    tm.TrialManager._release(types.SimpleNamespace(_lock=threading.Lock(), handles={"t1": h2}), h2)
    assert calls == [1]


@pytest.mark.skipif(not release_free_heap(), reason="needs glibc's malloc_trim")
def test_release_free_heap_is_safe_to_call_repeatedly_and_from_threads():
    errors = []

    def run():
        try:
            for _ in range(20):
                assert release_free_heap()
        except Exception as e:       # pragma: no cover - shown by the assert below
            errors.append(e)
    ts = [threading.Thread(target=run) for _ in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errors
