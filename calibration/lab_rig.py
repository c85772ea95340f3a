"""The robot routine's rig for a configured lab: the robots' own links and
the lab's own pose source, exactly as a hardware trial opens them.

* ``udp-json`` / ``natnet``: every configured robot's tracked body (rigid-body
  name or marker id) is a candidate; the routine drives one robot at a time
  (the others are sent stop every tick) and checks that the body that turns
  is the one the configuration gives that robot (a crossed link or a swapped
  rigid body is an error naming both).  Poses are the raw tracked poses (no
  calibrated mount applied), on wall time.
* ``camera``: the configured camera (``pose_source.device``) with the
  calibrated intrinsics and floor homography; candidates are the robots'
  ``marker_id`` values or ``markers.robot_ids`` (ids are found by driving).

Every way out (error, Ctrl-C, a lost link) ends in stop on every link:
:func:`calibration.robots.calibrate_robots` calls ``rig.stop()`` in a
``finally``, and :meth:`close` stops again before closing the links.
"""
from __future__ import annotations

import time

from hil.lab_config import LabConfig
from hil.model import Arena

from .errors import CalibrationError, LinkInterrupted

__all__ = ["SourceRig", "open_config_rig"]


class SourceRig:
    """Configured robots (links) and the configured non-camera pose source."""

    robot_radius_m = 0.035
    link_retries = 2            # a link that drops mid-routine: drive that robot again, at most twice

    def __init__(self, cfg: LabConfig, names=None, dt_s: float | None = None, connect_timeout_s: float = 5.0,
                 first_frame_timeout_s: float = 3.0):
        from hil.builder import hardware_period_s
        from hil.links import open_robot_links
        from hil.scenarios import ROBOT_SPECS
        from hil.sources.base import BodyMap
        from hil.sources.factory import open_pose_source
        from hil.sources.latest import LatestFrame
        from .rig import _TrackedRig

        names = list(names or [r.name for r in cfg.robots])
        if not names:
            raise CalibrationError("the lab configuration has no robots to calibrate")
        try:
            robots = [cfg.robot(n) for n in names]
        except KeyError as e:
            raise CalibrationError(f"no configured robot {e.args[0]!r}") from None
        # the rig ticks at the lab's rate, as its hardware trials do (hil.builder)
        self.cfg, self.robot_names = cfg, names
        self.dt_s = float(dt_s) if dt_s is not None else hardware_period_s(cfg)
        self.spec = ROBOT_SPECS[robots[0].spec]
        self.arena = Arena(cfg.arena.width_m, cfg.arena.height_m)
        self.marker_height_m = cfg.marker_settings.robot_height_m
        self.expected = {r.name: r.tracking_name() for r in robots}
        self.candidate_ids = sorted(self.expected.values())
        obj = cfg.object
        from hil.model import ObjectSpec
        size = obj.size if obj.shape == "rectangle" else (obj.size[0] if obj.size else None)
        self.object_outline = ObjectSpec.make(obj.shape, size, obj.mass_kg, obj.friction, obj.vertices).outline
        self._clearance = _TrackedRig.clearance_m
        self.last_poses, self.last_frame = {}, None
        self.group = self.latest = None
        try:
            ident = {t: t for t in self.candidate_ids}
            ident[obj.tracking_name()] = "object"
            try:
                src = open_pose_source(cfg)
            except (ValueError, OSError) as e:
                raise CalibrationError(f"pose_source: cannot open the {cfg.pose_source.kind} source: {e}") from None
            self.latest = LatestFrame(src, BodyMap(ident), cfg.pose_source.stale_after_s)
            try:
                self.group = open_robot_links(robots, connect_timeout_s)
            except (ConnectionError, OSError, ValueError) as e:
                raise CalibrationError(f"robot links: {e}") from None
            if not self.latest.wait_first(first_frame_timeout_s):
                raise CalibrationError(f"no poses from the {cfg.pose_source.kind} source on "
                                       f"{cfg.pose_source.host}:{cfg.pose_source.port}")
        except BaseException:
            self.close()
            raise
        self._t0 = time.monotonic()
        self._next = None

    def clearance_m(self, p, q, exclude_id=None) -> float:
        return self._clearance(self, p, q, exclude_id)

    def observe(self):
        f = self.latest()
        self.last_frame = f
        self.last_poses = {n: (b.x, b.y, b.yaw) for n, b in f.bodies.items()
                           if n in self.expected.values() and b.valid}
        now = time.monotonic()
        newest, t_recv = self.latest.newest_received()
        # stamped when the frame arrived (not when it is read: up to a pose period later)
        t = t_recv if newest is f and f.bodies and 0 < t_recv <= now else now
        return t - self._t0, dict(self.last_poses)

    def step(self, commands):
        if self._next is None:
            self._next = time.monotonic()
        lost = self.group.lost()
        if lost:
            raise LinkInterrupted(f"link lost to {', '.join(lost)}")
        self.group.send_all({nm: commands.get(nm, (0, 0)) for nm in self.robot_names}, wait=False)
        self.last_command_t = time.monotonic() - self._t0    # observe()'s time base
        self._next += self.dt_s
        now = time.monotonic()
        if self._next < now:            # late: start the next tick from now, never a burst of short ones
            self._next = now + self.dt_s
        time.sleep(max(0.0, self._next - now))
        return self.observe()

    def recover(self, timeout_s: float = 5.0):
        """After a dropped link: stop everyone, wait until every link is back
        (a reconnection sends stop first), let the robots settle; observe."""
        self.stop()
        if not self.group.wait_connected(timeout_s):
            raise CalibrationError("robot links did not come back: " + ", ".join(
                f"{n} {s}" for n, s in self.group.states().items() if s != "connected"))
        self.stop()
        time.sleep(0.3)
        self._next = None
        return self.observe()

    def stop(self) -> None:
        if self.group is not None:
            self.group.stop_all(wait_ack=True, timeout_s=0.5)

    def close(self) -> None:
        if self.group is not None:
            try:
                self.stop()
            finally:
                self.group.close()          # sends stop again on each link
                self.group = None
        if self.latest is not None:
            self.latest.close()
            self.latest = None


