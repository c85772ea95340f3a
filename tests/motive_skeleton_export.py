"""Write Motive 1.25 skeleton exports of our own (for tests and bench/bench_motive_parse.py).

The shape follows a real Motive 1.25 export of one full-body skeleton with
fingers (Motive's 51-bone skeleton), read for its layout only:

* row 1: the take's key/value pairs, padded with commas to the full width;
  row 2: only commas;
* ``,Type`` / ``,Name`` / ``,ID`` / ``,Parent`` rows, the Rotation/Position
  row and the axis row (``Frame,Time (Seconds),X,Y,Z,W,...``);
* 51 ``Bone`` assets of 7 columns each (Rotation X, Y, Z, W, Position X, Y, Z;
  no Mean Marker Error), the root bone named after the skeleton
  (``S:S``), each with its parent bone;
* 54 ``Bone Marker`` assets (Position X, Y, Z: where the skeleton puts its
  markers), parented to bones;
* the same 54 names again as labelled ``Marker`` assets (sorted, no parent),
  then ``Unlabeled NNNN`` markers: most of them blank on most rows;
* Millimeters, values written as Motive writes them: at most 6 decimals,
  trailing zeros dropped (``0.00126``, ``285.756531``, ``0``).

2 + 51 * 7 + 54 * 3 + 54 * 3 + 28 * 3 = 767 columns by default.  Blank cells
(lost markers) are NaN in the values handed to :func:`write_skeleton_export`.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

_FINGERS = ("Thumb", "Index", "Middle", "Ring", "Pinky")


def bone_tree(skeleton: str = "S") -> list[tuple[str, str]]:
    """(bone, parent) for Motive's 51-bone skeleton with fingers, in export order."""
    s = skeleton
    out = [(f"{s}:{s}", "Root"), (f"{s}:Ab", f"{s}:{s}"), (f"{s}:Chest", f"{s}:Ab"),
           (f"{s}:Neck", f"{s}:Chest"), (f"{s}:Head", f"{s}:Neck")]
    for side in "LR":
        chain = [f"{side}Shoulder", f"{side}UArm", f"{side}FArm", f"{side}Hand"]
        parent = f"{s}:Chest"
        for b in chain:
            out.append((f"{s}:{b}", parent))
            parent = f"{s}:{b}"
        for finger in _FINGERS:
            parent = f"{s}:{side}Hand"
            for k in (1, 2, 3):
                out.append((f"{s}:{side}{finger}{k}", parent))
                parent = f"{s}:{side}{finger}{k}"
    for side in "LR":
        parent = f"{s}:{s}"
        for b in ("Thigh", "Shin", "Foot", "Toe"):
            out.append((f"{s}:{side}{b}", parent))
            parent = f"{s}:{side}{b}"
    return out


