"""The lab file is trusted input, and checked (issue 21 item 1): robot ports,
hosts and files, through the real server (``hil serve`` under uvicorn), the
CLI and the link's open path."""
from __future__ import annotations

import os
import pty
import stat
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
import yaml

from test_server_util import ROOT, Server

ROBOT = {"name": "e1", "rigid_body": "epuck1", "protocol": "epuck1-binary"}


def _lab(port: str, **extra) -> dict:
    return {"robots": [{**ROBOT, "port": port}], **extra}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("policy")
    with Server(tmp / "data") as s:
        yield s


@pytest.fixture
def victim(tmp_path):
    """A 0600 file a spy:// handler would truncate."""
    p = tmp_path / "victim"
    p.write_text("precious\n")
    os.chmod(p, 0o600)
    return p


def _bad_ports(tmp_path: Path, victim: Path) -> list[str]:
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    return [f"spy:///dev/null?file={victim}", "hwgrep://.*", "loop://", "alt:///dev/ttyS0?class=Serial",
            "/etc/passwd", str(victim), str(fifo), "/dev/tty/../../etc/passwd", "/dev/loop0", "/dev/sda",
            "socket://10.1.2.3:1000", "rfc2217://192.0.2.7:2217", "socket://example.com:1000",
            "socket://127.0.0.1:1000?logging=debug", "file:///etc/passwd"]


def test_bad_robot_ports_are_refused_by_validate_put_and_never_opened(server, tmp_path, victim):
    """Old code: spy:// and the rest passed /config/validate and PUT /config, and
    the next e-stop opened the spy file with O_TRUNC (the victim emptied)."""
    with server.client() as c:
        for port in _bad_ports(tmp_path, victim):
            v = c.post("/config/validate", json=_lab(port)).json()
            assert v["valid"] is False, port
            assert "robots[0].port" in v["errors"] and "\n" not in v["errors"], v
            r = c.put("/config", json=_lab(port))
            assert r.status_code == 422, (port, r.status_code)
            c.post("/estop")
        assert c.get("/config").json()["robots"] == []
    assert victim.read_text() == "precious\n"


def test_allowed_ports_and_hosts_pass(server):
    from hil import device_policy as dp
    ok = [dp.LOOPBACK_PORT, "/dev/rfcomm0", "/dev/ttyUSB0", "/dev/serial/by-id/usb-FTDI_X-if00-port0",
          "/dev/pts/7", "socket://127.0.0.1:1000", "socket://127.0.0.3:1000", "rfc2217://localhost:2217"]
    with server.client() as c:
        for port in ok:
            assert c.post("/config/validate", json=_lab(port)).json() == {"valid": True, "errors": None}, port
        # a lab's allow-list adds hosts and patterns; without it the same file is refused
        lab = _lab("socket://10.0.0.12:1000", allow={"hosts": ["10.0.0.0/24"], "port_patterns": ["/dev/ttyBT*"]})
        assert c.post("/config/validate", json=lab).json()["valid"] is True
        lab["robots"][0]["port"] = "/dev/ttyBT3"
        assert c.post("/config/validate", json=lab).json()["valid"] is True
        del lab["allow"]
        assert c.post("/config/validate", json=lab).json()["valid"] is True   # /dev/tty* by default
        lab["robots"][0]["port"] = "socket://10.0.0.12:1000"
        assert c.post("/config/validate", json=lab).json()["valid"] is False
        for bad_allow in ({"hosts": ["0.0.0.0/0"]}, {"hosts": ["::/0"]}, {"port_patterns": ["/etc/*"]},
                          {"port_patterns": ["/dev/../etc/*"]}):
            v = c.post("/config/validate", json={**_lab("/dev/rfcomm0"), "allow": bad_allow}).json()
            assert v["valid"] is False, bad_allow


@pytest.mark.parametrize("field,value", [("server_address", "192.0.2.10"), ("local_interface", "0.0.0.0"),
                                         ("host", "0.0.0.0"), ("host", "203.0.113.5"),
                                         ("server_address", "motive.example.com")])
def test_pose_source_hosts_are_on_the_allow_list(server, field, value):
    """Old code: NatNet server_address sent anywhere; local_interface 0.0.0.0 listened on every interface."""
    with server.client() as c:
        v = c.post("/config/validate", json={"pose_source": {"kind": "natnet", field: value}}).json()
        assert v["valid"] is False and f"pose_source.{field}" in v["errors"], v
        ok = {"pose_source": {"kind": "natnet", field: value}, "allow": {"hosts": [value]}}
        if value != "0.0.0.0":
            assert c.post("/config/validate", json=ok).json()["valid"] is True


def test_files_outside_the_lab_folders_are_refused_alike(server, tmp_path):
    """Old code: key_file read any file (and told its size); missing and existing
    paths outside gave different errors.  Now one message, whatever exists."""
    inside = server.data / "pose.key"          # no --config: the data folder is the one folder
    inside.write_text("k" * 32)
    link = server.data / "sneaky.key"
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to("/etc/hostname")
    outside = tmp_path / "other" / "pose.key"
    outside.parent.mkdir()
    outside.write_text("k" * 32)
    with server.client() as c:
        msgs = set()
        for p in ("/etc/shadow", "/etc/hil-no-such-file", str(outside), str(link), "/root",
                  str(server.data.parent / ".." / "x.key")):
            for section in ({"pose_source": {"kind": "udp-json", "key_file": p}},
                            {"camera": {"intrinsics": p}}, {"camera": {"floor": p}}):
                v = c.post("/config/validate", json=section).json()
                assert v["valid"] is False, (p, section)
                assert c.put("/config", json=section).status_code == 422
                msgs.add(v["errors"].split(":", 1)[1])
        assert len(msgs) == 1, msgs            # the same words for every path outside
        assert p not in next(iter(msgs))
        for section in ({"pose_source": {"kind": "udp-json", "key_file": str(inside)}},
                        {"pose_source": {"kind": "udp-json", "key_file": "pose.key"}},     # relative: its folder's
                        {"camera": {"intrinsics": str(server.data / "calibrations" / "1" / "cam.yaml")}}):
            assert c.post("/config/validate", json=section).json()["valid"] is True, section