def _ids(text) -> list[int]:
    out = []
    for part in str(text or "").split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-")
            out += list(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def _camera_rig(cfg: LabConfig, names, marker_ids=None):
    from hil.links import open_robot_links
    from hil.scenarios import ROBOT_SPECS
    from hil.sources.aruco_tracker import ArucoTracker, VideoFrameSource
    from .lab_config import read_camera_file
    from .rig import LiveRig
    if cfg.camera is None or not cfg.camera.intrinsics or not cfg.camera.floor:
        raise CalibrationError("camera.intrinsics / camera.floor: calibrate the camera and the arena first")
    if not cfg.pose_source.device:
        raise CalibrationError("pose_source.device: the camera to watch the robots (index, URL or file)")
    robots = [cfg.robot(n) for n in names]
    mk = cfg.marker_settings
    cand = list(marker_ids or []) or _ids(mk.robot_ids or "") or \
        [r.marker_id for r in robots if r.marker_id is not None]
    if not cand:
        raise CalibrationError("markers.robot_ids: give the robot marker ids in use (e.g. 10-14)")
    side, height = mk.robot_side_m, mk.robot_height_m
    reg = LiveRig.candidate_registry(cand, cfg.floor_markers(), side, height)
    tracker = ArucoTracker(reg, read_camera_file(cfg.checked_file("camera.intrinsics"), "camera.intrinsics", "intrinsics"),
                           read_camera_file(cfg.checked_file("camera.floor"), "camera.floor", "floor"),
                           (cfg.arena.width_m, cfg.arena.height_m),
                           dictionary=mk.dictionary)
    dev = cfg.pose_source.device
    source = VideoFrameSource(int(dev) if dev.isdigit() else dev, tracker).open()
    try:
        group = open_robot_links(robots)
    except (ConnectionError, OSError, ValueError) as e:
        source.close()
        raise CalibrationError(f"robot links: {e}") from None
    from hil.builder import hardware_period_s
    return LiveRig(group, source, cand, Arena(cfg.arena.width_m, cfg.arena.height_m),
                   ROBOT_SPECS[robots[0].spec], names, dt_s=hardware_period_s(cfg), marker_height_m=height)


def open_config_rig(cfg: LabConfig, names=None, marker_ids=None):
    """The rig for the configured lab (see module doc)."""
    kind = cfg.pose_source.kind
    if kind == "none":
        raise CalibrationError("pose_source: the lab configuration has no pose source to watch the robots")
    if kind == "camera":
        return _camera_rig(cfg, list(names or [r.name for r in cfg.robots]), marker_ids)
    return SourceRig(cfg, names)
