"""Storage failures: a full disk mid-trial ends the trial ``failed`` naming
the real cause ("disk full"), stops every robot, frees the slot; the server
keeps answering and /estop never fails; no trial child outlives the server; a
full or read-only data folder at start is one line, exit 2, no empty
trials.sqlite.

Faults are made three ways: the SQLite connection refusing writes with
SQLite's own "database or disk is full" (in-process, always), a real tiny
tmpfs (real ENOSPC; needs mount rights, skipped otherwise) and RLIMIT_FSIZE
(the kernel's file size limit, always)."""
from __future__ import annotations

import errno
import os
import resource
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.store import Store, StoreError
from test_server_util import ROOT, Server, free_port, lab_world, trial_state, wait_ended, wait_for

FULL = "database or disk is full"


class FullDisk:
    """Wraps a sqlite3 connection: every write fails as SQLite fails on ENOSPC
    (a failed COMMIT has already rolled the transaction back)."""

    def __init__(self, db):
        self._db = db
        self.full = True

    def _write(self, sql: str) -> bool:
        return self.full and sql.lstrip().split(None, 1)[0].upper() in ("INSERT", "UPDATE", "DELETE", "COMMIT")

    def execute(self, sql, *a):
        if self._write(sql):
            if self._db.in_transaction:
                self._db.execute("ROLLBACK")
            raise sqlite3.OperationalError(FULL)
        return self._db.execute(sql, *a)

    def executemany(self, sql, *a):
        if self._write(sql):
            raise sqlite3.OperationalError(FULL)
        return self._db.executemany(sql, *a)

    def __getattr__(self, name):
        return getattr(self._db, name)


def test_store_reports_disk_full_not_the_rollback_error(tmp_path):
    s = Store(tmp_path / "trials.sqlite")
    tid = s.create_trial("fallback", {})
    s._db = FullDisk(s._db)
    row = Store.metric_row(tid, 0, {"t": 0.0}, None)
    with pytest.raises(StoreError, match="disk full") as e:
        s.add_metrics([row])
    assert "rollback" not in str(e.value)
    with pytest.raises(StoreError, match="disk full"):
        s.set_state(tid, "failed")
    s._db.full = False
    s.add_metrics([row])               # the connection is usable again afterwards
    assert s.tick_count(tid) == 1


@pytest.fixture
def app_client(tmp_path):
    from fastapi.testclient import TestClient
    from hil.grf_server import ServerSettings, create_app
    app = create_app(ServerSettings(data_dir=tmp_path / "data"))
    with TestClient(app) as c:
        yield app, c


def _fail_disk_when_running(app, c, tid, ticks=5):
    wait_for(lambda: c.get(f"/trials/{tid}").json()["ticks"] > ticks, 60, what="ticks")
    store = app.state.store
    store._db = FullDisk(store._db)
    return store._db


def test_full_disk_mid_fallback_trial_fails_it_and_frees_the_slot(app_client):
    app, c = app_client
    r = c.post("/trials", json={"mode": "fallback", "robots": 3, "max_time_s": 600, "realtime_factor": 1.0,
                                "record_rrd": False, "start": True})
    assert r.status_code == 201, r.text
    tid = r.json()["id"]
    disk = _fail_disk_when_running(app, c, tid)
    st = wait_for(lambda: (lambda s: s if s["state"] not in ("starting", "running") else None)(
        c.get(f"/trials/{tid}").json()), 30, 0.1, "trial end")
    assert st["state"] == "failed" and "disk full" in st["error"], st
    assert "rollback" not in st["error"]
    h = app.state.manager.handles[tid]
    wait_for(lambda: not h.proc.is_alive(), 10, what="trial child to exit")
    # the server keeps answering; e-stop never fails; a new trial is refused with the cause
    assert c.post("/estop").status_code == 200
    assert c.get("/trials").status_code == 200
    r = c.post("/trials", json={"mode": "fallback", "start": True})
    assert r.status_code == 503 and "disk full" in r.json()["detail"], r.text
    # disk freed: the slot is free, a new trial runs
    disk.full = False
    r = c.post("/trials", json={"mode": "fallback", "robots": 2, "max_time_s": 2, "start": True,
                                "record_rrd": False})
    assert r.status_code == 201, r.text
    st2 = wait_for(lambda: (lambda s: s if s["state"] not in ("starting", "running") else None)(
        c.get(f"/trials/{r.json()['id']}").json()), 60, 0.1, "second trial end")
    assert st2["state"] == "finished", st2


def test_full_disk_mid_hardware_trial_stops_every_robot(app_client, tmp_path):
    from fastapi.testclient import TestClient
    from hil.grf_server import ServerSettings, create_app
    from hil.lab_config import parse_lab_config
    from sim_fallback.lab_sim import LabSim
    port = free_port(socket.SOCK_DGRAM)
    sim = LabSim(lab_world(3, port)).start()
    try:
        cfg = parse_lab_config(sim.lab_config(pose_port=port))
        app = create_app(ServerSettings(cfg, tmp_path / "hw"))
        with TestClient(app) as c:
            tid = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True,
                                          "record_rrd": False}).json()["id"]
            wait_for(lambda: any(l or r for l, r in sim.commanded().values()), 20, what="robots moving")
            _fail_disk_when_running(app, c, tid)
            t0 = time.monotonic()
            st = wait_for(lambda: (lambda s: s if s["state"] not in ("starting", "running") else None)(
                c.get(f"/trials/{tid}").json()), 30, 0.1, "trial end")
            assert st["state"] == "failed" and "disk full" in st["error"], st
            stops = wait_for(lambda: (lambda d: d if all(d.values()) else None)(sim.stopped_at(t0)), 5,
                             what="every robot stopped")
            assert stops
            time.sleep(0.3)
            assert all(v == (0, 0) for v in sim.commanded().values())
            r = c.post("/estop")
            assert r.status_code == 200, r.text
            assert app.state.manager.running_hardware() is None
    finally:
        sim.close()