def test_the_cli_refuses_the_lab_file_with_one_line(tmp_path, victim):
    lab = tmp_path / "lab.yaml"
    for data in (_lab(f"spy:///dev/null?file={victim}"), {"pose_source": {"kind": "udp-json", "key_file": "/etc/shadow"}}):
        lab.write_text(yaml.safe_dump(data))
        for cmd in (["-m", "hil.lab_convert", "check", str(lab)],
                    ["-m", "hil.cli", "serve", "--config", str(lab), "--data", str(tmp_path / "d"), "--port", "1"]):
            r = subprocess.run([sys.executable, *cmd], cwd=ROOT, capture_output=True, text=True, timeout=60)
            assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, (cmd, r.stderr)
            assert "Traceback" not in r.stderr
    assert victim.read_text() == "precious\n"


def _opened_by_someone(fifo: Path, stop: threading.Event, seen: list) -> None:
    while not stop.is_set():
        try:                 # a non-blocking write open succeeds only while a reader has the FIFO open
            fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
            os.close(fd)
            seen.append(time.monotonic())
        except OSError:
            pass
        time.sleep(0.002)


def test_the_port_is_checked_again_right_before_opening(tmp_path):
    """A lab-allowed device path whose symlink is switched to a FIFO after the
    lab file was accepted: e-stop and ping never open the FIFO (old code: no
    allow-list field at all, and every path was opened O_RDWR)."""
    master, slave = pty.openpty()
    tty = os.ttyname(slave)
    name = f"/dev/shm/hil-test-{uuid.uuid4().hex[:8]}"
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    os.symlink(tty, name)
    try:
        lab = {**_lab(name), "allow": {"port_patterns": ["/dev/shm/hil-test-*"]}}
        with Server(tmp_path / "data", lab) as s, s.client() as c:
            assert c.get("/config").json()["robots"][0]["port"] == name
            os.unlink(name)
            os.symlink(fifo, name)          # after validation: the target is no tty now
            stop, seen = threading.Event(), []
            watcher = threading.Thread(target=_opened_by_someone, args=(fifo, stop, seen), daemon=True)
            watcher.start()
            try:
                c.post("/estop")
                c.post("/robots/e1/ping")
                time.sleep(0.5)
            finally:
                stop.set()
                watcher.join(2)
            assert not seen, "the server opened a FIFO as a robot port"
    finally:
        os.unlink(name)
        os.close(master)
        os.close(slave)


def test_open_time_check_resolves_symlinks_and_wants_a_tty(tmp_path):
    from hil import device_policy as dp
    master, slave = pty.openpty()
    try:
        tty = os.ttyname(slave)
        assert dp.check_port_at_open(tty) == tty
        name = f"/dev/shm/hil-test-{uuid.uuid4().hex[:8]}"
        dp.allow(patterns=["/dev/shm/hil-test-*"])
        os.symlink(tty, name)
        try:
            assert dp.check_port_at_open(name) == tty          # what is opened is the resolved target
            os.unlink(name)
            f = tmp_path / "plain"
            f.write_text("x")
            for target in (str(f), "/dev/null", "/dev/ptmx", "/dev/tty", "/nonexistent"):
                os.symlink(target, name)
                with pytest.raises(dp.PolicyError, match="no serial"):
                    dp.check_port_at_open(name)
                os.unlink(name)
        finally:
            if os.path.lexists(name):
                os.unlink(name)
        for bad in ("/dev/tty", "/dev/ptmx", "/dev/console", "/dev/tty0"):
            if os.path.exists(bad):
                assert not dp.is_tty_device(os.stat(bad)), bad
        assert stat.S_ISCHR(os.stat(tty).st_mode) and dp.is_tty_device(os.stat(tty))
    finally:
        os.close(master)
        os.close(slave)


def test_link_open_refuses_what_the_policy_refuses(tmp_path, victim):
    """The link's own open path (a lab configuration that bypassed validation)."""
    from hil.epuck_link import SerialTransport, LinkError
    for url in (f"spy:///dev/null?file={victim}", "loop://", str(victim)):
        with pytest.raises(LinkError):
            SerialTransport(url)
    assert victim.read_text() == "precious\n"


def test_files_are_checked_again_right_before_they_are_read(tmp_path):
    """A key file swapped for a symlink out of the lab folder after the lab file
    was loaded: the read is refused with the same one line (LabConfigError)."""
    from hil.lab_config import LabConfigError, load_lab_config
    key = tmp_path / "pose.key"
    key.write_text("k" * 32)
    lab = tmp_path / "lab.yaml"
    lab.write_text(yaml.safe_dump({"pose_source": {"kind": "udp-json", "key_file": "pose.key"},
                                   "camera": {"intrinsics": "cam.yaml"}}))
    cfg = load_lab_config(lab)
    assert cfg.checked_file("pose_source.key_file") == str(key)          # relative: from the lab's folder
    assert cfg.checked_file("camera.intrinsics") == str(tmp_path / "cam.yaml")
    key.unlink()
    key.symlink_to("/etc/hostname")
    with pytest.raises(LabConfigError, match="inside the lab file's folder"):
        cfg.checked_file("pose_source.key_file")
    from hil.sources.factory import open_pose_source
    with pytest.raises(LabConfigError, match="inside the lab file's folder"):
        open_pose_source(cfg)
