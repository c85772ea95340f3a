"""Issue 21 (items 5, 6, 9): the server holds the robots' links; e-stops
coalesce on them; an e-stop after a start's answer always stops that trial;
ended trials release their handles.  Real uvicorn server, the lab twin."""
from __future__ import annotations

import os
import threading
import time

import pytest

from test_server_util import Server, lab_twin, robots_moving, trial_state, wait_ended, wait_for


@pytest.fixture
def lab():
    with lab_twin(3) as twin:
        yield twin


def proc_threads(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("Threads:"):
                return int(line.split()[1])
    return 0


def proc_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


class Peak:
    """Samples a process's threads and open files until stopped; the peaks."""

    def __init__(self, pid: int):
        self.pid, self.threads, self.fds = pid, proc_threads(pid), proc_fds(pid)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            try:
                self.threads = max(self.threads, proc_threads(self.pid))
                self.fds = max(self.fds, proc_fds(self.pid))
            except OSError:
                pass
            time.sleep(0.002)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join(2)


def settle(pid: int, for_s: float = 1.0) -> tuple[int, int]:
    time.sleep(for_s)
    return proc_threads(pid), proc_fds(pid)


def test_estop_burst_opens_no_link_and_starts_no_thread(lab, tmp_path):
    """200 e-stops from 8 clients while idle: one latched stop on the held
    links each; the server starts no thread and opens no port for them."""
    sim, cfg = lab
    with Server(tmp_path / "data", cfg) as srv:
        pid = srv.proc.pid
        clients = [srv.client() for _ in range(8)]
        for c in clients:                       # connections open before the baseline
            assert c.post("/estop").status_code == 200
        base_threads, base_fds = settle(pid)
        answers = []

        def burst(c):
            for _ in range(25):
                r = c.post("/estop")
                answers.append((r.status_code, r.json().get("configured_robots_stop_sent")))
        with Peak(pid) as peak:
            ts = [threading.Thread(target=burst, args=(c,)) for c in clients]
            for t in ts:
                t.start()
            for t in ts:
                t.join(60)
            time.sleep(0.5)
        print(f"200 e-stops: threads {base_threads} -> peak {peak.threads}, open files {base_fds} -> "
              f"peak {peak.fds}")
        assert len(answers) == 200 and all(a == (200, True) for a in answers), answers[:5]
        assert peak.threads <= base_threads + 2, (base_threads, peak.threads)
        assert peak.fds <= base_fds + 4, (base_fds, peak.fds)
        assert not robots_moving(sim)
        # the held links are the ones every robot answers on: connected, e-stop latched
        robots = clients[0].get("/robots").json()
        assert all(r["link"] and r["link"]["state"] == "connected" for r in robots), robots
        for c in clients:
            c.close()


def test_estop_right_after_a_start_answer_ends_the_trial_estopped(lab, tmp_path):
    """An e-stop sent 0-20 ms after ``POST /trials {start: true}`` answered:
    the trial ends ``estopped`` (ended_by estop) and no robot moves."""
    sim, cfg = lab
    with Server(tmp_path / "data", cfg) as srv:
        c = srv.client()
        for i, delay_ms in enumerate((0, 5, 20)):
            r = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True})
            assert r.status_code == 201, r.text
            tid = r.json()["id"]
            time.sleep(delay_ms / 1e3)
            e = c.post("/estop").json()
            st = wait_ended(c, tid, 30)
            assert st["state"] == "estopped" and st["ended_by"] == "estop", (delay_ms, e, st)
            assert st["ticks"] == 0 or tid in e["trials"], (delay_ms, e, st)
            time.sleep(0.3)
            assert not robots_moving(sim)


def test_ended_hardware_trials_release_their_handles(lab, tmp_path):
    """Three hardware trials (rerun recording on), each stopped: the server's
    threads come back to what they were after the first one ended."""
    sim, cfg = lab
    with Server(tmp_path / "data", cfg) as srv:
        c = srv.client()
        pid = srv.proc.pid

        def one():
            tid = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True,
                                          "record_rrd": True}).json()["id"]
            wait_for(lambda: trial_state(c, tid)["ticks"] > 3, 30, what="ticks")
            assert c.post(f"/trials/{tid}/stop").status_code == 200
            assert wait_ended(c, tid, 30)["state"] == "stopped"
            return tid
        one()
        base, _ = settle(pid, 1.5)
        tids = [one() for _ in range(3)]
        after, _ = settle(pid, 1.5)
        print(f"threads after the first trial {base}, after three more {after}")
        assert after <= base + 1, (base, after)
        # an ended trial's record is whole from the store: state, ticks, summary
        st = trial_state(c, tids[-1])
        assert st["state"] == "stopped" and st["ticks"] > 3 and st["summary"], st
        assert c.post(f"/trials/{tids[-1]}/stop").status_code == 409
