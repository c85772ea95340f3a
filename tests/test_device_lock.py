"""hil.device_lock: keys, all-or-nothing, the shared lock folder's
permissions (a second user can neither delete a lock nor plant a symlink),
the holder's PID from the kernel, and the tty's own flock."""
from __future__ import annotations

import fcntl
import os
import stat
import subprocess
import sys
import tty

import pytest
import serial

from hil.device_lock import (Device, DeviceBusy, DeviceLockError, DeviceLocks, camera_device, lab_devices,
                             lock_dir, lock_file_name, port_key)
from hil.lab_config import parse_lab_config
from test_server_util import ROOT

HOLD = """
import sys, time
from hil.device_lock import Device, DeviceLocks
keys = sys.argv[2:]
locks = DeviceLocks(sys.argv[1]).acquire([Device(k, k) for k in keys])
print("held", flush=True)
sys.stdin.read()
"""


def holder(folder, *keys, user=None):
    """A process holding ``keys`` until its stdin closes."""
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(folder), *keys], cwd=ROOT, stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, user=user,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert p.stdout.readline().strip() == "held"
    return p


def release(p):
    p.stdin.close()
    p.wait(10)


@pytest.fixture
def a_pty():
    master, slave = os.openpty()
    tty.setraw(slave)
    yield os.ttyname(slave)
    os.close(master)
    os.close(slave)


def test_keys_name_one_device_once(tmp_path, a_pty):
    link = tmp_path / "rfcomm-e1"
    link.symlink_to(a_pty)
    assert port_key(str(link)) == port_key(a_pty) == "tty:" + os.path.realpath(a_pty)
    assert port_key("socket://localhost:1000") == port_key("socket://127.0.0.1:1000") == "tcp:127.0.0.1:1000"
    assert port_key("rfc2217://[::1]:7000?logging=debug") == "tcp:::1:7000"
    assert port_key("loopback") is None
    assert camera_device("0") == "video:" + os.path.realpath("/dev/video0")
    assert camera_device("http://localhost:8081/stream.mjpg") == "stream:http://127.0.0.1:8081/stream.mjpg"
    assert camera_device(str(tmp_path / "clip.mp4")) is None          # a file: not a device
    cfg = parse_lab_config({"robots": [{"name": "e1", "rigid_body": "a", "port": a_pty},
                                       {"name": "e2", "rigid_body": "b", "port": "socket://127.0.0.1:1000"}],
                            "pose_source": {"kind": "natnet", "server_address": "127.0.0.1", "multicast": True,
                                            "command_port": 1510, "data_port": 1511}})
    keys = [d.key for d in lab_devices(cfg)]
    assert keys == sorted(keys) and set(keys) == {port_key(a_pty), "tcp:127.0.0.1:1000",
                                                  "natnet:127.0.0.1:1510", "udp:1511"}
    assert [d.key for d in lab_devices(cfg, robots=["e2"], pose_source=False)] == ["tcp:127.0.0.1:1000"]
    # distinct keys never share a lock file
    assert lock_file_name("tty:/dev/a_b") != lock_file_name("tty:/dev/a/b")


def test_all_or_nothing_and_the_refusal_names_the_holder(tmp_path):
    p = holder(tmp_path, "udp:5005")
    try:
        mine = DeviceLocks(tmp_path)
        with pytest.raises(DeviceBusy) as e:
            mine.acquire([Device("tcp:127.0.0.1:1000", "robot e2"), Device("udp:5005", "pose source udp-json port 5005")])
        assert str(e.value).startswith(f"pose source udp-json port 5005 is in use by process {p.pid}")
        assert mine.held == []
        # the device taken before the refusal was let go: another process can have it
        q = holder(tmp_path, "tcp:127.0.0.1:1000")
        release(q)
    finally:
        release(p)
    with DeviceLocks(tmp_path) as mine:
        mine.acquire([Device("udp:5005", "x")])
        assert mine.held == ["udp:5005"]
        mine.retarget([Device("udp:6006", "y")])
        assert mine.held == ["udp:6006"]
        q = holder(tmp_path, "udp:5005")            # retarget let the old one go
        release(q)


