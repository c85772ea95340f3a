"""Replay recorded mocap (Motive CSV) through the stack in fallback mode.

* open loop (default): the recorded poses drive emulated sensing and the
  controller tick by tick; the wheel commands go to virtual e-pucks over the
  byte path (they move nothing: the poses are the recording's); the rerun
  recording shows the recorded poses with the chosen velocities beside them.
* ``closed_loop``: the pymunk plant is seeded from the recording's first
  frame (robots and object) and the trial runs from there as a fallback trial.

The map (YAML) names which recorded body is which robot and which is the
object: ``{Robot1: r0, Robot2: r1, Box: object}``.  Without a map the
recorded names must already be ``r0``, ``r1``, ... and ``object``.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from .clock import SimClock
from .fallback import DirectPlantIO, build_plant
from .model import Frame
from .scenarios import Scenario
from .sources.base import BodyMap
from .sources.motive_csv import MotiveCsvSource
from .trial import TrialOptions, TrialResult, TrialRunner


class ReplayError(ValueError):
    pass


def load_map(path: str | Path | None, recorded_names: list[str]) -> BodyMap:
    if path is not None:
        return BodyMap.from_yaml(Path(path))
    identity = {n: n for n in recorded_names if n == "object" or (n[:1] == "r" and n[1:].isdigit())}
    if "object" not in identity:
        raise ReplayError("the recording has no body named 'object': give a --map saying which "
                          f"body is the object (recorded bodies: {recorded_names})")
    return BodyMap.from_dict(identity)


def robot_roles(body_map: BodyMap) -> list[str]:
    robots = sorted((r for r in body_map.roles if r != "object"), key=lambda r: int(r[1:]))
    if [int(r[1:]) for r in robots] != list(range(len(robots))):
        raise ReplayError(f"robot roles must be r0..r{len(robots) - 1}, got {robots}")
    return robots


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


def first_frame(path, body_map: BodyMap) -> Frame:
    with MotiveCsvSource(path) as src:
        for f in src:
            f = body_map.apply(f)
            if all(b.valid for b in f.bodies.values()) and "object" in f.bodies:
                return f
    raise ReplayError(f"{path}: no frame in which every mapped body is tracked")


def replay(path: str | Path, scn: Scenario, map_path: str | Path | None = None,
           options: TrialOptions = TrialOptions(), closed_loop: bool = False,
           link: str = "loopback", protocol: str = "epuck1-binary") -> TrialResult:
    path = Path(path)
    with MotiveCsvSource(path) as src:
        names = list(src.metadata.rigid_bodies)
    body_map = load_map(map_path, names)
    robots = robot_roles(body_map)
    scn = replace(scn, n_robots=len(robots))
    f0 = first_frame(path, body_map)
    poses = np.array([(f0.bodies[r].x, f0.bodies[r].y, f0.bodies[r].yaw) for r in robots])
    ob = f0.bodies["object"]
    scn = replace(scn, object_pose=(ob.x, ob.y, ob.yaw))
    plant = build_plant(scn, options.seed, robot_poses=poses)
    if link == "direct":
        io = DirectPlantIO(plant)
    else:
        from .link_io import open_fallback_links
        io = open_fallback_links(plant, link, protocol, lockstep=True)
    try:
        if closed_loop:
            runner = TrialRunner(scn, plant.frame, io, SimClock(0.1, plant.step), options, robots)
        else:
            clock = SimClock(0.1)
            frames = RecordedFrames(MotiveCsvSource(path), body_map, clock)
            opts = replace(options, stop_on_delivery=False, max_time_s=float("inf"))
            runner = TrialRunner(scn, frames, io, clock, opts, robots)
            try:
                return runner.run()
            finally:
                frames.close()
        return runner.run()
    finally:
        io.close()