def bone_marker_tree(skeleton: str = "S") -> list[tuple[str, str]]:
    """(bone marker, parent bone): the 54 markers of the skeleton's marker set."""
    s = skeleton
    out = [(f"{s}:Head{m}", f"{s}:Head") for m in ("Front", "Left", "Top", "Right")]
    out += [(f"{s}:{m}", f"{s}:Chest") for m in ("BackTop", "BackLeft", "BackRight",
                                                  "ChestTop", "ChestLow")]
    for d in "LR":
        out += [(f"{s}:{d}ShoulderBack", f"{s}:{d}Shoulder"), (f"{s}:{d}ShoulderTop", f"{s}:{d}Shoulder"),
                (f"{s}:{d}UArmHigh", f"{s}:{d}UArm"), (f"{s}:{d}ElbowOut", f"{s}:{d}UArm"),
                (f"{s}:{d}FArm", f"{s}:{d}FArm"), (f"{s}:{d}WristOut", f"{s}:{d}FArm"),
                (f"{s}:{d}HandOut", f"{s}:{d}Hand"), (f"{s}:{d}Pinky", f"{s}:{d}Pinky1"),
                (f"{s}:{d}HandIn", f"{s}:{d}Hand"), (f"{s}:{d}Thumb", f"{s}:{d}Thumb2"),
                (f"{s}:{d}Index", f"{s}:{d}Index1")]
    out += [(f"{s}:Waist{m}", f"{s}:{s}") for m in ("LFront", "LBack", "CBack", "RBack", "RFront")]
    for d in "LR":
        out += [(f"{s}:{d}ThighFront", f"{s}:{d}Thigh"), (f"{s}:{d}ThighSide", f"{s}:{d}Thigh"),
                (f"{s}:{d}KneeOut", f"{s}:{d}Thigh"), (f"{s}:{d}Shin", f"{s}:{d}Shin"),
                (f"{s}:{d}AnkleOut", f"{s}:{d}Shin"), (f"{s}:{d}Heel", f"{s}:{d}Foot"),
                (f"{s}:{d}ToeIn", f"{s}:{d}Foot"), (f"{s}:{d}ToeTip", f"{s}:{d}Toe"),
                (f"{s}:{d}ToeOut", f"{s}:{d}Foot")]
    return out


@dataclass(frozen=True)
class Column:
    type: str
    name: str
    id: str
    parent: str
    kind: str
    axis: str


def skeleton_layout(skeleton: str = "S", n_bones: int = 51, n_bone_markers: int = 54,
                    n_unlabelled: int = 28, labelled: bool = True) -> list[Column]:
    """The columns after Frame, Time.  Smaller skeletons take the first bones/markers."""
    cols: list[Column] = []
    for i, (b, parent) in enumerate(bone_tree(skeleton)[:n_bones]):
        gid = f"{0x37151EE4 + i:08X}E17711F0:90AFB54A3B8C2980"
        cols += [Column("Bone", b, gid, parent, "Rotation", a) for a in "XYZW"]
        cols += [Column("Bone", b, gid, parent, "Position", a) for a in "XYZ"]
    markers = bone_marker_tree(skeleton)[:n_bone_markers]
    for i, (m, parent) in enumerate(markers):
        cols += [Column("Bone Marker", m, f"{i + 1:X}", parent, "Position", a) for a in "XYZ"]
    if labelled:
        for i, m in enumerate(sorted(m for m, _ in markers)):
            gid = f"{0x85EFFFCA + i:08X}E17B11F0:90AFB54A3B8C2980"
            cols += [Column("Marker", m, gid, "", "Position", a) for a in "XYZ"]
    for u in range(n_unlabelled):
        gid = f"{0x2A00 + 7 * u:X}:D6DF4E53E16911F0"
        cols += [Column("Marker", f"Unlabeled {2012 + 7 * u}", gid, "", "Position", a) for a in "XYZ"]
    return cols


def motive_number(v: float) -> str:
    """A cell as Motive writes it: 6 decimals, trailing zeros (and a bare point) dropped."""
    if v != v:
        return ""
    s = f"{v:.6f}".rstrip("0").rstrip(".")
    return "0" if s in ("", "-", "-0") else s


def _cells(a: np.ndarray) -> np.ndarray:
    """Vectorised :func:`motive_number` over an array (NaN -> "")."""
    s = np.char.rstrip(np.char.rstrip(np.char.mod("%.6f", a), "0"), ".")
    s = np.where((s == "-0") | (s == ""), "0", s)
    return np.where(np.isnan(a), "", s)


def row1(n_frames: int, width: int, take: str = "skeleton take", units: str = "Millimeters") -> str:
    cells = ["Format Version", "1.25", "Take Name", take, "Take Notes", "", "Capture Frame Rate", "120",
             "Export Frame Rate", "120", "Capture Start Time", "2025-12-25 12.21.50.291 PM",
             "Capture Start Frame", "923680", "Total Frames in Take", str(n_frames),
             "Total Exported Frames", str(n_frames), "Rotation Type", "Quaternion",
             "Length Units", units, "Coordinate Space", "Global"]
    return ",".join(cells + [""] * (width - len(cells)))


