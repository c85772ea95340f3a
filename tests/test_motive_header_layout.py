"""The Motive header's column layout (hil/sources/motive_layout.py): the compiled
row helpers against the Python rows, both against a per-column reference (the
reader's algorithm before the layout was vectorised, kept here as the oracle), on
generated headers with white space, quotes, non-ASCII names, any-case kinds and
axes, repeated (kind, axis) pairs, padding and short rows."""
from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import hil.sources.motive_rows  # noqa: F401  (numba loaded: the compiled helpers are used)
from hil.sources.motive_csv import MotiveCsvSource
from hil.sources.motive_header import ColumnGroup, MotiveCsvError, read_header
from hil.sources.motive_layout import _csv_row
from motive_skeleton_export import make_skeleton_export

_KINDS = {"rotation": "Rotation", "position": "Position"}
_MARKERS = {"marker", "rigid body marker", "bone marker", "unlabeled", "unlabeled marker"}


# ------------------------------------------------------------ the oracle
def _oracle(rows: dict, n_lead: int, width: int, rot_type: str):
    """Groups and assets as the reader found them column by column (before the layout
    was vectorised): rows = {type, name, id, parent, kind, axis: cells}."""
    def padded(k):
        c = rows.get(k, [])
        return c[:width] + [""] * (width - len(c))
    T, N, I, P = (padded(k) for k in ("type", "name", "id", "parent"))
    K = [_KINDS.get(k.lower(), k) for k in padded("kind")]
    A = [a.upper() for a in padded("axis")]
    groups = []
    for key, run in itertools.groupby(range(n_lead, width), lambda j: (T[j], N[j], I[j], P[j])):
        if not key[0]:
            continue
        cols = {}
        for j in run:
            if (K[j], A[j]) in cols:
                groups.append((*key, cols))
                cols = {}
            cols[(K[j], A[j])] = j
        groups.append((*key, cols))
    bodies, bones, rbm, bmk, mk, used = [], [], [], [], [], set()
    for t, name, id_, _, cols in groups:
        tl = t.lower()
        if tl in ("rigid body", "bone"):
            shown = name if name not in used else f"{name}#{id_}"
            used.add(shown)
            want = "XYZW" if (rot_type or "Quaternion") == "Quaternion" else "XYZ"
            if not rot_type:
                want = "XYZW" if ("Rotation", "W") in cols else "XYZ"
            missing = [("Position", a) for a in "XYZ" if ("Position", a) not in cols] + \
                [("Rotation", a) for a in want if ("Rotation", a) not in cols]
            if missing:
                return f"{tl} {name!r} has no {' '.join(missing[0])} column", min(cols.values()) + 1
            (bodies if tl == "rigid body" else bones).append(shown)
        elif tl in _MARKERS and all(("Position", a) in cols for a in "XYZ"):
            {"rigid body marker": rbm, "bone marker": bmk}.get(tl, mk).append(name)
    return groups, tuple(bodies), tuple(bones), tuple(rbm), tuple(bmk), tuple(mk)


# ------------------------------------------------------------ generated headers
_TYPES = ["Rigid Body", "Bone", "Marker", "Rigid Body Marker", "Bone Marker", "Unlabeled",
          "rigid body", "Skeleton"]
_NAMES = ["a", "b", "S:Hip", "Unlabeled 1000", "é", "a,b", "x y"]
_IDS = ["1", "2", "37151EE4E17711F0:90AFB54A3B8C2980"]
_PARENTS = ["", "Root", "a"]
_POSE = [("Rotation", a) for a in "XYZW"] + [("Position", a) for a in "XYZ"]
_OTHER = [("Mean Marker Error", ""), ("Marker Quality", ""), ("rotation", "w"), ("POSITION", "x"),
          ("Position", "y")]


@st.composite
def _asset(draw):
    t = draw(st.sampled_from(_TYPES))
    if t.lower() in ("rigid body", "bone"):
        cols = list(_POSE)
        if draw(st.booleans()):
            cols.append(("Mean Marker Error", ""))
    else:
        cols = [("Position", a) for a in "XYZ"]
    for _ in range(draw(st.integers(0, 2))):   # a dropped, a repeated or an odd column
        what = draw(st.sampled_from(["drop", "repeat", "odd"]))
        if what == "drop" and len(cols) > 1:
            cols.pop(draw(st.integers(0, len(cols) - 1)))
        elif what == "repeat":
            cols.append(draw(st.sampled_from(cols)))
        else:
            cols.append(draw(st.sampled_from(_OTHER)))
    return (t, draw(st.sampled_from(_NAMES)), draw(st.sampled_from(_IDS)),
            draw(st.sampled_from(_PARENTS)), cols)


