"""Motive CSV reader and writer: real exports, synthetic header variants, round trips, errors."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, HealthCheck, strategies as st

import hil.sources.motive_rows  # noqa: F401  (numba loaded: the compiled scanner reads even short files)
from hil.model import BodyPose, Frame
from shared_data import MOTIVE_TESTDATA
from hil.sources.motive_csv import (
    FloorTransform, MotiveCsvError, MotiveCsvSource, MotiveCsvWriter, MotiveFrame,
    read_motive_metadata, write_motive_csv, yaw_from_euler, yaw_from_quaternion,
)

TESTDATA = MOTIVE_TESTDATA      # ../shared/testdata/motive (tests/shared_data.py)
MOVEMENT = TESTDATA / "motive_1_23_movement_data.csv"
DECAR = TESTDATA / "motive_1_23_decar.csv"
needs_real = pytest.mark.skipif(
    not TESTDATA.is_dir(),
    reason=f"real Motive exports not present ({TESTDATA}); they are read from shared/, never copied")


# ----------------------------------------------------------- real exports
@needs_real
def test_movement_data_export():
    md = read_motive_metadata(MOVEMENT)
    assert md.format_version == "1.23"
    assert md.take_name == "sept-18_mixed-group_16-30"
    assert md.capture_frame_rate == 100.0 and md.export_frame_rate == 100.0
    assert md.total_frames_in_take == 190951 and md.total_exported_frames == 190951
    assert md.rotation_type == "Quaternion" and md.length_units == "Meters"
    assert md.rigid_bodies == ("device02", "device03", "device05")
    assert md.markers == () and md.rigid_body_markers == ()
    assert md.capture_start_time == "2019-09-18 04.30.02.695 PM"
    assert not MOVEMENT.read_bytes().endswith(b"\n")  # the file has no final newline
    with MotiveCsvSource(MOVEMENT) as src:
        frames = list(src)
    assert len(frames) == 934  # header claims 190,951
    idx = [f.index for f in frames]
    ranges, start = [], idx[0]
    for a, b in zip(idx, idx[1:]):
        if b != a + 1:
            ranges.append((start, a))
            start = b
    ranges.append((start, idx[-1]))
    assert ranges == [(72210, 72838), (76400, 76552), (87499, 87551), (97401, 97449),
                      (105051, 105100)]
    assert frames[0].t == pytest.approx(722.1) and frames[-1].t == pytest.approx(1051.0)
    invalid = {n: sum(not f.bodies[n].valid for f in frames) for n in md.rigid_bodies}
    assert invalid == {"device02": 1, "device03": 2, "device05": 186}
    # at most one body blank on any frame
    assert max(sum(not p.valid for p in f.bodies.values()) for f in frames) == 1
    f0 = frames[0].bodies["device02"]
    # row 72210: device02 position X=0.142319, Z=2.000101 -> floor (X, -Z)
    assert (f0.x, f0.y) == (0.142319, -2.000101)
    assert f0.yaw == pytest.approx(float(yaw_from_quaternion(0.134648, -0.97705, -0.111668,
                                                             0.121543)))
    blank = next(f for f in frames if f.index == 72294).bodies["device02"]
    assert not blank.valid and math.isnan(blank.x)


@needs_real
def test_decar_export_with_markers():
    raw = DECAR.read_bytes()
    assert raw.count(b"\r\n") == raw.count(b"\n") == 719  # CRLF throughout
    md = read_motive_metadata(DECAR)
    assert md.format_version == "1.23" and md.capture_frame_rate == 120.0
    assert md.rigid_bodies == ("RigidBody",)
    assert md.rigid_body_markers == tuple(f"RigidBody:Marker{i}" for i in range(1, 7))
    assert md.markers == tuple(f"RigidBody:Marker{i}" for i in range(1, 7)) + \
        ("Unlabeled 2278", "Unlabeled 2279", "Unlabeled 2280")
    ids = {g.id for g in md.groups}
    assert "38A5CB7D59611EAF17AD399EC4068AA" in ids  # quoted GUID, quotes removed
    with MotiveCsvSource(DECAR, include_points=True) as src:
        frames = list(src)
    assert len(frames) == 712
    assert [f.index for f in frames] == list(range(712))
    assert all(isinstance(f, MotiveFrame) for f in frames)
    blank = [f.index for f in frames if not f.bodies["RigidBody"].valid]
    assert blank == [4]
    f4 = frames[4]
    assert all(v is None for v in f4.rigid_body_markers.values())  # whole rigid body blank
    assert all(v is not None for v in f4.markers.values())         # markers still there
    assert frames[-1].t == pytest.approx(5.925)
    m = frames[0].markers["Unlabeled 2278"]
    assert m == (0.129074, -2.007269, 0.015307)  # (X, -Z, height Y)
    # without include_points frames are plain Frames
    with MotiveCsvSource(DECAR) as src:
        assert type(next(iter(src))) is Frame


# ------------------------------------------------------ synthetic exports
def quat_y(yaw):
    return (0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2))


def make_csv(path: Path, *, version="1.23", rows=None, bodies=("a", "b"), labelled=None,
             time_label="Time (Seconds)", parent=False, timecode=False, rotation="Quaternion",
             units="Meters", eol="\n", bom=False, final_newline=True, markers=(),
             row1_pad=0, start_frame=0):
    """Write a small Motive-like CSV.  rows: list of (frame, t, {body: (X,Y,Z,yaw)|None})."""
    if labelled is None:
        labelled = version >= "1.23"
    scale = 1000.0 if units == "Millimeters" else 1.0
    if rows is None:
        rows = [(start_frame + i, i / 100, {b: (0.1 * i + k, 0.05, -0.2 * i, 0.1 * i + k)
                                            for k, b in enumerate(bodies)}) for i in range(5)]
    lead = (["TimeCode"] if timecode else []) + ["Frame", time_label]
    nl = len(lead)
    keys = ["Format Version", version, "Take Name", "synthetic", "Take Notes", "",
            "Capture Frame Rate", "100.000000", "Export Frame Rate", "100.000000",
            "Capture Start Time", "2024-01-02 03.04.05.678 PM", "Total Frames in Take",
            str(len(rows)), "Total Exported Frames", str(len(rows)), "Rotation Type", rotation,
            "Length Units", units, "Coordinate Space", "Global"]
    if version >= "1.24":
        keys += ["Capture Start Frame", "0"]
    r1 = ",".join(keys) + "," * row1_pad
    quat = rotation == "Quaternion"
    rot_axes = ["X", "Y", "Z", "W"] if quat else ["X", "Y", "Z"]
    per = len(rot_axes) + 4
    types, names, ids, parents, kinds, axes = [], [], [], [], [], []
    for k, b in enumerate(bodies):
        types += ["Rigid Body"] * per
        names += [b] * per
        ids += [f'"{k + 1:032X}"'] * per
        parents += [""] * per
        kinds += ["Rotation"] * len(rot_axes) + ["Position"] * 3 + ["Mean Marker Error"]
        axes += rot_axes + ["X", "Y", "Z", ""]
    for m in markers:
        types += ["Marker"] * 3
        names += [m] * 3
        ids += ["CCF60"] * 3
        parents += [""] * 3
        kinds += ["Position"] * 3
        axes += ["X", "Y", "Z"]

    def hdr(label, cells):
        first = [""] * nl
        if labelled and label:
            first[-1] = label
        return ",".join(first + cells)

    lines = [r1, "", hdr("Type", types), hdr("Name", names), hdr("ID", ids)]
    if parent:
        lines.append(hdr("Parent", parents))
    lines += [hdr("", kinds), ",".join(lead + axes)]
    for fno, t, poses in rows:
        cells = ([f"00:00:{int(t):02d}:{fno % 100:02d}.0"] if timecode else []) + \
            [str(fno), f"{t:.6f}"]
        for b in bodies:
            p = poses.get(b)
            if p is None:
                cells += [""] * per
                continue
            X, Y, Z, yaw = p
            if quat:
                rot = quat_y(yaw)
            else:
                rot = (0.0, math.degrees(yaw), 0.0)
            cells += [f"{v:.6f}" for v in rot] + [f"{v * scale:.6f}" for v in (X, Y, Z)] + \
                ["0.000100"]
        for _ in markers:
            cells += ["0.500000", f"{0.02 * scale:.6f}", "-0.250000"] if scale == 1 else \
                ["500.000000", "20.000000", "-250.000000"]
        lines.append(",".join(cells))
    text = eol.join(lines) + (eol if final_newline else "")
    data = text.encode("utf-8")
    if bom:
        data = b"\xef\xbb\xbf" + data
    path.write_bytes(data)
    return rows


VARIANTS = {
    "1.21": dict(version="1.21", labelled=False, time_label="Time"),
    "1.22": dict(version="1.22", labelled=False, time_label="Time (Seconds)"),
    "1.23": dict(version="1.23"),
    "1.24": dict(version="1.24", parent=True, row1_pad=6),
    "1.25": dict(version="1.25", parent=True, timecode=True),
    "1.21-parent": dict(version="1.21", labelled=False, time_label="Time", parent=True),
}


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_header_variants(tmp_path, variant):
    p = tmp_path / f"{variant}.csv"
    rows = make_csv(p, **VARIANTS[variant], start_frame=40)
    md = read_motive_metadata(p)
    assert md.format_version == VARIANTS[variant]["version"]
    assert md.rigid_bodies == ("a", "b")
    assert md.has_timecode == VARIANTS[variant].get("timecode", False)
    with MotiveCsvSource(p) as src:
        frames = list(src)
    assert [f.index for f in frames] == [r[0] for r in rows]
    for f, (_, t, poses) in zip(frames, rows):
        assert f.t == pytest.approx(t, abs=1e-9)
        for name, (X, Y, Z, yaw) in poses.items():
            bp = f.bodies[name]
            assert bp.valid
            assert bp.x == pytest.approx(X, abs=1e-6) and bp.y == pytest.approx(-Z, abs=1e-6)
            assert math.remainder(bp.yaw - yaw, 2 * math.pi) == pytest.approx(0, abs=3e-6)


def test_timecode_after_time_column(tmp_path):
    p = tmp_path / "tc.csv"
    make_csv(p, version="1.25", timecode=True)
    text = p.read_text()
    # move the TimeCode column from first to third place in every row after row 2
    lines = text.split("\n")
    out = lines[:2]
    for ln in lines[2:]:
        if ln:
            c = ln.split(",")
            c = c[1:3] + c[:1] + c[3:]
            ln = ",".join(c)
        out.append(ln)
    p.write_text("\n".join(out))
    with MotiveCsvSource(p) as src:
        frames = list(src)
    assert len(frames) == 5 and frames[2].index == 2


def test_euler_and_millimetres(tmp_path):
    p = tmp_path / "euler_mm.csv"
    rows = make_csv(p, rotation="XYZ", units="Millimeters", markers=("m1",))
    md = read_motive_metadata(p)
    assert md.rotation_type == "XYZ" and md.length_units == "Millimeters"
    with MotiveCsvSource(p, include_points=True) as src:
        frames = list(src)
    for f, (_, _, poses) in zip(frames, rows):
        for name, (X, Y, Z, yaw) in poses.items():
            assert f.bodies[name].x == pytest.approx(X, abs=1e-9)
            assert f.bodies[name].y == pytest.approx(-Z, abs=1e-9)
            assert math.remainder(f.bodies[name].yaw - yaw, 2 * math.pi) == \
                pytest.approx(0, abs=1e-7)
        assert f.markers["m1"] == pytest.approx((0.5, 0.25, 0.02))


@given(st.floats(-179, 179), st.floats(-60, 60), st.floats(-60, 60),
       st.sampled_from(["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]))
def test_euler_matches_quaternion(a, b, c, order):
    """The Euler path and the quaternion path agree for the same rotation."""
    ang = {"X": math.radians(a), "Y": math.radians(b), "Z": math.radians(c)}

    def q_axis(axis, t):
        s = math.sin(t / 2)
        return (math.cos(t / 2), s if axis == "X" else 0, s if axis == "Y" else 0,
                s if axis == "Z" else 0)

    def qmul(p, q):
        w1, x1, y1, z1 = p
        w2, x2, y2, z2 = q
        return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)

    q = qmul(qmul(q_axis(order[0], ang[order[0]]), q_axis(order[1], ang[order[1]])),
             q_axis(order[2], ang[order[2]]))
    w, x, y, z = q
    for up in ("Y", "Z"):
        y_e = float(yaw_from_euler(a, b, c, order, up))
        y_q = float(yaw_from_quaternion(x, y, z, w, up))
        # yaw is undefined when the heading axis points straight up
        r00 = w * w + x * x - y * y - z * z
        other = 2 * (x * z - w * y) if up == "Y" else 2 * (x * y + w * z)
        if math.hypot(r00, other) > 1e-6:
            assert math.remainder(y_e - y_q, 2 * math.pi) == pytest.approx(0, abs=1e-6)


def test_bom_crlf_no_final_newline_and_w_minus_one(tmp_path):
    p = tmp_path / "odd.csv"
    rows = [(10, 0.1, {"a": (1.0, 0.0, -2.0, 0.0), "b": None}),
            (12, 0.12, {"a": (1.5, 0.0, -2.5, 0.0), "b": (0.0, 0.0, 0.0, 0.0)})]
    make_csv(p, rows=rows, eol="\r\n", bom=True, final_newline=False, row1_pad=9)
    # write the identity of body a in row 1 as W = -1
    data = p.read_bytes().replace(b"0.000000,0.000000,0.000000,1.000000,1.000000",
                                  b"0.000000,0.000000,0.000000,-1.000000,1.000000", 1)
    p.write_bytes(data)
    with MotiveCsvSource(p) as src:
        frames = list(src)
    assert [f.index for f in frames] == [10, 12]
    assert frames[0].bodies["a"] == BodyPose(1.0, 2.0, 0.0, True)
    assert not frames[0].bodies["b"].valid
    assert frames[1].bodies["b"].valid


def test_floor_transform_offset_rotation_scale(tmp_path):
    p = tmp_path / "t.csv"
    make_csv(p, rows=[(0, 0.0, {"a": (1.0, 0.0, 0.0, 0.0), "b": (0.0, 0.0, -1.0, 0.0)})])
    tf = FloorTransform(offset_x_m=0.5, offset_y_m=-0.5, rotation_rad=math.pi / 2, scale=2.0)
    with MotiveCsvSource(p, tf) as src:
        f = next(iter(src))
    # a: floor (1, 0) -> rotated (0, 1) -> scaled (0, 2) -> offset (0.5, 1.5)
    assert (f.bodies["a"].x, f.bodies["a"].y) == pytest.approx((0.5, 1.5))
    assert f.bodies["a"].yaw == pytest.approx(math.pi / 2)
    # b: floor (0, 1) -> (-1, 0) -> (-2, 0) -> (-1.5, -0.5)
    assert (f.bodies["b"].x, f.bodies["b"].y) == pytest.approx((-1.5, -0.5))
    with MotiveCsvSource(p, FloorTransform(up_axis="Z")) as src:
        f = next(iter(src))
    assert (f.bodies["b"].x, f.bodies["b"].y) == pytest.approx((0.0, 0.0))


def test_yaw_is_ccw_seen_from_above():
    # a body turned +90 deg about Motive's up axis (+Y) heads along floor +y
    x, y, z, w = 0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)
    assert float(yaw_from_quaternion(x, y, z, w)) == pytest.approx(math.pi / 2)
    # its local +X axis then points along Motive -Z, which is floor +y
    # (R = rot_y(90deg): R @ [1,0,0] = [0,0,-1])


def test_chunk_boundaries_and_slow_fast_agree(tmp_path):
    p = tmp_path / "c.csv"
    rng = np.random.default_rng(3)
    rows = []
    for i in range(257):
        poses = {b: (tuple(rng.normal(size=3)) + (float(rng.uniform(-3, 3)),))
                 if rng.random() > 0.2 else None for b in ("a", "b")}
        rows.append((i * 2, i / 50, poses))
    make_csv(p, rows=rows)
    outs = []
    for chunk in (1, 7, 4096):
        with MotiveCsvSource(p, chunk_lines=chunk) as src:
            outs.append(list(src))
    with MotiveCsvSource(p) as src:
        src._numeric_only = False  # force the exact line-by-line path
        outs.append(list(src))
    ref = outs[0]
    assert len(ref) == 257
    for other in outs[1:]:
        for f, g in zip(ref, other):
            assert f.index == g.index and f.t == g.t
            for n in ("a", "b"):
                a, b = f.bodies[n], g.bodies[n]
                assert a.valid == b.valid
                if a.valid:
                    assert (a.x, a.y, a.yaw) == (b.x, b.y, b.yaw)


def test_blocks_interface(tmp_path):
    p = tmp_path / "b.csv"
    make_csv(p)
    with MotiveCsvSource(p, chunk_lines=2) as src:
        blocks = list(src.iter_blocks())
    assert [len(b) for b in blocks] == [2, 2, 1]
    assert blocks[0].names == ("a", "b") and blocks[0].x.shape == (2, 2)


def test_paced_replay_uses_the_given_clock(tmp_path):
    p = tmp_path / "pace.csv"
    make_csv(p)  # t = 0, 0.01, ..., 0.04

    class FakeClock:
        def __init__(self):
            self.t, self.sleeps = 100.0, []

        def now(self):
            return self.t

        def sleep(self, s):
            self.sleeps.append(s)
            self.t += s

    clock = FakeClock()
    seen = []
    with MotiveCsvSource(p, clock=clock, speed=2.0) as src:
        for f in src:
            seen.append(clock.now())
    assert seen == pytest.approx([100.0, 100.005, 100.01, 100.015, 100.02])
    assert len(clock.sleeps) == 4


def test_iterating_twice_or_closed(tmp_path):
    p = tmp_path / "x.csv"
    make_csv(p)
    src = MotiveCsvSource(p)
    list(src)
    with pytest.raises(RuntimeError):
        list(src)
    src.close()
    with pytest.raises(ValueError):
        iter(src)


# ------------------------------------------------------------ clear errors
def _data_line_numbers(path: Path):
    return 8  # synthetic 1.23 files: 7 header lines, first data row is line 8


def test_error_truncated_row(tmp_path):
    p = tmp_path / "trunc.csv"
    make_csv(p)
    lines = p.read_text().split("\n")
    lines[9] = ",".join(lines[9].split(",")[:12])  # line 10 cut after 12 cells
    p.write_text("\n".join(lines))
    with pytest.raises(MotiveCsvError) as ei:
        with MotiveCsvSource(p) as src:
            list(src)
    e = ei.value
    assert (e.line, e.column) == (10, 13)
    assert str(p) in str(e) and "line 10" in str(e) and "column 13" in str(e)
    assert "truncated" in str(e)


def test_error_non_numeric_cell(tmp_path):
    p = tmp_path / "nan.csv"
    make_csv(p)
    lines = p.read_text().split("\n")
    cells = lines[8].split(",")
    cells[7] = "oops"  # column 8 of line 9
    lines[8] = ",".join(cells)
    p.write_text("\n".join(lines))
    with pytest.raises(MotiveCsvError, match=r"nan\.csv, line 9, column 8: cannot read 'oops'"):
        with MotiveCsvSource(p) as src:
            list(src)


@pytest.mark.parametrize("drop,expect", [("Name", "'Name'"), ("ID", "'ID'"), ("Type", "'Type'")])
def test_error_missing_header_row(tmp_path, drop, expect):
    p = tmp_path / "hdr.csv"
    make_csv(p)
    lines = [ln for ln in p.read_text().split("\n") if not ln.startswith(f",{drop},")]
    p.write_text("\n".join(lines))
    with pytest.raises(MotiveCsvError) as ei:
        MotiveCsvSource(p)
    assert "missing header row" in str(ei.value) and expect in str(ei.value)
    assert str(p) in str(ei.value) and ei.value.line == 6


def test_error_missing_header_row_unlabelled(tmp_path):
    p = tmp_path / "hdr121.csv"
    make_csv(p, **VARIANTS["1.21"])
    lines = p.read_text().split("\n")
    del lines[3]  # the Name row
    p.write_text("\n".join(lines))
    with pytest.raises(MotiveCsvError, match=r"hdr121\.csv, line 5, column 1: missing header row"):
        MotiveCsvSource(p)


def test_error_not_motive_and_no_axis_row(tmp_path):
    p = tmp_path / "junk.csv"
    p.write_text("hello,world\n1,2\n")
    with pytest.raises(MotiveCsvError, match=r"junk\.csv, line 1, column 1"):
        MotiveCsvSource(p)
    p.write_text("Format Version,1.23\n\n,Type,Rigid Body\n")
    with pytest.raises(MotiveCsvError, match="no axis row"):
        MotiveCsvSource(p)


def test_error_blank_frame_number(tmp_path):
    p = tmp_path / "bf.csv"
    make_csv(p)
    lines = p.read_text().split("\n")
    c = lines[10].split(",")
    c[1] = ""
    lines[10] = ",".join(c)
    p.write_text("\n".join(lines))
    with pytest.raises(MotiveCsvError, match=r"line 11, column 2: blank frame number or time"):
        with MotiveCsvSource(p) as src:
            list(src)


# ------------------------------------------------------------ the writer
def _frames(rng, n, names, p_invalid=0.1):
    out = []
    for i in range(n):
        bodies = {}
        for nm in names:
            if rng.random() < p_invalid:
                bodies[nm] = BodyPose(math.nan, math.nan, math.nan, False)
            else:
                bodies[nm] = BodyPose(float(rng.uniform(-2, 2)), float(rng.uniform(-2, 2)),
                                      float(rng.uniform(-math.pi, math.pi)))
        out.append(Frame(round(i / 120, 9), bodies, i * 3))
    return out


def test_writer_looks_like_motive(tmp_path):
    p = tmp_path / "w.csv"
    frames = _frames(np.random.default_rng(1), 4, ["robot1", "object"])
    assert write_motive_csv(p, frames, ["robot1", "object"], take_name="Take 1",
                            frame_rate_hz=120) == 4
    raw = p.read_bytes()
    assert raw.count(b"\r\n") == raw.count(b"\n") == 11
    lines = raw.decode().split("\r\n")
    assert lines[0].startswith("Format Version,1.23,Take Name,Take 1,Take Notes,,"
                               "Capture Frame Rate,120.000000,Export Frame Rate,120.000000,")
    assert ",Total Frames in Take,4,Total Exported Frames,4,Rotation Type,Quaternion," \
           "Length Units,Meters,Coordinate Space,Global" in lines[0]
    assert lines[1] == ""
    assert lines[2] == ",Type," + ",".join(["Rigid Body"] * 16)
    assert lines[3].startswith(",Name,robot1,robot1")
    assert lines[4].startswith(',ID,"1","1"')
    assert lines[5].startswith(",,Rotation,Rotation,Rotation,Rotation,Position,Position,"
                               "Position,Mean Marker Error,")
    assert lines[6] == "Frame,Time (Seconds)," + ",".join(["X,Y,Z,W,X,Y,Z,"] * 2)[:-1] + ","
    assert lines[7].startswith("0,0.000000,")


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 30), nb=st.integers(1, 4),
       eol=st.sampled_from(["\r\n", "\n"]))
def test_write_then_read_round_trip(tmp_path, seed, n, nb, eol):
    rng = np.random.default_rng(seed)
    names = [f"body{k}" for k in range(nb)]
    frames = _frames(rng, n, names, p_invalid=0.2)
    p = tmp_path / f"rt_{seed}_{n}_{nb}.csv"
    write_motive_csv(p, frames, names, line_ending=eol)
    with MotiveCsvSource(p) as src:
        back = list(src)
    assert len(back) == n
    for f, g in zip(frames, back):
        assert g.index == f.index
        assert g.t == float(f"{f.t:.6f}")
        for nm in names:
            a, b = f.bodies[nm], g.bodies[nm]
            assert a.valid == b.valid
            if a.valid:
                # positions exact to the written 6 decimals
                assert b.x == float(f"{a.x:.6f}")
                assert b.y == -float(f"{-a.y:.6f}")
                assert abs(math.remainder(b.yaw - a.yaw, 2 * math.pi)) <= 2e-6
    # writing what we read gives the same time and position cells again
    p2 = tmp_path / f"rt2_{seed}_{n}_{nb}.csv"
    write_motive_csv(p2, back, names, line_ending=eol)

    def pos_cells(path):
        rows = path.read_text().splitlines()[7:]
        return [[c for k, c in enumerate(r.split(",")) if k < 2 or (k - 2) % 8 in (4, 5, 6)]
                for r in rows]
    assert pos_cells(p) == pos_cells(p2)


@given(x=st.floats(-10, 10), y=st.floats(-10, 10), yaw=st.floats(-math.pi, math.pi),
       ox=st.floats(-3, 3), oy=st.floats(-3, 3), rot=st.floats(-math.pi, math.pi),
       scale=st.floats(0.5, 2.0), up=st.sampled_from(["Y", "Z"]))
def test_floor_transform_inverse(x, y, yaw, ox, oy, rot, scale, up):
    tf = FloorTransform(up, ox, oy, rot, scale)
    X, Y, Z, yaw_up = tf.from_floor(x, y, yaw, 0.3)
    qx, qy, qz, qw = tf.quaternion_for_yaw(yaw_up)
    x2, y2, yaw2, h = tf.to_floor(X, Y, Z, float(yaw_from_quaternion(qx, qy, qz, qw, up)))
    assert (x2, y2, h) == pytest.approx((x, y, 0.3), abs=1e-9)
    assert math.remainder(yaw2 - yaw, 2 * math.pi) == pytest.approx(0, abs=1e-9)


def test_incremental_writer_survives_a_crash(tmp_path):
    p = tmp_path / "inc.csv"
    frames = _frames(np.random.default_rng(2), 6, ["r"], p_invalid=0)
    w = MotiveCsvWriter(p, ["r"], frame_rate_hz=10, fsync=True)
    for f in frames[:5]:
        w.write_frame(f)
    # no close(): a crash now.  Every row written so far is readable.
    with MotiveCsvSource(p) as src:
        back = list(src)
    assert [f.index for f in back] == [f.index for f in frames[:5]]
    w.write_frame(frames[5])
    w.close()
    md = read_motive_metadata(p)
    assert md.total_frames_in_take == 6 and md.total_exported_frames == 6
    with MotiveCsvSource(p) as src:
        assert len(list(src)) == 6
    with pytest.raises(ValueError):
        w.write_frame(frames[0])


def test_writer_with_transform_round_trip(tmp_path):
    tf = FloorTransform(offset_x_m=1.0, offset_y_m=-2.0, rotation_rad=0.3, scale=1.0)
    frames = _frames(np.random.default_rng(5), 10, ["r", "object"], p_invalid=0)
    p = tmp_path / "tf.csv"
    write_motive_csv(p, frames, transform=tf)
    with MotiveCsvSource(p, tf) as src:
        back = list(src)
    for f, g in zip(frames, back):
        for nm in ("r", "object"):
            assert g.bodies[nm].x == pytest.approx(f.bodies[nm].x, abs=1e-6)
            assert g.bodies[nm].y == pytest.approx(f.bodies[nm].y, abs=1e-6)


# ------------------------------------------- fast (compiled scanner) path vs exact path
def _same_float(a, b):
    return a == b or (math.isnan(a) and math.isnan(b))


def _assert_same_frames(fast, exact):
    assert len(fast) == len(exact)
    for f, g in zip(fast, exact):
        assert type(f) is type(g) and f.index == g.index and f.t == g.t
        assert list(f.bodies) == list(g.bodies)
        for n in f.bodies:
            a, b = f.bodies[n], g.bodies[n]
            assert a.valid == b.valid and type(a.valid) is bool
            assert all(_same_float(u, v) for u, v in ((a.x, b.x), (a.y, b.y), (a.yaw, b.yaw)))
        if isinstance(f, MotiveFrame):
            assert f.markers.keys() == g.markers.keys()
            assert f.rigid_body_markers == g.rigid_body_markers and f.markers == g.markers


def _read(p, exact=False, blocks=False, **kw):
    with MotiveCsvSource(p, **kw) as src:
        if exact:
            src._numeric_only = False  # force the exact line-by-line path
        return list(src.iter_blocks()) if blocks else list(src)


def _assert_same_blocks(fast, exact):
    assert [len(b) for b in fast] == [len(b) for b in exact]
    for a, b in zip(fast, exact):
        for name in ("frame", "t", "x", "y", "yaw", "valid"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.markers.keys() == b.markers.keys()
        for n in a.markers:
            np.testing.assert_array_equal(a.markers[n], b.markers[n])


@needs_real
@pytest.mark.parametrize("path", [MOVEMENT, DECAR], ids=["movement", "decar"])
@pytest.mark.parametrize("points", [False, True])
@pytest.mark.parametrize("chunk", [4096, 100])
def test_fast_path_matches_exact_on_real_exports(path, points, chunk, monkeypatch):
    kw = dict(include_points=points, chunk_lines=chunk)
    exact_frames = _read(path, exact=True, **kw)
    exact_blocks = _read(path, exact=True, blocks=True, **kw)
    # the fast path really parses these files: the exact parser is never called
    calls = []
    orig = MotiveCsvSource._parse_slow
    monkeypatch.setattr(MotiveCsvSource, "_parse_slow",
                        lambda self, *a: calls.append(a[1]) or orig(self, *a))
    _assert_same_frames(_read(path, **kw), exact_frames)
    _assert_same_blocks(_read(path, blocks=True, **kw), exact_blocks)
    assert calls == []


def _messy_rows(rng, n):
    rows = []
    for i in range(n):
        poses = {b: (tuple(rng.normal(size=3)) + (float(rng.uniform(-3, 3)),))
                 if rng.random() > 0.15 else None for b in ("a", "b")}
        rows.append((3 * i + (i > n // 2) * 1000, i / 120, poses))  # a gap in frame numbers
    return rows


@pytest.mark.parametrize("eol,bom,final", [("\n", False, True), ("\r\n", True, False),
                                           ("\r", False, True)])
@pytest.mark.parametrize("chunk", [1, 7, 64, 4096])
def test_fast_path_matches_exact_synthetic(tmp_path, eol, bom, final, chunk):
    p = tmp_path / "s.csv"
    rows = make_csv(p, rows=_messy_rows(np.random.default_rng(len(eol) + chunk), 300),
                    eol=eol, bom=bom, final_newline=final, markers=("m1",))
    for points in (False, True):
        kw = dict(include_points=points, chunk_lines=chunk)
        fast = _read(p, **kw)
        _assert_same_frames(fast, _read(p, exact=True, **kw))
        _assert_same_blocks(_read(p, blocks=True, **kw), _read(p, exact=True, blocks=True, **kw))
    assert [f.index for f in fast] == [r[0] for r in rows]
    assert sum(not f.bodies["a"].valid for f in fast) == sum(r[2]["a"] is None for r in rows) > 0


def _edit_data_lines(p, edits, eol="\n"):
    """edits: {data line index (0-based): new text or callable(old) -> text}."""
    lines = p.read_text().split(eol)
    for i, e in edits.items():
        lines[7 + i] = e(lines[7 + i]) if callable(e) else e
    p.write_text(eol.join(lines))


@pytest.mark.parametrize("chunk", [1, 5, 16, 4096])
def test_fast_path_falls_back_where_only_the_exact_parser_can_read(tmp_path, chunk):
    """Blank lines, comma-only lines, quoted cells, longer/shorter rows, spaces, 'nan':
    the exact parser reads them; the fast path hands those chunks to it."""
    p = tmp_path / "m.csv"
    make_csv(p, rows=_messy_rows(np.random.default_rng(9), 200))

    def quote(s):
        c = s.split(",")
        c[4] = f'"{c[4]}"'
        return ",".join(c)

    def spaces(s):
        c = s.split(",")
        c[3], c[5] = f" {c[3]} ", "  "
        return ",".join(c)

    _edit_data_lines(p, {
        0: lambda s: s + ",,,",                      # first row longer than the rest
        10: "", 11: ",,,,,,,,", 40: quote, 41: spaces,
        60: lambda s: s + ",extra",
        80: lambda s: ",".join(s.split(",")[:17]),   # shorter, but has every used column
        81: lambda s: s.replace("0.000100", "nan"),
        120: "   ", 199: lambda s: s + "\n\n\n",        # blank lines at the end
    })
    _assert_same_frames(_read(p, chunk_lines=chunk), _read(p, exact=True, chunk_lines=chunk))
    _assert_same_blocks(_read(p, blocks=True, chunk_lines=chunk),
                        _read(p, exact=True, blocks=True, chunk_lines=chunk))
    assert len(_read(p, chunk_lines=chunk)) == 197


def _big_csv(p, n=3000):
    return make_csv(p, rows=[(i, i / 100, {"a": (0.001 * i, 0.0, -0.002 * i, 0.01 * i),
                                           "b": None if i % 97 == 0 else (1.0, 0.0, 1.0, 0.0)})
                             for i in range(n)])


@pytest.mark.parametrize("kind,col,msg", [
    ("oops", 8, "cannot read 'oops' as a number"),
    ("truncate", 13, "truncated row: 12 columns"),
    ("blank_time", 2, "blank frame number or time"),
    ("quoted_junk", 5, "cannot read 'x,y' as a number"),
])
def test_error_in_a_fast_path_block_names_line_and_column(tmp_path, kind, col, msg):
    p = tmp_path / "err.csv"
    _big_csv(p)
    bad = 2345  # data line index; file line = 8 + bad

    def edit(s):
        c = s.split(",")
        if kind == "oops":
            c[7] = "oops"
        elif kind == "truncate":
            c = c[:12]
        elif kind == "blank_time":
            c[1] = ""
        else:
            c[4] = '"x,y"'
        return ",".join(c)

    _edit_data_lines(p, {bad: edit})
    for chunk in (4096, 1000, 64):
        seen = {}
        for exact in (False, True):
            got = []
            with pytest.raises(MotiveCsvError) as ei:
                with MotiveCsvSource(p, chunk_lines=chunk) as src:
                    if exact:
                        src._numeric_only = False
                    for blk in src.iter_blocks():
                        got.append(len(blk))
            e = ei.value
            assert (e.line, e.column) == (8 + bad, col), (chunk, exact, str(e))
            assert str(p) in str(e) and msg in str(e)
            seen[exact] = got
        # the same blocks arrive before the error on both paths
        assert seen[False] == seen[True] == [chunk] * (bad // chunk)


def test_fast_path_worker_stops_when_abandoned(tmp_path):
    import threading
    p = tmp_path / "big.csv"
    _big_csv(p)
    with MotiveCsvSource(p, chunk_lines=100) as src:
        it = src.iter_blocks()
        assert len(next(it)) == 100
        it.close()
    assert not [t for t in threading.enumerate() if t.name == "motive-csv-arrow"]
    with MotiveCsvSource(p, chunk_lines=100) as src:
        next(iter(src))
    assert not [t for t in threading.enumerate() if t.name == "motive-csv-arrow" and t.is_alive()]


def test_fast_frame_objects_equal_plain_ones(tmp_path):
    p = tmp_path / "o.csv"
    make_csv(p)
    with MotiveCsvSource(p) as src:
        f = next(iter(src))
    assert type(f) is Frame and type(f.bodies["a"]) is BodyPose
    ref = Frame(f.t, {n: BodyPose(b.x, b.y, b.yaw, b.valid) for n, b in f.bodies.items()},
                f.index)
    assert f == ref and hash(f.bodies["a"]) == hash(ref.bodies["a"])
    with pytest.raises(AttributeError):
        f.bodies["a"].x = 1.0  # still frozen


def _wide_export(p, n_rows, unlabelled, eol, seed=0):
    """A marker-heavy layout (rigid bodies, their markers with Marker Quality,
    labelled and unlabelled markers that come and go)."""
    rng = np.random.default_rng(seed)
    cols = []
    for b in range(3):
        cols += [("Rigid Body", f"R{b}", "Rotation", a) for a in "XYZW"]
        cols += [("Rigid Body", f"R{b}", "Position", a) for a in "XYZ"] + [("Rigid Body", f"R{b}", "Mean Marker Error", "")]
        for m in range(3):
            cols += [("Rigid Body Marker", f"R{b}:M{m}", "Position", a) for a in "XYZ"]
            cols += [("Rigid Body Marker", f"R{b}:M{m}", "Marker Quality", "")]
    for u in range(unlabelled):
        cols += [("Marker", f"Unlabeled {1000 + u}", "Position", a) for a in "XYZ"]
    hdr = ["Format Version,1.23,Take Name,wide,Rotation Type,Quaternion,Length Units,Millimeters", "",
           ",Type," + ",".join(c[0] for c in cols), ",Name," + ",".join(c[1] for c in cols),
           ",ID," + ",".join("1" for _ in cols), ",," + ",".join(c[2] for c in cols),
           "Frame,Time (Seconds)," + ",".join(c[3] for c in cols)]
    rows = []
    for i in range(n_rows):
        v = [f"{x:.6f}" for x in rng.uniform(-900, 900, len(cols))]
        for j in range(0, 20 * 3, 20):               # a rigid body (8 of its 20 columns) lost now and then
            if rng.random() < 0.05:
                v[j:j + 8] = [""] * 8
        base = 60
        for u in range(unlabelled):                  # unlabelled markers come and go
            if rng.random() < 0.5:
                v[base + 3 * u:base + 3 * u + 3] = ["", "", ""]
        rows.append(f"{i},{i / 120:.6f}," + ",".join(v))
    p.write_bytes((eol.join(hdr + rows) + eol).encode())
    return len(cols) + 2


@pytest.mark.parametrize("eol", ["\r\n", "\n", "\r"])
@pytest.mark.parametrize("unlabelled", [40, 2500])   # 2500 markers: header rows of over 64 KiB
def test_fast_path_matches_exact_on_wide_marker_exports(tmp_path, eol, unlabelled, monkeypatch):
    p = tmp_path / "wide.csv"
    ncols = _wide_export(p, 150, unlabelled, eol)
    assert ncols >= 150
    md = read_motive_metadata(p)
    assert md.rigid_bodies == ("R0", "R1", "R2") and len(md.markers) == unlabelled
    for points in (False, True):
        kw = dict(include_points=points, chunk_lines=64)
        exact_f, exact_b = _read(p, exact=True, **kw), _read(p, exact=True, blocks=True, **kw)
        calls = []
        orig = MotiveCsvSource._parse_slow
        monkeypatch.setattr(MotiveCsvSource, "_parse_slow", lambda self, *a: calls.append(a[1]) or orig(self, *a))
        _assert_same_frames(_read(p, **kw), exact_f)
        _assert_same_blocks(_read(p, blocks=True, **kw), exact_b)
        monkeypatch.setattr(MotiveCsvSource, "_parse_slow", orig)
        assert calls == [] and len(exact_f) == 150


def test_bone_assets_read_like_rigid_bodies_when_asked(tmp_path):
    p = tmp_path / "skel.csv"
    w = MotiveCsvWriter(p, ["S:Hip", "S:Head"], frame_rate_hz=10)
    for k in range(5):
        w.write_frame(Frame(k * 0.1, {"S:Hip": BodyPose(0.1 * k, 0.2, 0.3), "S:Head": BodyPose(-0.1, 0.0, 1.0)}, k))
    w.close()
    rb = list(MotiveCsvSource(p))
    lines = p.read_bytes().split(b"\r\n")
    lines[2] = lines[2].replace(b"Rigid Body", b"Bone")
    p.write_bytes(b"\r\n".join(lines))
    md = read_motive_metadata(p)
    assert md.rigid_bodies == () and md.bones == ("S:Hip", "S:Head")
    assert "2 bones (S:Hip, S:Head)" in md.describe()
    assert all(f.bodies == {} for f in MotiveCsvSource(p))          # default: rigid bodies only
    _assert_same_frames(list(MotiveCsvSource(p, include_bones=True)), rb)


def test_binary_file_is_a_clear_error(tmp_path):
    p = tmp_path / "b.csv"
    p.write_bytes(bytes(range(256)) * 64)
    with pytest.raises(MotiveCsvError, match="not UTF-8 text"):
        MotiveCsvSource(p)
    p.write_bytes(b"Format Version,1.23\n\n" + bytes(range(128, 256)) * 64)
    with pytest.raises(MotiveCsvError, match="not UTF-8 text"):
        MotiveCsvSource(p)


# ------------------------------------------- real files refused with misleading messages
def _lower_axis_letters(text: str, eol: str) -> str:
    lines = text.split(eol)
    i = next(k for k, ln in enumerate(lines) if ln.startswith("Frame,"))
    lines[i] = ",".join(c if k < 2 else c.lower() for k, c in enumerate(lines[i].split(",")))
    return eol.join(lines)


def test_axis_letters_in_lower_case_read_as_upper(tmp_path):
    p, q = tmp_path / "upper.csv", tmp_path / "lower.csv"
    make_csv(p, markers=("m1",), rows=_messy_rows(np.random.default_rng(3), 40))
    q.write_text(_lower_axis_letters(p.read_text(), "\n"))
    assert ",x,y,z,w," in q.read_text()
    for points in (False, True):
        _assert_same_frames(_read(q, include_points=points), _read(p, include_points=points))
    kinds = q.read_text().replace(",Rotation,", ",rotation,").replace(",Position,", ",POSITION,")
    q.write_text(kinds)
    _assert_same_frames(_read(q, include_points=True), _read(p, include_points=True))


@needs_real
def test_real_export_with_a_lower_case_w_parses_exactly(tmp_path):
    q = tmp_path / "decar_w.csv"
    q.write_bytes(DECAR.read_bytes().replace(b"Frame,Time (Seconds),X,Y,Z,W,", b"Frame,Time (Seconds),X,Y,Z,w,", 1))
    assert read_motive_metadata(q).rigid_bodies == ("RigidBody",)
    _assert_same_frames(_read(q, include_points=True), _read(DECAR, include_points=True))


@pytest.mark.parametrize("header", [
    ["", "Frame,Time (Seconds)"],                                    # nothing between row 1 and the axis row
    ["", ",Type", ",Name", ",ID", ",", "Frame,Time (Seconds)"],      # the rows, but no asset in them
    [",,,,", ",Type,,,", ",Name,,,", ",ID,,,", ",,,,", "Frame,Time (Seconds),,,"],   # padded with commas
])
def test_export_without_assets_says_so(tmp_path, header):
    p = tmp_path / "empty.csv"
    p.write_text("\r\n".join(["Format Version,1.23,Take Name,empty,Rotation Type,Quaternion"] + header
                             + ["0,0.000000", "1,0.008333"]) + "\r\n")
    with pytest.raises(MotiveCsvError, match="this file holds no rigid bodies or markers") as ei:
        MotiveCsvSource(p)
    assert str(p) in str(ei.value) and "missing header row" not in str(ei.value)
    with pytest.raises(MotiveCsvError, match="no rigid bodies or markers"):
        read_motive_metadata(p)


def test_without_numba_or_for_a_short_file_the_exact_parser_reads_it(tmp_path):
    """numba unimportable: the exact parser reads every chunk (the same frames);
    a short file in a process that has not loaded numba: no numba import for it."""
    import os
    import subprocess
    import sys
    p = tmp_path / "s.csv"
    make_csv(p, rows=_messy_rows(np.random.default_rng(5), 50), markers=("m1",))
    want = [(f.index, f.t, sorted((n, b.x, b.y, b.yaw, b.valid) for n, b in f.bodies.items()))
            for f in _read(p, include_points=True)]
    code = ("import sys{block}\n"
            "from hil.sources.motive_csv import MotiveCsvSource\n"
            "with MotiveCsvSource(sys.argv[1], include_points=True) as s:\n"
            "    got = [(f.index, f.t, sorted((n, b.x, b.y, b.yaw, b.valid) for n, b in f.bodies.items())) for f in s]\n"
            "print(repr(got))\nprint('numba' in sys.modules and sys.modules['numba'] is not None)\n")
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    for block in ("; sys.modules['numba'] = None", ""):
        out = subprocess.run([sys.executable, "-c", code.format(block=block), str(p)], capture_output=True,
                             text=True, env=env, timeout=120)
        assert out.returncode == 0, out.stderr
        lines = out.stdout.splitlines()
        assert eval(lines[0], {"nan": math.nan}) == want or \
            repr(eval(lines[0], {"nan": math.nan})) == repr(want)
        assert lines[1] == "False"