def header_lines(cols: list[Column], n_frames: int, units: str = "Millimeters") -> list[str]:
    width = len(cols) + 2
    return [row1(n_frames, width, units=units), "," * (width - 1),
            ",Type," + ",".join(c.type for c in cols), ",Name," + ",".join(c.name for c in cols),
            ",ID," + ",".join(c.id for c in cols), ",Parent," + ",".join(c.parent for c in cols),
            ",," + ",".join(c.kind for c in cols),
            "Frame,Time (Seconds)," + ",".join(c.axis for c in cols)]


def random_values(cols: list[Column], n: int, seed: int = 0, p_lost_marker: float = 0.02,
                  p_unlabelled: float = 0.1, p_lost_bone: float = 0.0) -> np.ndarray:
    """(n, len(cols)) values like a take's: unit quaternions, millimetre positions,
    NaN where a marker (or, with ``p_lost_bone``, a whole bone) is lost."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(-1500.0, 1800.0, size=(n, len(cols)))
    kinds = np.array([c.kind for c in cols])
    types = np.array([c.type for c in cols])
    rot = np.flatnonzero(kinds == "Rotation")
    q = rng.normal(size=(n, len(rot) // 4, 4))
    q /= np.linalg.norm(q, axis=2, keepdims=True)
    v[:, rot] = q.reshape(n, -1)
    starts = [j for j in range(len(cols)) if j == 0 or (cols[j].type, cols[j].name) != (cols[j - 1].type, cols[j - 1].name)]
    bounds = list(zip(starts, starts[1:] + [len(cols)]))
    for a, b in bounds:
        t, name = types[a], cols[a].name
        p = p_lost_bone if t == "Bone" else (1 - p_unlabelled if name.startswith("Unlabeled") else p_lost_marker)
        if p:
            v[rng.random(n) < p, a:b] = np.nan
    return v


def write_rows(f, values: np.ndarray, first_frame: int, eol: str, rate_hz: float = 120.0) -> None:
    text = _cells(values)
    frames = np.arange(first_frame, first_frame + len(values))
    times = _cells(np.round(frames / rate_hz, 6))
    f.write("".join(f"{k},{t},{','.join(r)}{eol}" for k, t, r in zip(frames.tolist(), times.tolist(),
                                                                       text.tolist())))


def write_skeleton_export(path: str | Path, values: np.ndarray, cols: list[Column] | None = None, *,
                          eol: str = "\r\n", units: str = "Millimeters", first_frame: int = 0) -> list[Column]:
    """Write ``values`` (n, len(cols); NaN = blank) as a Motive 1.25 skeleton export.
    Returns the layout."""
    cols = cols if cols is not None else skeleton_layout()
    assert values.shape[1] == len(cols), (values.shape, len(cols))
    with open(path, "w", newline="", encoding="utf-8") as f:
        f.write(eol.join(header_lines(cols, len(values), units)) + eol)
        write_rows(f, values, first_frame, eol)
    return cols


def make_skeleton_export(path: str | Path, n_frames: int, seed: int = 0, block: int = 500,
                         eol: str = "\r\n", **layout) -> list[Column]:
    """A take of ``n_frames`` rows (default: the 767-column layout); ``block``
    distinct rows are repeated with fresh frame numbers (the parse cost is the
    same; writing stays fast)."""
    cols = skeleton_layout(**layout)
    vals = random_values(cols, min(block, n_frames), seed)
    with open(path, "w", newline="", encoding="utf-8") as f:
        f.write(eol.join(header_lines(cols, n_frames)) + eol)
        for start in range(0, n_frames, len(vals)):
            write_rows(f, vals[:n_frames - start], start, eol)
    return cols
