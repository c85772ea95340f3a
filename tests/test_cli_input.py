"""The command line as a new user meets it, through real subprocesses
(``python -m hil.cli``): every bad argument or input file is one line on
stderr naming it, exit status 2, nothing written, no traceback; progress bars
only on a terminal; an interrupted demo writes its summary."""
from __future__ import annotations

import json
import os
import pty
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def hil(*args, cwd: Path, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "hil.cli", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout, **kw)


def listing(d: Path) -> set[str]:
    return {str(p.relative_to(d)) for p in d.rglob("*")}


def assert_one_line_error(p: subprocess.CompletedProcess, *names: str) -> str:
    err = p.stderr
    assert p.returncode == 2, (p.returncode, p.stdout, err)
    assert "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    for n in names:
        assert n in lines[0], (n, lines[0])
    assert p.stdout == "", p.stdout
    return lines[0]


# ---------------------------------------------------------------- hil demo
@pytest.mark.parametrize("args, named", [
    (["--max-time", "-5"], "--max-time"),
    (["--max-time", "nan"], "--max-time"),
    (["--max-time", "inf"], "--max-time"),
    (["--max-time", "0", "--quiet"], "--max-time"),
    (["--seed", "-1"], "--seed"),
    (["--seed", "1.5"], "--seed"),
    (["--robots", "200"], "--robots"),
    (["--robots", "0"], "--robots"),
    (["--scenario", "no-such-scenario"], "no-such-scenario"),
])
def test_demo_bad_argument_is_one_line_and_writes_nothing(tmp_path, args, named):
    p = hil("demo", "--out", tmp_path / "out", *args, cwd=tmp_path)
    assert_one_line_error(p, "hil demo", named)
    assert listing(tmp_path) == set()


def test_demo_unwritable_out_is_one_line(tmp_path):
    (tmp_path / "afile").write_text("x")
    before = listing(tmp_path)
    for out in (tmp_path / "afile" / "out", Path("/proc/hil-test-out"), tmp_path / "afile"):
        p = hil("demo", "--max-time", "1", "--quiet", "--out", out, cwd=tmp_path)
        assert_one_line_error(p, "--out", str(out.name))
    assert listing(tmp_path) == before


def test_demo_in_bounds_still_runs(tmp_path):
    p = hil("demo", "--max-time", "2", "--robots", "3", "--seed", "7", "--quiet", "--out", tmp_path / "o",
            cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["robots"] == 3 and s["seed"] == 7 and s["ended_by"] == "timeout"


# ------------------------------------------------------------ progress bars
def test_progress_bar_not_drawn_when_stderr_is_not_a_terminal(tmp_path):
    p = hil("demo", "--max-time", "30", "--no-record", "--out", tmp_path / "o", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "\r" not in p.stderr and "sim-s" not in p.stderr, p.stderr[:300]


def test_progress_bar_drawn_on_a_terminal(tmp_path):
    import fcntl
    import struct
    import termios
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 100, 0, 0))   # a 100-column terminal
    try:
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "demo", "--max-time", "30", "--no-record",
                                 "--out", str(tmp_path / "o")], cwd=tmp_path, env=env,
                                stdout=subprocess.DEVNULL, stderr=slave)
        os.close(slave)
        slave = None
        chunks = []
        while True:
            try:
                b = os.read(master, 4096)
            except OSError:
                break
            if not b:
                break
            chunks.append(b)
        assert proc.wait(120) == 0
    finally:
        os.close(master)
        if slave is not None:
            os.close(slave)
    out = b"".join(chunks).decode(errors="replace")
    assert "sim-s" in out and "\r" in out


# ------------------------------------------------------- interrupted demo
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupted_demo_writes_summary(tmp_path, sig):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "demo", "--realtime", "--max-time", "120",
                             "--link", "pty", "--quiet", "--out", str(out)], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # the trial is running once the poses file has a few data rows
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            poses = out / "poses.csv"
            if poses.exists() and poses.read_text().count("\n") > 12:
                break
            time.sleep(0.1)
        else:
            pytest.fail("the demo did not start")
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "every robot was sent stop" in stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["ended_by"] == "interrupted" and 0 < s["sim_time_s"] < 120