def _cell(draw, text: str) -> str:
    """``text`` as written in a cell: maybe white space around, maybe quoted."""
    pad = st.sampled_from(["", "", " ", "\t", "  "])
    if "," in text or draw(st.integers(0, 9)) == 0:
        return '"' + text + '"'
    return draw(pad) + text + draw(pad)


@st.composite
def _header(draw):
    assets = draw(st.lists(_asset(), min_size=1, max_size=8))
    for k in range(1, len(assets)):   # often a neighbour with the same keys but one
        if draw(st.booleans()):
            keys = list(assets[k - 1][:4])
            which = draw(st.integers(0, 4))       # 4: all four the same
            if which < 4:
                keys[which] = draw(st.sampled_from([_TYPES, _NAMES, _IDS, _PARENTS][which]))
            assets[k] = (*keys, assets[k][4])
    pad_cols = draw(st.integers(0, 3))          # trailing columns of no type (padding)
    parent = draw(st.booleans())
    labelled = draw(st.booleans())
    rot_type = draw(st.sampled_from(["Quaternion", "", "XYZ"]))
    rows = {k: [] for k in ("type", "name", "id", "parent", "kind", "axis")}
    for t, n, i, p, cols in assets:
        for kind, axis in cols:
            for key, v in zip(rows, (t, n, i, p, kind, axis)):
                rows[key].append(v)
    for key in rows:
        rows[key] += [""] * pad_cols
    if draw(st.booleans()):                     # a short row: its last cells missing
        key = draw(st.sampled_from(["name", "id", "parent"]))
        cut = draw(st.integers(0, min(3, len(rows[key]))))
        rows[key] = rows[key][:len(rows[key]) - cut]
    if draw(st.booleans()):
        rows["axis"] = [a.lower() for a in rows["axis"]]

    def line(label, cells):
        lead = ["", label] if labelled else ["", ""]
        return ",".join(lead + [_cell(draw, c) for c in cells])

    text = [f"Format Version,1.23,Take Name,t,Rotation Type,{rot_type},Length Units,Meters" +
            "," * draw(st.integers(0, 40)), "," * draw(st.integers(0, 20))]
    text += [line("Type", rows["type"]), line("Name", rows["name"]), line("ID", rows["id"])]
    if parent:
        text.append(line("Parent", rows["parent"]))
    text += [line("", rows["kind"]), "Frame,Time (Seconds)," + ",".join(_cell(draw, a) for a in rows["axis"]),
             "0,0" + ",1" * len(rows["axis"])]
    if not parent:
        del rows["parent"]
    return "\r\n".join(text) + "\r\n", rows, rot_type


def _parse(path: Path, compiled: bool):
    try:
        hdr, md, offset, data = read_header(path, compiled=compiled)
    except MotiveCsvError as e:
        return str(e)
    return hdr, md, offset


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=_header())
def test_compiled_and_python_rows_give_the_oracles_layout(tmp_path, case):
    text, rows, rot_type = case
    p = tmp_path / "h.csv"
    p.write_bytes(text.encode("utf-8"))
    fast, slow = _parse(p, True), _parse(p, False)
    if isinstance(slow, str):
        assert fast == slow
    else:
        assert isinstance(fast, tuple), fast
        (hf, mf, of), (hs, ms, os_) = fast, slow
        assert mf == ms and repr(mf) == repr(ms) and of == os_
        for kind in ("rigid body", "bone"):
            for a, b in zip(hf.poses[kind], hs.poses[kind]):
                assert np.array_equal(np.asarray(a), np.asarray(b))
        for a, b in zip(hf.points, hs.points):
            assert a[:2] == b[:2] and np.array_equal(a[2], b[2])
    # the oracle, on the cells as the Python csv split gives them
    cells = {k: _csv_row(ln)[2:] for k, ln in zip(
        ["type", "name", "id"] + (["parent"] if "parent" in rows else []) + ["kind", "axis"],
        text.split("\r\n")[2:-2])}
    width = max(len(c) for c in cells.values())
    got = _oracle(cells, 0, width, rot_type)
    if isinstance(got[0], str):      # a rigid body or bone without a pose column
        assert isinstance(slow, str) and slow.endswith(f"column {got[1] + 2}: {got[0]}"), (slow, got)
        return
    groups, bodies, bones, rbm, bmk, mk = got
    assert not isinstance(slow, str), slow
    md = slow[1]
    assert [(g.type, g.name, g.id, g.parent, g.columns) for g in md.groups] == \
        [(t, n, i, pa, {(k, a): j + 2 for (k, a), j in c.items()}) for t, n, i, pa, c in groups]
    assert (md.rigid_bodies, md.bones, md.rigid_body_markers, md.bone_markers, md.markers) == \
        (bodies, bones, rbm, bmk, mk)


