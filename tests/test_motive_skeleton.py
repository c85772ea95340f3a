"""Motive 1.25 skeleton exports (767 columns, 51 bones, bone markers, markers) and the
compiled row scanner: round trips with our own writer (tests/motive_skeleton_export.py),
fast path against the exact parser, and the scanner's decimals against float()."""
from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from hil.sources.motive_csv import MotiveCsvSource, read_motive_metadata, yaw_from_quaternion
from hil.sources.motive_rows import scan_rows
from motive_skeleton_export import (
    bone_marker_tree, bone_tree, make_skeleton_export, motive_number, random_values,
    skeleton_layout, write_skeleton_export,
)


def _read(p, exact=False, **kw):
    with MotiveCsvSource(p, include_bones=True, **kw) as src:
        if exact:
            src._numeric_only = False
        return list(src.iter_blocks())


def _cat(blocks, attr):
    return np.concatenate([getattr(b, attr) for b in blocks])


def test_default_layout_is_the_real_exports_shape(tmp_path):
    cols = skeleton_layout()
    assert len(cols) + 2 == 767
    assert len(bone_tree()) == 51 and len(bone_marker_tree()) == 54
    p = tmp_path / "skel.csv"
    make_skeleton_export(p, 31)
    md = read_motive_metadata(p)
    assert md.format_version == "1.25" and md.n_columns == 767 and md.length_units == "Millimeters"
    assert md.bones == tuple(b for b, _ in bone_tree()) and md.rigid_bodies == ()
    assert md.bone_markers == tuple(m for m, _ in bone_marker_tree())
    assert len(md.markers) == 54 + 28 and "S:LFArm" in md.bones and "S:LFArm" in md.bone_markers \
        and "S:LFArm" in md.markers          # one name, three assets (as in the real export)
    assert "51 bones" in md.describe() and "54 bone markers" in md.describe()
    assert {g.parent for g in md.groups if g.type == "Bone"} >= {"Root", "S:S", "S:LHand"}
    blocks = _read(p, include_points=True)
    assert sum(map(len, blocks)) == 31 and blocks[0].names == md.bones


def _expected(values):
    """Floats as the file holds them (written by motive_number, read by float())."""
    text = np.vectorize(motive_number, otypes=[object])(values)
    return np.vectorize(lambda s: float(s) if s else math.nan, otypes=[float])(text)


@st.composite
def skeleton_takes(draw):
    n_bones = draw(st.integers(1, 51))
    n_bm = draw(st.integers(0, 54))
    layout = dict(n_bones=n_bones, n_bone_markers=n_bm, n_unlabelled=draw(st.integers(0, 30)),
                  labelled=draw(st.booleans()))
    n = draw(st.integers(1, 40))
    seed = draw(st.integers(0, 2 ** 31))
    p_lost_bone = draw(st.sampled_from([0.0, 0.2]))
    eol = draw(st.sampled_from(["\r\n", "\n", "\r"]))
    chunk = draw(st.sampled_from([1, 7, 4096]))
    return layout, n, seed, p_lost_bone, eol, chunk


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(skeleton_takes())
def test_wide_skeleton_round_trip(tmp_path, take):
    layout, n, seed, p_lost_bone, eol, chunk = take
    cols = skeleton_layout(**layout)
    vals = random_values(cols, n, seed, p_lost_marker=0.1, p_lost_bone=p_lost_bone)
    rng = np.random.default_rng(seed)
    bone_cols = np.array([c.type == "Bone" for c in cols])
    vals[(rng.random(vals.shape) < 0.02) & bone_cols] = np.nan     # single blank bone cells too
    vals[:, :3] = np.round(vals[:, :3], int(rng.integers(0, 7)))   # fewer decimals, "0", "-0"
    p = tmp_path / "take.csv"
    write_skeleton_export(p, vals, cols, eol=eol, first_frame=7)
    want = _expected(vals) * 0.001        # millimetres -> metres
    blocks = _read(p, include_points=True, chunk_lines=chunk)
    assert [len(b) for b in blocks] == [min(chunk, n - k) for k in range(0, n, chunk)]
    np.testing.assert_array_equal(_cat(blocks, "frame"), np.arange(7, 7 + n))
    md = read_motive_metadata(p)
    for b, name in enumerate(md.bones):
        j = next(i for i, c in enumerate(cols) if c.type == "Bone" and c.name == name)
        q, pos = _expected(vals[:, j:j + 4]), want[:, j + 4:j + 7]
        ok = np.isfinite(q).all(1) & np.isfinite(pos).all(1)
        np.testing.assert_array_equal(_cat(blocks, "valid")[:, b], ok)
        np.testing.assert_array_equal(_cat(blocks, "x")[ok, b], pos[ok, 0])
        np.testing.assert_array_equal(_cat(blocks, "y")[ok, b], -pos[ok, 2])
        yaw = yaw_from_quaternion(*q[ok].T)
        yaw = np.pi - np.mod(np.pi - yaw, 2 * np.pi)       # in (-pi, pi]
        np.testing.assert_allclose(_cat(blocks, "yaw")[ok, b], yaw, rtol=0, atol=1e-12)
        assert np.isnan(_cat(blocks, "x")[~ok, b]).all()
    for attr, typ in (("bone_markers", "Bone Marker"), ("markers", "Marker")):
        got = {k: np.concatenate([getattr(blk, attr)[k] for blk in blocks]) for k in getattr(blocks[0], attr)}
        starts = [k for k, c in enumerate(cols) if c.type == typ and c.axis == "X"]
        assert list(got) == [cols[k].name for k in starts]
        for k in starts:
            xyz = want[:, k:k + 3]
            np.testing.assert_array_equal(got[cols[k].name], np.stack([xyz[:, 0], -xyz[:, 2], xyz[:, 1]], axis=1))