# ----------------------------------------------------------------- replay
def test_replay_of_a_binary_file_is_one_line(tmp_path):
    (tmp_path / "take.csv").write_bytes(bytes(range(256)) * 40)
    p = hil("replay", "take.csv", "--out", tmp_path / "o", cwd=tmp_path)
    assert_one_line_error(p, "hil replay", "take.csv", "not UTF-8")
    assert not (tmp_path / "o").exists()


def test_replay_missing_map_is_not_read_as_yaml_text(tmp_path):
    from hil.model import BodyPose, Frame
    from hil.sources.motive_csv import write_motive_csv
    write_motive_csv(tmp_path / "take.csv", [Frame(0.1 * k, {"a": BodyPose(0, 0, 0), "b": BodyPose(0.3, 0, 0)}, k)
                                            for k in range(5)])
    before = listing(tmp_path)
    # "a: object" would be valid YAML text: it must be taken as a (missing) file name
    p = hil("replay", "take.csv", "--map", "a: object", "--out", tmp_path / "o", cwd=tmp_path)
    assert_one_line_error(p, "--map", "no such file", "a: object")
    p = hil("replay", "missing.csv", "--out", tmp_path / "o", cwd=tmp_path)
    assert_one_line_error(p, "missing.csv", "no such file")
    assert listing(tmp_path) == before


# -------------------------------------------------------------- calibrate
def test_calibrate_arena_malformed_yaml(tmp_path):
    (tmp_path / "lab.yaml").write_text("arena: {width_m: 2\n  bad: [\n")
    p = hil("calibrate", "arena", "--config", "lab.yaml", "--virtual", "--out", tmp_path / "f.yaml", cwd=tmp_path)
    assert_one_line_error(p, "hil calibrate arena", "lab.yaml", "invalid YAML")
    assert listing(tmp_path) == {"lab.yaml"}


def test_calibrate_arena_missing_intrinsics_file(tmp_path):
    assert hil("calibrate", "arena", "--init", "--config", "lab.yaml", cwd=tmp_path).returncode == 0
    before = listing(tmp_path)
    text = (tmp_path / "lab.yaml").read_text()
    p = hil("calibrate", "arena", "--config", "lab.yaml", "--virtual", "--camera", "nope.yaml",
            "--out", tmp_path / "f.yaml", cwd=tmp_path)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.splitlines() == [p.stderr.strip()] and "nope.yaml" in p.stderr and "no such file" in p.stderr
    assert listing(tmp_path) == before and (tmp_path / "lab.yaml").read_text() == text


def test_calibrate_robots_without_arguments(tmp_path):
    p = hil("calibrate", "robots", cwd=tmp_path)
    assert_one_line_error(p, "hil calibrate robots", "--config", "--fallback")
    assert listing(tmp_path) == set()


def test_calibrate_robots_fallback_zero_robots_is_refused(tmp_path):
    p = hil("calibrate", "robots", "--fallback", "--robots", "0", "--config", "lab.yaml", cwd=tmp_path)
    assert_one_line_error(p, "--robots", "'0'")
    assert listing(tmp_path) == set()


@pytest.mark.parametrize("ids", ["10-x", "5-2", "x", "1,,-3"])
def test_calibrate_markers_bad_ids(tmp_path, ids):
    p = hil("calibrate", "markers", "robot", "--ids", ids, "--out", tmp_path / "m", cwd=tmp_path)
    assert_one_line_error(p, "hil calibrate markers", "--ids")
    assert listing(tmp_path) == set()


# ------------------------------------------------------------- experiment
@pytest.mark.parametrize("setting", ["max_time_s=-1", "max_time_s=0", "max_time_s=inf", "keep_from=5",
                                     "vmax_mps=1e308", "n_proposals=20000", "physics_dt_s=0",
                                     "traction_force_n=-1", "stale_after_s=nan"])
