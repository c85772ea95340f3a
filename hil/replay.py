"""Replay recorded mocap (Motive CSV) through the stack in fallback mode.

* open loop (default): the recorded poses drive emulated sensing and the
  controller tick by tick; the wheel commands go to virtual e-pucks over the
  byte path (they move nothing: the poses are the recording's); the rerun
  recording shows the recorded poses with the chosen velocities beside them.
* ``closed_loop``: the pymunk plant is seeded from the recording's first
  frame (robots and object) and the trial runs from there as a fallback trial.

The body map (YAML, or a dict over REST) names which recorded rigid body (or
skeleton bone) is which robot and which is the object: ``{Robot1: r0,
Robot2: r1, Box: object}``.  With a lab configuration (``--config``) the map
defaults to the lab's own (robots' ``rigid_body`` names and the object's),
robot roles may be the lab's robot names, and the arena, object, goal and
floor transform are the lab's.  Without either, the recorded names must
already be ``r0``, ``r1``, ... and ``object``.

:func:`plan_replay` checks a recording against its map and arena before
anything runs (the CLI and ``POST /trials`` both use it): every problem is a
:class:`ReplayError` (one line) naming the file, the body and, for a pose
outside the arena, the frame.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Mapping

import numpy as np

from .limits import OBJECT
from .model import Arena, Frame
from .scenarios import Scenario
from .sources.base import BodyMap, BodyMapError
from .sources.motive_csv import FloorTransform, MotiveCsvSource, MotiveMetadata, read_motive_metadata
from .trial import TrialOptions, TrialResult

MAX_MAP_ENTRIES = 65          # 64 robots and the object


class ReplayError(ValueError):
    pass


# ------------------------------------------------------------------ the map
def _robot_role_key(role: str):
    return (0, int(role[1:])) if role[:1] == "r" and role[1:].isdigit() else (1, role)


def load_map(source: str | Path | Mapping | None, recorded_names: list[str],
             default: Mapping[str, str] | None = None, identity: str = "roles") -> BodyMap:
    """The body map from a YAML file, a mapping, the lab's ``default`` or the
    recorded names themselves: ``identity="roles"`` maps the bodies named
    ``r0``.. and ``object``, ``"all"`` every rigid body (robots by their recorded names)."""
    if isinstance(source, Mapping):
        if len(source) > MAX_MAP_ENTRIES:
            raise ReplayError(f"body map: more than {MAX_MAP_ENTRIES} entries")
        try:
            return BodyMap.from_dict(source)
        except BodyMapError as e:
            raise ReplayError(f"body map: {e}") from None
    if source is not None:
        p = Path(source)
        if not p.is_file():     # never read a path that is not a file as YAML text
            raise ReplayError(f"map {p}: no such file")
        try:
            if p.stat().st_size > 1 << 20:
                raise ReplayError(f"map {p}: over 1 MiB; not a body map")
            bm = BodyMap.from_yaml(p)
        except UnicodeDecodeError:
            raise ReplayError(f"map {p}: not UTF-8 text") from None
        except BodyMapError as e:
            msg = str(e)
            raise ReplayError(msg if msg.startswith(str(p)) else f"map {p}: {msg}") from None
        if len(bm) > MAX_MAP_ENTRIES:
            raise ReplayError(f"map {p}: more than {MAX_MAP_ENTRIES} entries")
        if len(bm) == 0:
            raise ReplayError(f"map {p}: empty (give recorded body name -> r0, r1, ... / object)")
        return bm
    if default:
        return BodyMap.from_dict(dict(default))
    same = {n: n for n in recorded_names
            if identity == "all" or n == OBJECT or (n[:1] == "r" and n[1:].isdigit())}
    if OBJECT not in same:
        raise ReplayError("the recording has no body named 'object': give a --map saying which "
                          f"body is the object (recorded bodies: {', '.join(recorded_names) or 'none'})")
    return BodyMap.from_dict(same)


def robot_roles(body_map: BodyMap, order: list[str] | None = None) -> list[str]:
    """The robot roles of a map: ``order`` (the lab's robot names) first, then
    ``r0, r1, ...`` numerically, then any other name."""
    robots = [r for r in body_map.roles if r != OBJECT]
    rank = {n: i for i, n in enumerate(order or [])}
    return sorted(robots, key=lambda r: (rank.get(r, len(rank)), _robot_role_key(r)))


# ------------------------------------------------------------------ the plan
@dataclass(frozen=True)
class ReplayPlan:
    """A checked recording: what to read and how to map it."""
    path: Path
    body_map: BodyMap
    robots: list[str]
    transform: FloorTransform
    include_bones: bool
    first: Frame                       # the first frame with every mapped body tracked
    n_frames: int
    metadata: MotiveMetadata

    def source(self) -> MotiveCsvSource:
        return MotiveCsvSource(self.path, self.transform, include_bones=self.include_bones)


def _check_names(path: Path, md: MotiveMetadata, bm: BodyMap) -> None:
    poses = set(md.rigid_bodies) | set(md.bones)
    markers = set(md.markers) | set(md.rigid_body_markers)
    for name in bm.as_dict():
        if name in poses:
            continue
        if name in markers:
            raise ReplayError(f"{path}: {name!r} is a marker (a point, no orientation); map rigid "
                              f"bodies or bones (the file holds {md.describe()})")
        raise ReplayError(f"{path}: no rigid body or bone named {name!r} (the file holds "
                          f"{md.describe()})")


def plan_replay(path: str | Path, map_source=None, arena: Arena | None = None,
                transform: FloorTransform | None = None, default_map: Mapping[str, str] | None = None,
                robot_order: list[str] | None = None, identity: str = "roles") -> ReplayPlan:
    """Check a recording, its map and (with ``arena``) every mapped pose before
    a replay; ReplayError / MotiveCsvError (one line) on any problem."""
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such file")
    md = read_motive_metadata(path)
    if not md.rigid_bodies and not md.bones:
        raise ReplayError(f"{path}: no rigid bodies or bones to replay; the file holds "
                          f"{md.describe()} (export the rigid bodies from Motive)")
    if map_source is None and default_map is None and not md.rigid_bodies:
        raise ReplayError(f"{path}: holds only skeleton data ({md.describe()}); give a --map "
                          "naming the bones that are the robots and the object")
    bm = load_map(map_source, list(md.rigid_bodies), default_map, identity)
    if OBJECT not in bm.roles:
        raise ReplayError(f"body map: no body is mapped to 'object' (map: {bm.as_dict()})")
    robots = robot_roles(bm, robot_order)
    if not robots:
        raise ReplayError("body map: needs at least one robot (only the object is mapped)")
    _check_names(path, md, bm)
    include_bones = any(n in set(md.bones) for n in bm.as_dict())
    tf = transform or FloorTransform()
    first, n = _scan(path, md, bm, tf, include_bones, arena)
    return ReplayPlan(path, bm, robots, tf, include_bones, first, n, md)


def _scan(path: Path, md: MotiveMetadata, bm: BodyMap, tf: FloorTransform, include_bones: bool,
          arena: Arena | None) -> tuple[Frame, int]:
    """Every mapped pose inside the arena; the first fully tracked frame."""
    first = None
    n = 0
    with MotiveCsvSource(path, tf, include_bones=include_bones) as src:
        names = list(src.body_names)     # the block columns
        cols = [(names.index(rec), role) for rec, role in bm.as_dict().items()]
        for blk in src.iter_blocks():
            n += len(blk)
            if arena is not None:
                for j, role in cols:
                    ok = blk.valid[:, j]
                    out = ok & ((np.abs(blk.x[:, j]) > arena.width_m / 2)
                                | (np.abs(blk.y[:, j]) > arena.height_m / 2))
                    if out.any():
                        i = int(np.flatnonzero(out)[0])
                        raise ReplayError(
                            f"{path}: frame {int(blk.frame[i])} (t = {blk.t[i]:.3f} s): "
                            f"{names[j]!r} ({role}) at ({blk.x[i, j]:.2f}, {blk.y[i, j]:.2f}) m lies "
                            f"outside the {arena.width_m:g} x {arena.height_m:g} m arena "
                            "(check the arena size and the floor transform)")
            if first is None:
                all_ok = np.ones(len(blk), bool)
                for j, _ in cols:
                    all_ok &= blk.valid[:, j]
                if all_ok.any():
                    i = int(np.flatnonzero(all_ok)[0])
                    from .model import BodyPose
                    first = Frame(float(blk.t[i]), {role: BodyPose(float(blk.x[i, j]), float(blk.y[i, j]),
                                                                   float(blk.yaw[i, j]), True)
                                                    for j, role in cols}, int(blk.frame[i]))
                    if arena is None:
                        break
    if n == 0:
        raise ReplayError(f"{path}: no data rows")
    if first is None:
        raise ReplayError(f"{path}: no frame in which every mapped body "
                          f"({', '.join(bm.as_dict())}) is tracked")
    return first, n


# ---------------------------------------------------------- the lab's world
def floor_transform_of(cfg) -> FloorTransform:
    """The lab configuration's mocap -> arena floor transform (identity when it has none)."""
    ft = getattr(getattr(cfg, "pose_source", None), "floor_transform", None)
    if ft is None:
        return FloorTransform()
    d = ft.model_dump() if hasattr(ft, "model_dump") else dict(ft)
    return FloorTransform(**d)


def lab_scenario(scn: Scenario, cfg, robots: list[str]) -> Scenario:
    """``scn`` (controller, time limit) in the lab's world: its arena,
    obstacles, object, goal / waypoints, mapping and robot spec."""
    from .scenarios import lab_world
    a = cfg.arena
    try:
        kw = lab_world(cfg, robots)
    except (ValueError, TypeError) as e:
        raise ReplayError(f"objects.0: {e}") from None
    scn = replace(scn, **kw)
    for g in scn.goals:
        if not scn.arena.contains(*g):
            raise ReplayError(f"goal {g} lies outside the lab's {a.width_m:g} x {a.height_m:g} m arena")
    return scn


# ------------------------------------------------------------------ running
class RecordedFrames:
    """Callable frame source over a recording, resampled to the loop's clock:
    each call returns the last recorded frame at or before the clock's time
    (a 120 Hz take is read at the 10 Hz tick rate, not frame by frame), or
    None once the recording has ended."""

    def __init__(self, source: MotiveCsvSource, body_map: BodyMap, clock):
        self._src = source
        self._it = iter(source)
        self._map = body_map
        self._clock = clock
        self._t0 = 0.0
        self._cur: Frame | None = None
        self._next: Frame | None = None
        self._served_last = False
        self.first: Frame | None = None

    def _pull(self) -> Frame | None:
        try:
            return self._map.apply(next(self._it))
        except StopIteration:
            return None

    def __call__(self) -> Frame | None:
        if self._cur is None:
            self._cur = self._pull()
            if self._cur is None:
                return None
            self._t0, self.first = self._cur.t, self._cur
            self._next = self._pull()
        due = self._t0 + self._clock.now() + 1e-9
        while self._next is not None and self._next.t <= due:
            self._cur, self._next = self._next, self._pull()
        if self._next is None:
            if self._served_last:
                return None
            self._served_last = True
        return self._cur

    def close(self) -> None:
        self._src.close()