def test_estop_answers_while_the_store_refuses_writes(app_client):
    app, c = app_client
    tid = c.post("/trials", json={"mode": "fallback", "robots": 2, "max_time_s": 600, "realtime_factor": 1.0,
                                  "record_rrd": False, "start": True}).json()["id"]
    wait_for(lambda: c.get(f"/trials/{tid}").json()["state"] == "running", 60, what="running")
    app.state.store._db = FullDisk(app.state.store._db)
    r = c.post("/estop")
    assert r.status_code == 200 and tid in r.json()["trials"], r.text
    st = wait_for(lambda: (lambda s: s if s["state"] not in ("starting", "running") else None)(
        c.get(f"/trials/{tid}").json()), 30, 0.1, "trial end")
    assert st["state"] in ("estopped", "failed"), st


# ------------------------------------------------------------ real processes
def _serve(data: Path, preexec=None, timeout=30):
    port = free_port()
    return subprocess.run([sys.executable, "-m", "hil.cli", "serve", "--port", str(port), "--data", str(data)],
                          cwd=ROOT, env=dict(os.environ), capture_output=True, text=True, timeout=timeout,
                          preexec_fn=preexec)


def test_full_data_folder_at_start_is_one_line_exit_2_and_no_empty_database(tmp_path):
    data = tmp_path / "data"

    def no_file_growth():
        resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0))
    p = _serve(data, no_file_growth)
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and str(data) in lines[0], p.stderr
    assert "Traceback" not in p.stderr
    assert not (data / "trials.sqlite").exists()
    assert not [f for f in data.iterdir()] if data.exists() else True


def _mount_tmpfs(path: Path, opts: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True,
                           timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=10)


@pytest.fixture
def tmpfs(tmp_path):
    mounted = []

    def make(name: str, opts: str) -> Path:
        p = tmp_path / name
        if not _mount_tmpfs(p, opts):
            pytest.skip("cannot mount a tmpfs here (needs root / CAP_SYS_ADMIN)")
        mounted.append(p)
        return p
    yield make
    for p in mounted:
        _umount(p)


def test_read_only_data_folder_at_start_is_one_line_exit_2(tmpfs):
    ro = tmpfs("ro", "ro,size=1m")
    p = _serve(ro / "data")
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "read-only" in lines[0] and "Traceback" not in p.stderr, p.stderr


def _fill(folder: Path) -> Path:
    """Fill the file system of ``folder`` to the last byte.  Unbuffered writes
    (``os.write``): a buffered file would raise ENOSPC again when closed."""
    filler = folder / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        size = 65536
        while size:
            try:
                os.write(fd, b"\0" * size)
            except OSError as e:
                if e.errno != errno.ENOSPC:
                    raise
                size //= 2                      # then the last partial pages
    finally:
        os.close(fd)
    return filler


def test_full_existing_data_folder_at_start_leaves_the_database_alone(tmpfs):
    mnt = tmpfs("small", "size=4m")
    data = mnt / "data"
    Store(data / "trials.sqlite").close()
    before = (data / "trials.sqlite").read_bytes()
    _fill(mnt)
    p = _serve(data)
    assert p.returncode == 2 and "disk full" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert (data / "trials.sqlite").read_bytes() == before


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _alive(pid: int) -> bool:
    try:
        st = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
        return st != "Z"
    except OSError:
        return False


def test_real_full_disk_mid_trial_on_a_real_server(tmpfs):
    """A real server on a 16 MB tmpfs: the disk fills up mid-trial."""
    mnt = tmpfs("disk", "size=16m")
    srv = Server(mnt / "data").start()
    try:
        c = srv.client()
        tid = c.post("/trials", json={"mode": "fallback", "robots": 3, "max_time_s": 3600,
                                      "realtime_factor": 2.0, "record_rrd": False, "start": True}).json()["id"]
        wait_for(lambda: trial_state(c, tid)["ticks"] > 5, 60, what="ticks")
        kids = [k for k in _children(srv.proc.pid) if _alive(k)]
        filler = _fill(mnt)
        st = wait_ended(c, tid, 60)
        assert st["state"] == "failed" and "disk full" in st["error"], st
        assert c.post("/estop").status_code == 200
        assert c.get("/api").status_code == 200
        r = c.post("/trials", json={"mode": "fallback", "start": True})
        assert r.status_code in (503, 201), r.text       # 201 if the disk had a page left
        if r.status_code == 503:
            assert "disk full" in r.json()["detail"]
        filler.unlink()
        srv.stop()
        assert srv.proc.returncode is not None
        wait_for(lambda: not any(_alive(k) for k in kids), 10, what="trial children to exit")
    finally:
        srv.stop()


def test_no_trial_child_outlives_a_killed_server(tmp_path):
    srv = Server(tmp_path / "data").start()
    try:
        c = srv.client()
        for _ in range(2):
            r = c.post("/trials", json={"mode": "fallback", "robots": 2, "max_time_s": 3600,
                                        "realtime_factor": 1.0, "record_rrd": False, "start": True})
            assert r.status_code == 201, r.text
            wait_for(lambda: trial_state(c, r.json()["id"])["state"] == "running", 60, what="running")
        kids = wait_for(lambda: [k for k in _children(srv.proc.pid) if _alive(k)], 10, what="children")
        srv.kill()
        wait_for(lambda: not any(_alive(k) for k in kids), 10, what="trial children to exit")
    finally:
        srv.stop()