def test_experiment_set_out_of_bounds(tmp_path, setting):
    p = hil("experiment", "real-robot", "--runs", "1", "--out", tmp_path / "e", "--set", setting, cwd=tmp_path)
    assert_one_line_error(p, "--set", setting.split("=")[0])
    assert listing(tmp_path) == set()


def test_every_numeric_set_key_has_bounds():
    import typing
    from hil.experiments import spec
    for section in spec.SECTIONS:
        for name, tp in spec._fields(section).items():
            base = [a for a in typing.get_args(tp) if a is not type(None)] or [tp]
            if base[0] in (int, float):
                assert spec.bounds_of(section, name) is not None, f"{section}.{name} has no bounds"


def test_experiment_report_refuses_to_overwrite_a_plot_it_cannot_redraw(tmp_path):
    src = ROOT / "docs" / "results" / "real-robot"
    if not (src / "runs.jsonl").exists():
        pytest.skip(f"no committed results in {src}")
    d = tmp_path / "real-robot"
    shutil.copytree(src, d)
    assert not (d / "traces").exists()
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    p = hil("experiment", "report", d, cwd=tmp_path)
    assert_one_line_error(p, "hil experiment report", "real-robot", "traces", "--no-plots")
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before
    # --no-plots rewrites report.md only, the committed plots kept and linked
    p = hil("experiment", "report", d, "--no-plots", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    for name, data in before.items():
        if name.endswith(".png"):
            assert (d / name).read_bytes() == data
            assert f"({name})" in (d / "report.md").read_text()


def test_interrupted_demo_stops_the_robots_before_writing_the_summary(tmp_path, monkeypatch):
    """In-process: SIGINT during a wall-clock demo; the robots' stop comes
    first, then the summary (ended_by interrupted) is written."""
    import threading
    from hil import cli, fallback, trial
    order = []
    stop_all, write = fallback.DirectPlantIO.stop_all, trial.TrialResult.write
    monkeypatch.setattr(fallback.DirectPlantIO, "stop_all",
                        lambda self: (order.append("stop"), stop_all(self))[1])
    monkeypatch.setattr(trial.TrialResult, "write",
                        lambda self, d: (order.append(("write", self.ended_by)), write(self, d))[1])
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)}
    timer = threading.Timer(1.5, os.kill, (os.getpid(), signal.SIGINT))
    try:
        timer.start()
        rc = cli.main(["demo", "--realtime", "--link", "direct", "--max-time", "60", "--quiet",
                       "--no-record", "--out", str(tmp_path / "o")])
    finally:
        timer.cancel()
        for s, h in saved.items():
            signal.signal(s, h)
    assert rc == 130
    assert "stop" in order and order[-1] == ("write", "interrupted")
    assert order.index("stop") < len(order) - 1
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["ended_by"] == "interrupted"


# ---------------------------------------------------------------- hil serve
@pytest.mark.parametrize("args, named", [
    (["--port", "99999"], "--port"),
    (["--port", "0"], "--port"),
    (["--port", "http"], "--port"),
    (["--max-connections", "3"], "--max-connections"),
    (["--max-connections", "1e3"], "--max-connections"),
    (["--header-timeout", "nan"], "--header-timeout"),
    (["--body-timeout", "-1"], "--body-timeout"),
    (["--config", "no-such-lab.yaml"], "--config"),
    (["--token-file", "no-such-token"], "--token-file"),
    (["--host", "0.0.0.0"], "--allowed-host"),
    (["--allowed-host", "^^"], "--allowed-host"),
])
def test_serve_bad_argument_is_one_line_and_writes_nothing(tmp_path, args, named):
    p = hil("serve", "--data", tmp_path / "data", *args, cwd=tmp_path, timeout=30)
    assert_one_line_error(p, "hil serve", named)
    assert listing(tmp_path) == set()


def test_serve_on_a_port_in_use_is_one_line_exit_2(tmp_path):
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = hil("serve", "--data", tmp_path / "data", "--port", port, cwd=tmp_path, timeout=30)
    assert_one_line_error(p, "hil serve", "--port", str(port), "in use")
    assert listing(tmp_path) == set()