def test_skeleton_export_fast_path_matches_exact_and_never_falls_back(tmp_path, monkeypatch):
    p = tmp_path / "skel.csv"
    make_skeleton_export(p, 300, block=120)
    calls = []
    orig = MotiveCsvSource._parse_slow
    for points in (False, True):
        exact = _read(p, exact=True, include_points=points, chunk_lines=64)
        monkeypatch.setattr(MotiveCsvSource, "_parse_slow", lambda self, *a: calls.append(a[1]) or orig(self, *a))
        fast = _read(p, include_points=points, chunk_lines=64)
        monkeypatch.setattr(MotiveCsvSource, "_parse_slow", orig)
        assert calls == [] and [len(b) for b in fast] == [len(b) for b in exact]
        for a, b in zip(fast, exact):
            for name in ("frame", "t", "x", "y", "yaw", "valid"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
            for attr in ("markers", "bone_markers", "rigid_body_markers"):
                da, db = getattr(a, attr), getattr(b, attr)
                assert da.keys() == db.keys()
                for k in da:
                    np.testing.assert_array_equal(da[k], db[k])


def test_frames_carry_bone_markers_apart_from_markers_of_the_same_name(tmp_path):
    p = tmp_path / "skel.csv"
    cols = skeleton_layout(n_bones=3, n_bone_markers=4, n_unlabelled=1)
    vals = random_values(cols, 2, 5, p_lost_marker=0.0, p_unlabelled=1.0)
    write_skeleton_export(p, vals, cols)
    with MotiveCsvSource(p, include_points=True) as src:
        f = next(iter(src))
    name = "S:HeadFront"
    assert name in f.bone_markers and name in f.markers
    jb = next(i for i, c in enumerate(cols) if c.type == "Bone Marker" and c.name == name)
    jm = next(i for i, c in enumerate(cols) if c.type == "Marker" and c.name == name)
    X, Y, Z = (float(motive_number(v)) * 0.001 for v in vals[0, jb:jb + 3])
    assert f.bone_markers[name] == (X, -Z, Y)
    X, Y, Z = (float(motive_number(v)) * 0.001 for v in vals[0, jm:jm + 3])
    assert f.markers[name] == (X, -Z, Y)


# ------------------------------------------------------------ the scanner
_decimal = st.builds(
    lambda neg, a, b, dot: ("-" if neg else "") + a + ("." if dot else "") + (b if dot else ""),
    st.booleans(), st.text("0123456789", min_size=0, max_size=12),
    st.text("0123456789", min_size=0, max_size=9), st.booleans())


@settings(max_examples=300, deadline=None)
@given(st.lists(_decimal, min_size=1, max_size=30))
def test_scanner_decimals_are_float_exactly(cells):
    line = (",".join(cells) + "\n").encode()
    out = np.full((1, len(cells)), -7.0)
    rows, end, ok = scan_rows(np.frombuffer(line, np.uint8), 0, 1, np.arange(len(cells)), out)
    plain = all(re.fullmatch(r"-?\d*\.?\d*", c) and (c == "" or re.search(r"\d", c)) for c in cells)
    if not ok:   # it may give up (then the exact parser reads the line), never be wrong
        assert not plain or any(sum(ch.isdigit() for ch in c) >= 16 for c in cells)
        return
    assert plain and (rows, end) == (1, len(line))
    want = [float(c) if c else math.nan for c in cells]
    assert [math.copysign(1, v) for v in out[0]] == [math.copysign(1, v) for v in want]
    np.testing.assert_array_equal(out[0], want)


@pytest.mark.parametrize("cell", ["1e-05", "+1", " 1", "1 ", "nan", "inf", '"1"', "-", ".", "1.2.3",
                                  "0x10", "1,5e3"])
def test_scanner_leaves_anything_but_plain_decimals_to_the_exact_parser(cell):
    line = f"1,{cell},2\n".encode()
    out = np.empty((1, 4))
    assert not scan_rows(np.frombuffer(line, np.uint8), 0, 1, np.arange(3), out)[2]


def test_scanner_counts_lines_as_universal_newlines_do():
    text = b"1,2\r\n3,4\r5,6\n7,8"
    out = np.empty((8, 2))
    rows, end, ok = scan_rows(np.frombuffer(text, np.uint8), 0, 8, np.arange(2), out)
    assert (rows, end, ok) == (4, len(text), True)
    np.testing.assert_array_equal(out[:4], [[1, 2], [3, 4], [5, 6], [7, 8]])
    rows, end, ok = scan_rows(np.frombuffer(text, np.uint8), 0, 2, np.arange(2), out)
    assert (rows, end) == (2, 9)


def test_non_ascii_and_quotes_in_unused_cells_read_as_the_exact_parser_reads_them(tmp_path):
    p = tmp_path / "skel.csv"
    cols = skeleton_layout(n_bones=2, n_bone_markers=2, n_unlabelled=2)
    write_skeleton_export(p, random_values(cols, 20, 3), cols, eol="\n")
    lines = p.read_text().split("\n")
    lines[10] = lines[10] + ',"a,b",é'     # beyond the used columns
    lines[12] = lines[12] + ",\xa0"
    p.write_text("\n".join(lines))
    fast, exact = _read(p, chunk_lines=4), _read(p, exact=True, chunk_lines=4)
    for a, b in zip(fast, exact):
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.yaw, b.yaw)
    raw = p.read_bytes().replace("é".encode(), b"\xff")   # not UTF-8: both paths refuse it
    p.write_bytes(raw)
    from hil.sources.motive_csv import MotiveCsvError
    for exact in (False, True):
        with pytest.raises(MotiveCsvError, match="not UTF-8"):
            _read(p, exact=exact, chunk_lines=4)
