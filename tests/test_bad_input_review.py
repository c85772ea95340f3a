"""Bad input found by the safety review: one line on stderr naming the file,
field or argument, exit status 2, nothing written, never a traceback (real
CLI subprocesses)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from hil.lab_config import LabConfigError, parse_lab_config
from test_server_util import ROOT, free_port


def hil(*args, cwd, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout)


def one_line_error(p, *needles):
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr, p.stderr
    assert p.stderr.strip().splitlines() == [p.stderr.strip()], p.stderr
    for n in needles:
        assert n in p.stderr, (n, p.stderr)


def listing(d):
    return {p.relative_to(d) for p in d.rglob("*")}


# ------------------------------------------------------------ sim2real
@pytest.mark.parametrize("value", ["50", "nan", "inf", "-inf", "-1"])
def test_sim2real_fix_out_of_range_or_not_finite(tmp_path, value):
    p = hil("sim2real", tmp_path / "x", "--fit", "--fix", f"traction_force_n={value}", "--out", tmp_path / "o",
            cwd=tmp_path)
    one_line_error(p, "--fix", "traction_force_n")
    assert not (tmp_path / "o").exists()


def test_sim2real_fix_every_fitted_constant(tmp_path):
    p = hil("sim2real", tmp_path / "x", "--fit", "--params", "traction_force_n", "--fix", "traction_force_n=1",
            "--out", tmp_path / "o", cwd=tmp_path)
    one_line_error(p, "nothing to fit")
    assert not (tmp_path / "o").exists()


def test_sim2real_fit_of_a_recording_without_contact_is_one_line(tmp_path):
    """fit_plant's own refusal (no tick with a robot touching the object)."""
    demo = tmp_path / "demo"
    p = hil("demo", "--max-time", "1", "--out", demo, cwd=tmp_path)
    assert p.returncode == 0 and (demo / "poses.csv").is_file(), p.stderr
    p = hil("sim2real", demo, "--fit", "--max-evals", "10", "--seeds", "1", "--out", tmp_path / "o",
            cwd=tmp_path)
    one_line_error(p, "touching the object")
    assert not (tmp_path / "o").exists()


def test_sim2real_map_that_is_not_text(tmp_path):
    binary = tmp_path / "map.bin"
    binary.write_bytes(bytes(range(256)) * 8)
    p = hil("sim2real", tmp_path / "x", "--map", binary, "--out", tmp_path / "o", cwd=tmp_path)
    one_line_error(p, str(binary), "UTF-8")
    if Path("/bin/ls").is_file():
        p = hil("sim2real", tmp_path / "x", "--map", "/bin/ls", "--out", tmp_path / "o", cwd=tmp_path)
        one_line_error(p, "/bin/ls")
    assert not (tmp_path / "o").exists()


# -------------------------------------------------- calibrate robots (camera)
def _camera_lab(tmp_path, intrinsics, floor):
    cfg = {"arena": {"width_m": 2.0, "height_m": 2.0},
           "objects": [{"name": "object", "marker_id": 60}],
           "robots": [{"name": "e1", "marker_id": 10, "port": "/dev/ttyhil-nope"}],
           "markers": {"robot_ids": "10"},
           "pose_source": {"kind": "camera", "device": str(tmp_path / "nope.mjpg")},
           "camera": {"intrinsics": str(intrinsics), "floor": str(floor)}}
    lab = tmp_path / "lab.yaml"
    lab.write_text(yaml.safe_dump(cfg))
    return lab


def _good_intrinsics(path):
    from hil.sources.camera_model import CameraIntrinsics
    CameraIntrinsics.from_fov().save(path)
    return path


@pytest.mark.parametrize("which, content", [
    ("intrinsics", b"\x00\x01garbage\xff\xfe" * 40),
    ("intrinsics", b"%YAML:1.0\n---\nsomething: 1\n"),
    ("intrinsics", b"camera_matrix: [1, 2, 3]\n"),
    ("floor", b"\x00\x01garbage\xff\xfe" * 40),
    ("floor", b"%YAML:1.0\n---\nfloor_homography: 3\n"),
])
def test_calibrate_robots_with_a_malformed_camera_file(tmp_path, which, content):
    bad = tmp_path / f"bad-{which}.yaml"
    bad.write_bytes(content)
    intr = bad if which == "intrinsics" else _good_intrinsics(tmp_path / "camera.yaml")
    floor = bad if which == "floor" else tmp_path / "floor.yaml"
    lab = _camera_lab(tmp_path, intr, floor)
    before, text = listing(tmp_path), lab.read_text()
    p = hil("calibrate", "robots", "--config", lab, "--quiet", cwd=tmp_path, timeout=120)
    one_line_error(p, f"camera.{which}", str(bad))
    assert listing(tmp_path) == before and lab.read_text() == text


# ---------------------------------------------------------- spec / protocol
@pytest.mark.parametrize("protocol", ["epuck1-text", "epuck1-binary"])
def test_a_spec_faster_than_its_protocol_is_refused(protocol):
    robot = {"name": "e7", "rigid_body": "b7", "port": "/dev/rfcomm0", "spec": "epuck2", "protocol": protocol}
    with pytest.raises(LabConfigError) as e:
        parse_lab_config({"robots": [robot]})
    msg = str(e.value)
    assert "e7" in msg and "spec" in msg and protocol in msg and "\n" not in msg
    for ok in ({"spec": "epuck2", "protocol": "epuck2"}, {"spec": "epuck1", "protocol": "epuck2-wifi"},
               {"spec": "epuck1", "protocol": protocol}):
        parse_lab_config({"robots": [{**robot, **ok}]})


def test_robots_of_one_lab_share_one_spec():
    robots = [{"name": "e1", "rigid_body": "b1", "port": "/dev/rfcomm0", "spec": "epuck2", "protocol": "epuck2"},
              {"name": "e2", "rigid_body": "b2", "port": "/dev/rfcomm1", "spec": "epuck1"}]
    with pytest.raises(LabConfigError, match="e2.*spec"):
        parse_lab_config({"robots": robots})


def test_serve_refuses_a_spec_protocol_mismatch_in_one_line(tmp_path):
    lab = tmp_path / "lab.yaml"
    lab.write_text(yaml.safe_dump({"robots": [{"name": "e7", "rigid_body": "b7", "port": "/dev/rfcomm0",
                                               "spec": "epuck2", "protocol": "epuck1-binary"}]}))
    p = hil("serve", "--config", lab, "--port", free_port(), "--data", tmp_path / "data", cwd=ROOT, timeout=60)
    one_line_error(p, "e7", "spec")
    assert not (tmp_path / "data").exists()
