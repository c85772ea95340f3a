"""Where the robot routine drives robots and sees markers: a *rig*.

A rig has robots reachable by name over their links and a camera + tracker
that reports the floor pose of every candidate robot marker (registered as
its own body ``m<id>``, nominal mount: centred, aligned, at the marker
height -- so the reported pose is the marker's own pose).  The routine only
uses :meth:`observe`, :meth:`step`, :meth:`stop`, :meth:`clearance_m`.

* :class:`FallbackRig`: the pymunk plant with hidden wheel factors, driven
  through virtual e-pucks over e-puck links (lockstep, simulated time),
  rendered by the virtual camera with hidden marker mounts and a shuffled
  robot <-> marker id mapping, tracked by the ArUco tracker.
* :class:`LiveRig`: real robots (a :class:`hil.epuck_link.LinkGroup`) and a
  live camera (:class:`hil.sources.aruco_tracker.VideoFrameSource`), on wall
  time.
"""
from __future__ import annotations

import math
import time
import threading
from dataclasses import dataclass

import cv2
import numpy as np

from hil.limits import TICK_PERIOD_S
from hil.model import Arena, RobotSpec
from hil.sources.aruco_tracker import ArucoTracker, MarkerRegistry
from hil.sources.camera_model import MarkerMount

__all__ = ["HiddenMiscalibration", "FallbackRig", "LiveRig", "marker_body", "segment_clearance"]


def marker_body(marker_id: int) -> str:
    return f"m{int(marker_id)}"


def segment_clearance(p, q, points, radii) -> float:
    """Smallest distance from segment p-q to the discs (points, radii)."""
    if len(points) == 0:
        return math.inf
    p, q = np.asarray(p, float), np.asarray(q, float)
    pts = np.asarray(points, float).reshape(-1, 2)
    d = q - p
    L2 = float(d @ d)
    t = np.clip(((pts - p) @ d) / L2, 0, 1) if L2 > 0 else np.zeros(len(pts))
    near = p + t[:, None] * d
    return float(np.min(np.linalg.norm(pts - near, axis=1) - np.asarray(radii, float)))


@dataclass
class HiddenMiscalibration:
    """The fallback's hidden truth: per robot (link name) its marker id, marker
    mount and wheel factors (actual m/s per nominal m/s)."""

    marker_ids: dict[str, int]
    mounts: dict[str, MarkerMount]
    wheel_factors: np.ndarray          # (N, 2) left, right

    @staticmethod
    def random(names, seed: int = 0, first_id: int = 10, max_heading_deg: float = 15.0,
               max_offset_m: float = 0.010, factors=(0.9, 1.1), height_m: float = 0.05
               ) -> "HiddenMiscalibration":
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7]))
        n = len(names)
        ids = rng.permutation(np.arange(first_id, first_id + n))
        mounts = {}
        for nm in names:
            r = rng.uniform(0.3, 1.0) * max_offset_m
            a = rng.uniform(-math.pi, math.pi)
            h = math.radians(rng.uniform(0.3, 1.0) * max_heading_deg * rng.choice([-1, 1]))
            mounts[nm] = MarkerMount(r * math.cos(a), r * math.sin(a), h, height_m)
        wf = rng.uniform(factors[0], factors[1], size=(n, 2))
        return HiddenMiscalibration({nm: int(i) for nm, i in zip(names, ids)}, mounts, wf)