def test_groups_are_a_tuple_of_column_groups_built_once(tmp_path):
    p = tmp_path / "s.csv"
    make_skeleton_export(p, 3)
    md = read_header(p)[1]
    g = md.groups
    assert type(g) is tuple and len(g) == 51 + 54 + 54 + 28 and all(type(x) is ColumnGroup for x in g)
    assert md.groups is g                                   # built on first use, then kept
    assert g[0].col("Rotation", "W") == 5 and g[0].col("Position", "Z") == 8
    again = dataclasses.replace(md, take_name="other")
    assert again.groups == g and again != md and "groups=(ColumnGroup(" in repr(md)
    with pytest.raises(dataclasses.FrozenInstanceError):
        md.groups = ()


def test_a_different_file_under_the_same_name_reads_as_itself(tmp_path):
    p = tmp_path / "take.csv"
    make_skeleton_export(p, 5)
    with MotiveCsvSource(p, include_bones=True, include_points=True) as src:
        first = [b for b in src.iter_blocks()]
    q = tmp_path / "other.csv"
    make_skeleton_export(q, 7, skeleton="T", seed=3)
    p.write_bytes(q.read_bytes())
    with MotiveCsvSource(p, include_bones=True, include_points=True) as src:
        second = [b for b in src.iter_blocks()]
    with MotiveCsvSource(q, include_bones=True, include_points=True) as src:
        expect = [b for b in src.iter_blocks()]
    assert first[0].names[0] == "S:S" and second[0].names[0] == "T:T"
    assert len(second[0]) == 7 and second[0].names == expect[0].names
    for a, b in zip(second, expect):
        assert np.array_equal(a.x, b.x, equal_nan=True) and a.markers.keys() == b.markers.keys()


def test_small_files_read_whole_and_large_ones_mapped_give_the_same_blocks(tmp_path, monkeypatch):
    import hil.sources.motive_header as mh
    p = tmp_path / "s.csv"
    make_skeleton_export(p, 40)

    def blocks():
        with MotiveCsvSource(p, include_bones=True, include_points=True, chunk_lines=16) as src:
            return list(src.iter_blocks())
    whole = blocks()
    monkeypatch.setattr(mh, "SMALL_FILE", 0)     # every file memory-mapped
    mapped = blocks()
    assert [len(b) for b in whole] == [len(b) for b in mapped] == [16, 16, 8]
    for a, b in zip(whole, mapped):
        for attr in ("frame", "t", "x", "y", "yaw", "valid"):
            assert np.array_equal(getattr(a, attr), getattr(b, attr), equal_nan=True)
        assert all(np.array_equal(a.bone_markers[k], b.bone_markers[k], equal_nan=True) for k in a.bone_markers)


_scan_cell = st.sampled_from(["1", "-2.5", "", "0.000001", "123456.789", '"q"', "é", " 3", "x", "1e5"])


@settings(max_examples=300, deadline=None)
@given(lines=st.lists(st.lists(_scan_cell, min_size=1, max_size=8), min_size=1, max_size=6),
       eols=st.lists(st.sampled_from(["\n", "\r\n", "\r"]), min_size=6, max_size=6),
       need=st.integers(1, 4), n_lines=st.integers(1, 7), final=st.booleans())