def test_the_holder_pid_comes_from_the_kernel_when_the_file_lies(tmp_path):
    p = holder(tmp_path, "udp:7007")
    try:
        path = tmp_path / lock_file_name("udp:7007")
        path.write_text("1\n")                       # someone overwrote the PID
        with pytest.raises(DeviceBusy, match=f"process {p.pid}"):
            DeviceLocks(tmp_path).acquire([Device("udp:7007", "udp")])
    finally:
        release(p)


def test_a_planted_symlink_is_refused_and_never_followed(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("precious")
    folder = tmp_path / "locks"
    folder.mkdir()
    (folder / lock_file_name("udp:5005")).symlink_to(victim)
    with pytest.raises(DeviceLockError, match="symlink"):
        DeviceLocks(folder).acquire([Device("udp:5005", "udp")])
    assert victim.read_text() == "precious"


def as_nobody(*cmd) -> subprocess.CompletedProcess:
    """A shell command run as user nobody (the interpreter itself may be unreachable to them)."""
    return subprocess.run(list(cmd), user=65534, group=65534, capture_output=True, text=True, cwd="/")


def test_the_shared_lock_folder_keeps_other_users_from_deleting_or_stealing(tmp_path):
    d = lock_dir()
    st = os.stat(d)
    assert st.st_mode & stat.S_ISVTX and st.st_mode & 0o002, oct(st.st_mode)   # sticky, shared
    if os.geteuid() != 0:
        pytest.skip("needs root to act as a second user")
    key = f"udp:test-{os.getpid()}"
    with DeviceLocks() as mine:
        mine.acquire([Device(key, "udp test")])
        path = d / lock_file_name(key)
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o644
        assert path.read_text().strip() == str(os.getpid())
        # user nobody can neither delete the lock file nor take the lock
        rm = as_nobody("rm", "-f", str(path))
        assert rm.returncode != 0 and path.exists(), rm
        take = as_nobody("flock", "-n", "-x", str(path), "true")
        assert take.returncode != 0, take
    # a lock file another user created first blocks nobody and never gets their PID from us
    key2 = f"udp:test2-{os.getpid()}"
    pre = d / lock_file_name(key2)
    assert as_nobody("sh", "-c", f"echo 666 > {pre}").returncode == 0
    try:
        with DeviceLocks() as mine:
            mine.acquire([Device(key2, "udp test2")])
            assert pre.read_text() == "666\n"
            r = subprocess.run([sys.executable, "-c", HOLD, str(d), key2], cwd=ROOT, stdin=subprocess.DEVNULL,
                               capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
            assert r.returncode != 0 and f"in use by process {os.getpid()}" in r.stderr, r.stderr
            assert as_nobody("flock", "-n", "-x", str(pre), "true").returncode != 0
    finally:
        pre.unlink(missing_ok=True)


def test_the_tty_itself_is_locked(tmp_path, a_pty):
    dev = Device(port_key(a_pty), f"robot e1 port {a_pty}")
    with DeviceLocks(tmp_path) as mine:
        mine.acquire([dev])
        # a program that flocks the tty (pyserial exclusive=True) is refused
        with pytest.raises(serial.SerialException):
            serial.Serial(a_pty, exclusive=True)
    # and a program holding the tty's flock keeps us out, named by PID
    fd = os.open(a_pty, os.O_RDWR | os.O_NOCTTY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        with pytest.raises(DeviceBusy, match=f"port {a_pty} is in use by process {os.getpid()}"):
            DeviceLocks(tmp_path).acquire([dev])
    finally:
        os.close(fd)


def test_calibrate_camera_live_on_a_camera_another_process_holds_is_one_line(tmp_path):
    """``hil calibrate camera --live URL`` takes the camera's lock before it opens the stream."""
    url = "http://127.0.0.1:9/stream.mjpg"            # nothing listens: the refusal must come first
    p = holder(lock_dir(), camera_device(url))
    try:
        r = subprocess.run([sys.executable, "-m", "hil.cli", "calibrate", "camera", "--live", url,
                            "--out", str(tmp_path / "camera.yaml"), "--no-plot"], cwd=ROOT, capture_output=True,
                           text=True, timeout=60, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    finally:
        release(p)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert f"camera {url} is in use by process {p.pid}" in lines[0], lines
    assert not (tmp_path / "camera.yaml").exists()