class _TrackedRig:
    """Shared: a tracker whose bodies are the candidate markers."""

    arena: Arena
    tracker: ArucoTracker
    candidate_ids: list[int]
    object_outline: np.ndarray | None = None
    robot_radius_m: float = 0.035

    def _poses(self, frame) -> dict[int, tuple[float, float, float]]:
        out = {}
        for mid in self.candidate_ids:
            b = frame.bodies.get(marker_body(mid))
            if b is not None and b.valid:
                out[mid] = (b.x, b.y, b.yaw)
        self.last_poses = out
        self.last_frame = frame
        return out

    def clearance_m(self, p, q, exclude_id: int | None = None) -> float:
        """Free distance for a robot centre moving p -> q: to other robots'
        markers, the object (tracked outline) and the arena walls."""
        pts, rad = [], []
        for mid, (x, y, _) in self.last_poses.items():
            if mid != exclude_id:
                pts.append((x, y))
                rad.append(2 * self.robot_radius_m + 0.02)
        ob = getattr(self, "last_frame", None)
        ob = None if ob is None else ob.bodies.get("object")
        if ob is not None and ob.valid and self.object_outline is not None:
            c, s = math.cos(ob.yaw), math.sin(ob.yaw)
            poly = self.object_outline @ np.array([[c, s], [-s, c]]) + [ob.x, ob.y]
            for a, b in zip(poly, np.roll(poly, -1, axis=0)):
                for t in np.linspace(0, 1, 12, endpoint=False):
                    pts.append(a + t * (b - a))
                    rad.append(self.robot_radius_m + 0.02)
        c = segment_clearance(p, q, pts, rad)
        w, h = self.arena.width_m / 2, self.arena.height_m / 2
        for x, y in (p, q):
            c = min(c, w - abs(x) - self.robot_radius_m - 0.02, h - abs(y) - self.robot_radius_m - 0.02)
        return c


class FallbackRig(_TrackedRig):
    """The fallback plant behind e-puck links, seen by the virtual camera.

    ``hidden`` holds the truth the routine must find (default: a random
    miscalibration from ``seed``: heading offsets up to 15 deg, marker offsets
    up to 10 mm, wheel factors 0.9..1.1, shuffled marker ids)."""

    def __init__(self, scn=None, n_robots: int | None = None, seed: int = 0,
                 hidden: HiddenMiscalibration | None = None, link: str = "loopback",
                 protocol: str = "epuck1-binary", dt_s: float | None = None, camera_settings=None,
                 first_id: int = 10):
        from hil.builder import control_period_s, robot_io, simulated_lab
        from hil.camera_tracking import CameraSettings, object_marker_mounts, virtual_camera
        from hil.limits import robot_names
        from hil.scenarios import get_scenario

        if scn is None:
            scn = get_scenario("real-robot", **({"n_robots": n_robots} if n_robots else {}))
        cs = camera_settings or CameraSettings()
        # the rig ticks at the controller's rate (the trial's, hil.builder)
        self.scn, self.spec = scn, scn.robot_spec
        self.dt_s = float(dt_s) if dt_s is not None else control_period_s(scn)
        self.arena = scn.arena
        self.robot_names = robot_names(scn.n_robots)
        self.hidden = hidden or HiddenMiscalibration.random(
            self.robot_names, seed, first_id=first_id, height_m=cs.marker_height_m)
        self.marker_height_m = cs.marker_height_m
        self.marker_side_m = cs.marker_side_m
        # the simulated lab and its virtual robots, as every fallback trial builds them
        _, self.plant = simulated_lab(scn, seed, wheel_factors=self.hidden.wheel_factors)
        self.io = robot_io(self.plant, link, protocol, lockstep=True, names=self.robot_names)
        mounts = object_marker_mounts(scn, cs.marker_height_m)
        self.object_outline = scn.obj.outline
        self.camera = virtual_camera((scn.arena.width_m, scn.arena.height_m), cs, seed=seed,
                                     robot_ids=self.hidden.marker_ids, robot_mounts=self.hidden.mounts,
                                     object_outline=scn.obj.outline, object_markers=mounts)
        # what the routine knows: the candidate robot marker ids, not who has which
        self.candidate_ids = sorted(self.hidden.marker_ids.values())
        reg = MarkerRegistry()
        for mid in self.candidate_ids:
            reg.add_robot(marker_body(mid), mid, side_m=cs.marker_side_m, height_m=cs.marker_height_m)
        reg.add_object("object", mounts, side_m=cs.object_marker_side_m)
        for fm in self.camera.corner_markers:
            reg.add_floor_marker(fm)
        self.tracker = ArucoTracker(reg, intrinsics=self.camera.intrinsics, arena=self.arena)
        self.tracker.calibrate_floor(self.camera.render(self._truth()))
        self.frames_rendered = 0

    def _truth(self):
        return self.plant.frame(self.robot_names)

    def observe(self) -> tuple[float, dict[int, tuple[float, float, float]]]:
        truth = self._truth()
        frame = self.tracker.process(self.camera.render(truth), t=truth.t)
        self.frames_rendered += 1
        return truth.t, self._poses(frame)

    def step(self, commands: dict[str, tuple[int, int]]):
        """Send the wheel commands (others: stop) through the links, let one
        control period pass in the plant, observe."""
        steps = np.array([commands.get(nm, (0, 0)) for nm in self.robot_names], int)
        self.io.command(steps)
        self.plant.step(self.dt_s)
        return self.observe()

    def stop(self) -> None:
        self.io.stop_all()

    def close(self) -> None:
        self.io.close()