def test_scanner_finding_line_ends_first_reads_as_without(lines, eols, need, n_lines, final):
    from hil.sources.motive_rows import scan_rows
    text = "".join(",".join(cells) + (eol if final or k < len(lines) - 1 else "")
                   for k, (cells, eol) in enumerate(zip(lines, eols)))
    buf = np.frombuffer(text.encode("utf-8"), np.uint8)
    slots = np.arange(need)
    got = []
    for wide in (False, True):
        out = np.full((n_lines, need), -7.0)
        rows, end, ok = scan_rows(buf, 0, n_lines, slots, out, wide)
        got.append((rows, ok, end if ok else None, out[:rows].tobytes()))
    assert got[0] == got[1]


def test_metadata_pickles_and_copies_with_its_groups(tmp_path):
    """A replay plan (its MotiveMetadata) is pickled to the trial's child process: the
    groups, built on first use, must go with it whether or not they were asked for."""
    import copy
    import pickle
    p = tmp_path / "s.csv"
    make_skeleton_export(p, 3)
    for touch in (False, True):
        md = read_header(p)[1]
        if touch:
            md.groups
        back = pickle.loads(pickle.dumps(md))
        assert back == md and back.groups == read_header(p)[1].groups and len(back.groups) == 187
        assert copy.deepcopy(md) == md and copy.copy(md).bones == md.bones


_value = st.one_of(st.floats(-1e4, 1e4), st.floats(-1.0, 1.0), st.just(float("nan")), st.just(0.0),
                   st.just(-0.0), st.floats(-1e300, 1e300), st.just(float("inf")))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31), specials=st.lists(_value, min_size=1, max_size=40),
       up=st.sampled_from(["Y", "Z"]), rot=st.floats(-4, 4), scale=st.floats(0.01, 100),
       ox=st.floats(-10, 10), oy=st.floats(-10, 10))
def test_compiled_block_terms_equal_numpys_to_the_bit(tmp_path, seed, specials, up, rot, scale, ox, oy):
    from hil.sources.motive_floor import FloorTransform
    p = tmp_path / "s.csv"
    if not p.exists():
        make_skeleton_export(p, 2)
    rng = np.random.default_rng(seed)
    tf = FloorTransform(up_axis=up, rotation_rad=rot, scale=scale, offset_x_m=ox, offset_y_m=oy)
    with MotiveCsvSource(p, tf, include_bones=True) as src:
        arr = rng.normal(0, 500, size=(9, len(src._use)))
        arr[:, :len(src._use) // 2] /= 500           # quaternion-sized and position-sized cells
        flat = arr.reshape(-1)
        flat[rng.integers(0, flat.size, len(specials))] = specials
        arr[:, src._f_ix], arr[:, src._t_ix] = np.arange(9), np.arange(9) / 120
        got = []
        for compiled in (True, False):
            src._compiled_block = compiled
            with np.errstate(invalid="ignore", over="ignore"):   # inf - inf, 1e300 ** 2
                b = src._block(arr)
            got.append([getattr(b, a).tobytes() for a in ("frame", "t", "x", "y", "yaw", "valid")])
    assert got[0] == got[1]


def test_bodies_that_disagree_on_a_w_column_without_a_rotation_type_are_one_error(tmp_path):
    """No Rotation Type in row 1, body a with a Rotation W column and body b without:
    the file is quaternions (a has W), so b is refused by name, line and column.
    Before, the reader raised a bare KeyError(None) (a traceback in the CLI)."""
    cells = [("Rotation", ax) for ax in "XYZW"] + [("Position", ax) for ax in "XYZ"]
    b_cells = [("Rotation", ax) for ax in "XYZ"] + [("Position", ax) for ax in "XYZ"]
    cols = [("a", "1", k, ax) for k, ax in cells] + [("b", "2", k, ax) for k, ax in b_cells]
    rows = ["Format Version,1.23,Take Name,t,Capture Frame Rate,120,Export Frame Rate,120,"
            "Total Exported Frames,1,Length Units,Meters", "",
            ",," + ",".join("Rigid Body" for _ in cols), ",," + ",".join(c[0] for c in cols),
            ",," + ",".join(c[1] for c in cols), ",," + ",".join(c[2] for c in cols),
            "Frame,Time (Seconds)," + ",".join(c[3] for c in cols),
            "0,0," + ",".join("1" if c[3] == "W" else "0" for c in cols)]
    path = tmp_path / "mixed_w.csv"
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(MotiveCsvError) as e:
        list(MotiveCsvSource(path).iter_blocks())
    assert "rigid body 'b' has no Rotation W column" in str(e.value)
    assert (e.value.line, e.value.column) == (7, 10)