class LiveRig(_TrackedRig):
    """Real robots and a live camera on wall time.

    ``group``: a connected :class:`hil.epuck_link.LinkGroup` whose link names
    are the robot names; ``source``: a :class:`VideoFrameSource` whose tracker
    registers each candidate marker as body ``m<id>`` (see
    :func:`candidate_registry`)."""

    def __init__(self, group, source, candidate_ids, arena: Arena, spec: RobotSpec,
                 robot_names, dt_s: float = TICK_PERIOD_S, marker_height_m: float = 0.05,
                 object_outline=None):
        self.group, self.source = group, source
        self.tracker = source.tracker
        self.candidate_ids = sorted(int(i) for i in candidate_ids)
        self.arena, self.spec, self.dt_s = arena, spec, float(dt_s)
        self.robot_names = list(robot_names)
        self.marker_height_m = marker_height_m
        self.object_outline = object_outline
        self._next = None
        # A live camera is read in a thread that keeps only the newest frame:
        # reading one buffered frame per tick would watch the robots through a
        # queue of old frames (seconds behind on an MJPEG stream, stamped "now").
        self._newest, self._used = None, -1
        self._cond = threading.Condition()
        self._reader = None
        if not getattr(source, "is_file", True):
            self._reader = threading.Thread(target=self._read_frames, name="camera-rig", daemon=True)
            self._reader.start()

    def _read_frames(self) -> None:
        while True:
            try:
                item = self.source.read()
            except (OSError, ValueError, cv2.error):
                item = None
            with self._cond:
                self._newest = item if item is not None else self._newest
                self._cond.notify_all()
            if item is None:
                return

    def _next_image(self, timeout_s: float = 2.0):
        if self._reader is None:
            return self.source.read()
        with self._cond:
            self._cond.wait_for(lambda: (self._newest is not None and self._newest[1] != self._used)
                                or not self._reader.is_alive(), timeout_s)
            item = self._newest
            if item is None or item[1] == self._used:
                return None
            self._used = item[1]
            return item

    @staticmethod
    def candidate_registry(candidate_ids, floor_markers, side_m=0.045, height_m=0.05) -> MarkerRegistry:
        reg = MarkerRegistry()
        for mid in candidate_ids:
            reg.add_robot(marker_body(mid), int(mid), side_m=side_m, height_m=height_m)
        for fm in floor_markers:
            reg.add_floor_marker(fm)
        return reg

    def observe(self):
        item = self._next_image()
        if item is None:
            raise OSError("the camera delivered no frame")
        t, idx, image = item
        return t, self._poses(self.tracker.process(image, t, idx))

    def step(self, commands):
        if self._next is None:
            self._next = time.monotonic()
        self.group.send_all({nm: commands.get(nm, (0, 0)) for nm in self.robot_names}, wait=False)
        self.last_command_t = time.monotonic()     # the frames' grab clock (VideoFrameSource)
        self._next += self.dt_s
        time.sleep(max(0.0, self._next - time.monotonic()))
        return self.observe()

    def stop(self) -> None:
        self.group.stop_all(wait_ack=True, timeout_s=0.5)

    def close(self) -> None:
        try:
            self.stop()
        finally:
            self.group.close()
            self.source.close()
            if self._reader is not None:
                self._reader.join(2.0)
