"""A lab simulator that looks like hardware from the server's side.

The pymunk plant runs in real time (20 ms physics steps paced by the wall
clock) in a thread; each robot is a virtual e-puck served on its own pty
(the lab configuration names the pty path as the robot's port, exactly as
``/dev/rfcomm0``); poses go out as JSON datagrams over loopback UDP, the
``udp-json`` pose source of :mod:`hil.sources.udp_json`::

    {"t": 12.34, "frame": 1234, "bodies": {"epuck1": [x, y, yaw], "object": [x, y, yaw]}}

Like a real e-puck, a virtual robot keeps its last wheel speeds when the
server goes away: only a stop command stops it.

Hidden miscalibration (what a real lab has and only ``hil calibrate robots``
recovers): per robot the tracked pose is the marker's / rigid body's, not the
wheel axis' (an offset in the robot frame and a heading offset), and each
wheel turns at a factor of its nominal speed.  Seeded (``miscalibration:
{seed: 3}`` or ``--miscalibrate 3``); a robot's ``hidden:`` entry sets its own
values.  The lab configuration the twin writes holds none of it.

Reset: ``POST http://127.0.0.1:PORT/reset`` (``twin.reset_url`` in the lab
configuration it writes; the server asks for it before every hardware trial)
stops every robot and puts robots and object back at their start poses;
its answer gives the object's pose (``"object": [x, y, yaw]``), and no pose
read before it leaves the twin afterwards (a datagram, a NatNet frame, a
camera frame).  ``GET /state`` shows the true poses and the hidden values.

World description (dict or YAML file; validated as typed settings,
:class:`sim_fallback.world_settings.WorldSettings`: unknown keys and values out
of bounds are refused, naming the field)::

    arena: {width_m: 2.0, height_m: 2.0}
    object: {shape: rectangle, size: [0.14, 0.48], mass_kg: 0.55, friction: 0.5,
             pose: [-0.45, 0, 0], tracking: object}
    robots:
      - {name: e1, tracking: epuck1, pose: [-0.8, 0.3, 0.0], protocol: epuck1-binary,
         hidden: {marker_offset_m: [0.004, -0.002], heading_offset_rad: 0.1, wheel_factors: [0.95, 1.04]}}
      - {name: e2, tracking: epuck2, pose: [-0.8, 0.0, 0.0], protocol: epuck2-wifi,
         radio: ideal}                      # per-robot radio (default: the world's)
    poses_to: [127.0.0.1, 5005]
    pose_rate_hz: 50
    miscalibration: {seed: 3, max_offset_m: 0.01, max_heading_deg: 15, wheel_factors: [0.9, 1.1]}
    reset_port: 0            # the reset / state HTTP endpoint on 127.0.0.1 (0: any free port)
    radio: realistic                        # ideal | realistic (sim_fallback/radio.py)
    radio_seed: 0
    wifi_port: 1000                         # each WiFi robot on its own 127.0.0.x (0: any free port)
    motor_quantisation: false               # true: e-puck1 wheels at 10000/floor(10000/v) (the firmware)

Protocols: epuck1-text / epuck1-binary / epuck2 are served on a pty each (as
``/dev/rfcommN``); epuck2-wifi robots are TCP servers, the k-th on
127.0.0.(10+k):``wifi_port``, streaming sensor packets like the firmware.

In-process (tests)::

    sim = LabSim(world); sim.start(); sim.ports  # {name: "/dev/pts/7"}
    sim.lab_config(pose_port=5005)               # a lab configuration dict for the server
    sim.close()

Pose sources (``--pose-source``, or ``pose_source=`` in-process) -- what a
real lab presents, on loopback only:

* ``udp-json`` (default): the JSON datagrams above;
* ``natnet``: a NatNet 3.1 server (:mod:`sim_fallback.natnet_server`) at
  ``natnet_rate_hz`` (world; default 120, Motive's usual rate),
  one rigid body per robot (ids 1..N, named by their tracking names) and the
  object (id N+1), in Motive's Y-up coordinates;
* ``camera``: the overhead camera (:class:`sim_fallback.virtual_camera.VirtualCamera`:
  floor markers at the arena corners, a marker on each robot (ids 10..) and
  on the object (id 60), lens distortion, blur, noise) as an MJPEG stream on
  ``http://127.0.0.1:PORT/stream.mjpg`` (:mod:`sim_fallback.camera_stream`).
  World section ``camera: {dictionary: DICT_4X4_100, fps: 10, image_size:
  [1920, 1080], robot_side_m: 0.045, latency_s: 0}`` (``latency_s``: each
  frame leaves that long after the world was read, as an IP camera's delay).  ``--write-lab`` also writes the
  camera's intrinsics and floor homography (its factory calibration) next to
  the lab file; ``hil calibrate arena`` can replace the floor file.

As a process::

    python -m sim_fallback.lab_sim [world.yaml] [--robots 5] [--miscalibrate 3] [--pose-source udp-json|natnet|camera] [--realtime] --write-lab lab.yaml

prints ``{"ports": {...}, "reset_url": "..."}`` on one line once serving,
writes a lab configuration for ``hil serve --config lab.yaml`` (atomically,
the one model of :mod:`hil.lab_config`, with ``twin.reset_url``) and runs
until SIGTERM / Ctrl-C.  Other code (a camera or NatNet front end) renders
what a tracker sees with :meth:`LabSim.marker_pose` (the hidden mount).  This module imports nothing from the controller.
"""
from __future__ import annotations

import argparse
import collections
import json
import math
import signal
import socket
import sys
import threading
import time

import numpy as np

from hil.sources.udp_json import read_pose_key, sign_pose_datagram
from hil.model import EPUCK1, BodyPose
from hil.limits import MARKER_DICTIONARY, twin_robot_name, twin_tracking_name
from sim_fallback.plant import LAB_CONSTANTS, Plant, PlantSettings, with_lab_constants
from sim_fallback.radio import RADIO_PROFILES, radio_for
from sim_fallback.world_settings import FIRMWARE, WorldSettings, parse_world
from sim_fallback.realtime import run_as_hardware
from sim_fallback.server_loop import ServerLoop
from sim_fallback.virtual_epuck import VirtualEpuck, serve_pty, serve_tcp

WIFI_HOST_BASE = 10          # WiFi robot k listens on 127.0.0.(10 + k), port wifi_port (1000)
POSE_SOURCES = ("udp-json", "natnet", "camera")


class _LoggedWheels:
    """The plant's wheel port, logging every (monotonic time, left, right) it is given."""

    def __init__(self, port, log):
        self.port, self.log = port, log

    def set_wheel_speeds(self, left, right):
        self.log.append((time.monotonic(), float(left), float(right)))
        self.port.set_wheel_speeds(left, right)

    def wheel_steps(self):
        return self.port.wheel_steps()


PLANT_KEYS = LAB_CONSTANTS


def plant_settings(spec: dict | None) -> PlantSettings:
    """The twin's hidden plant constants (world ``plant:``; the object's ground friction is
    ``object.friction``); never written into the lab file, so only a sim-to-real fit finds them."""
    if not spec:
        return PlantSettings()
    if not isinstance(spec, dict) or set(spec) - set(PLANT_KEYS):
        raise ValueError(f"plant: a mapping of {', '.join(PLANT_KEYS)}; got {spec!r}")
    for k, v in spec.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 <= float(v) <= 10):
            raise ValueError(f"plant.{k}: a number in [0, 10], got {v!r}")
    return with_lab_constants(PlantSettings(), EPUCK1.axle_m, spec)


class ScriptedOperator:
    """A person who puts the object back at its start pose (for campaign tests
    with ``reset by: operator``): once every robot has stood still (commanded
    0, 0) with the object more than ``tolerance_m`` from its start for
    ``delay_s`` of plant time, and no robot stands where it goes, the object
    is lifted there (only the object: the robots stay where they are; this is
    not the twin's ``POST /reset``).  ``step(dt)`` runs with the plant's steps
    (the twin's physics loop, or a simulated clock's advance)."""

    def __init__(self, plant: Plant, start: tuple[float, float, float], delay_s: float = 3.0,
                 tolerance_m: float = 0.02):
        self.plant, self.start, self.delay_s, self.tolerance_m = plant, tuple(start), float(delay_s), tolerance_m
        self._idle_s = 0.0
        self.placements = 0

    def _start_is_clear(self) -> bool:
        """No robot's disc overlaps the object's outline at its start pose."""
        from hil.model import transform
        v = transform(self.plant.obj.outline, *self.start)
        a, b = v, np.roll(v, -1, axis=0)
        r = self.plant.spec.radius_m + 0.005
        for x, y, _ in self.plant.robot_states():
            p = np.array([x, y])
            ab, ap = b - a, p - a
            t = np.clip(np.sum(ap * ab, axis=1) / np.sum(ab * ab, axis=1), 0.0, 1.0)
            if np.hypot(*(a + t[:, None] * ab - p).T).min() < r:
                return False
            cross = ab[:, 0] * ap[:, 1] - ab[:, 1] * ap[:, 0]       # inside a ccw outline: all >= 0
            if (cross >= 0).all():
                return False
        return True

    def step(self, dt: float) -> None:
        p = self.plant
        ox, oy, _ = p.object_state()
        still = all(p.commanded(i) == (0.0, 0.0) for i in range(p.n))
        away = math.hypot(ox - self.start[0], oy - self.start[1]) > self.tolerance_m
        self._idle_s = self._idle_s + dt if (still and away) else 0.0
        if self._idle_s >= self.delay_s and self._start_is_clear():
            ob = p.object_body
            ob.position, ob.angle = (self.start[0], self.start[1]), self.start[2]
            ob.velocity, ob.angular_velocity = (0.0, 0.0), 0.0
            p.space.reindex_shapes_for_body(ob)
            self._idle_s = 0.0
            self.placements += 1


class LabSim:
    def __init__(self, world: "dict | WorldSettings", settings: PlantSettings = PlantSettings(),
                 pose_key_file: str | None = None, pose_source: str = "udp-json"):
        if pose_source not in POSE_SOURCES:
            raise ValueError(f"pose_source must be one of {POSE_SOURCES}, got {pose_source!r}")
        self.pose_source = pose_source
        # typed, validated settings (WorldError naming the field); the dict keeps only the keys given
        self.world_settings = parse_world(world)
        world = self.world_settings.as_world()
        self.natnet = None   # the NatNet server (pose_source natnet)
        self.camera = None   # the virtual camera and its stream (pose_source camera)
        self.camera_stream = None
        self.world = world
        self.pose_key_file = pose_key_file
        self._pose_key = read_pose_key(pose_key_file) if pose_key_file is not None else None
        ws = self.world_settings          # the one description of the simulated lab (the builders' too)
        self.arena = ws.arena_spec()
        o = world["object"]
        self.obj = ws.object_spec()
        self.object_tracking = str(o.get("tracking", "object"))
        self.robots_cfg = list(world["robots"])
        poses = ws.robot_poses()
        self.radio = str(world.get("radio", "realistic"))
        self.radio_seed = int(world.get("radio_seed", 0))
        self.wifi_port = int(world.get("wifi_port", 1000))
        for r in self.robots_cfg:
            if r.get("protocol", "epuck1-binary") not in FIRMWARE:
                raise ValueError(f"robot {r.get('name')!r}: protocol must be one of {sorted(FIRMWARE)}")
            if str(r.get("radio", self.radio)) not in RADIO_PROFILES:
                raise ValueError(f"robot {r.get('name')!r}: radio must be one of {list(RADIO_PROFILES)}")
        self.hidden = ws.hidden()
        wf = ws.wheel_factors()
        self.start_poses = poses.copy()
        self.object_start = ws.object_pose()
        settings = ws.plant_settings(settings)        # the world's hidden plant constants (``plant:``)
        self.plant = Plant(self.arena, self.obj, self.object_start, poses, ws.robot_spec(), settings,
                           wheel_factors=wf)
        self.resets = 0
        op = world.get("operator")           # a scripted operator (campaign tests): {delay_s: 3}
        self.operator = (ScriptedOperator(self.plant, self.object_start, float(op.get("delay_s", 3.0)))
                         if op else None)
        self._loop_t0, self._steps, self.physics_behind_max_s = 0.0, 0, 0.0
        self.reset_port = int(world.get("reset_port", 0))
        self._http = None
        self.dt = settings.physics_dt_s
        host, port = world.get("poses_to", ["127.0.0.1", 5005])
        self.poses_to = (str(host), int(port))
        self.pose_period_s = 1.0 / float(world.get("pose_rate_hz", 50))
        self.speed_log = {r["name"]: collections.deque(maxlen=100_000) for r in self.robots_cfg}
        self.loop = ServerLoop("lab-sim-robots")
        self.robots: dict[str, VirtualEpuck] = {}
        self.servers = {}
        self.ports: dict[str, str] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.frames_sent = 0
        self._thread = threading.Thread(target=self._run, name="lab-sim", daemon=True)

    def start(self) -> "LabSim":
        for i, r in enumerate(self.robots_cfg):
            name = r["name"]
            wheels = _LoggedWheels(self.plant.wheel_port(i), self.speed_log[name])
            protocol = r.get("protocol", "epuck1-binary")
            radio = radio_for(str(r.get("radio", self.radio)), protocol, self.radio_seed * 1000 + i)
            # a short command history: a long one (10 robots x 100k entries of
            # small objects) makes the garbage collector freeze the whole twin
            # for ~0.5 s once it is full, which every link sees as lost
            # e-puck1 speed quantisation (the firmware's stepper timer) only when the
            # world asks for it: `hil calibrate robots` does not model it yet and
            # would misread the hidden wheel factors by up to ~4 %
            quant = bool(r.get("motor_quantisation", self.world.get("motor_quantisation", False)))
            robot = VirtualEpuck(wheels, protocol=FIRMWARE[protocol], name=name, radio=radio,
                                 history_len=5000, motor_quantisation=quant)
            self.robots[name] = robot
            if protocol == "epuck2-wifi":
                k = sum(1 for q in self.robots_cfg[:i] if q.get("protocol") == "epuck2-wifi")
                srv = serve_tcp(robot, self.wifi_port, self.loop, host=f"127.0.0.{WIFI_HOST_BASE + k}")
                self.servers[name] = srv
                self.ports[name] = srv.url
            else:
                srv = serve_pty(robot, self.loop)
                self.servers[name] = srv
                self.ports[name] = srv.path
        if self.pose_source == "natnet":
            self._start_natnet()
        elif self.pose_source == "camera":
            self._start_camera()
        self._http = _serve_http(self, self.reset_port)
        self.reset_port = self._http.server_address[1]
        self._thread.start()
        return self

    # ---------------------------------------------------- pose outputs
    def _floor_poses(self) -> dict[str, tuple[float, float, float]]:
        with self._lock:
            states = self.plant.robot_states()
            ox, oy, oa = self.plant.object_state()
        out = {str(r.get("tracking", r["name"])): tuple(float(v) for v in self.marker_pose(i, x, y, a))
               for i, (r, (x, y, a)) in enumerate(zip(self.robots_cfg, states))}
        out[self.object_tracking] = (float(ox), float(oy), float(oa))
        return out

    def natnet_ids(self) -> dict[str, int]:
        """Tracking name -> NatNet rigid-body id (robots 1..N, the object N+1)."""
        ids = {str(r.get("tracking", r["name"])): i + 1 for i, r in enumerate(self.robots_cfg)}
        ids[self.object_tracking] = len(self.robots_cfg) + 1
        return ids

    def _start_natnet(self) -> None:
        from sim_fallback.natnet_server import NatNetServer, floor_bodies_to_natnet
        ids = self.natnet_ids()
        self.natnet = NatNetServer(lambda: floor_bodies_to_natnet(self._floor_poses(), ids),
                                   {i: n for n, i in ids.items()},
                                   command_port=int(self.world.get("natnet_port", 0)),
                                   rate_hz=float(self.world.get("natnet_rate_hz", 120.0))).start()

    def camera_marker_ids(self) -> dict[str, int]:
        """Robot name -> marker id (10..), and the object's (60)."""
        ids = {r["name"]: int(r.get("marker_id", 10 + i)) for i, r in enumerate(self.robots_cfg)}
        ids["object"] = int(self.world["object"].get("marker_id", 60))
        return ids

    def _start_camera(self) -> None:
        from hil.sources.camera_model import MarkerMount
        from sim_fallback.camera_stream import MjpegStream
        from sim_fallback.virtual_camera import BodyMarker, ImageEffects, VirtualCamera
        c = dict(self.world.get("camera") or {})
        ids = self.camera_marker_ids()
        height = float(c.get("robot_height_m", 0.05))
        self.camera_settings = {"dictionary": str(c.get("dictionary", MARKER_DICTIONARY)),
                                "robot_side_m": float(c.get("robot_side_m", 0.045)),
                                "robot_height_m": height,
                                "object_side_m": float(c.get("object_side_m", 0.05))}
        from hil.sources.aruco_tracker import DICTIONARY_NAMES
        self.camera = VirtualCamera(
            arena_size=(self.arena.width_m, self.arena.height_m),
            image_size=tuple(c.get("image_size", (1920, 1080))),
            dist=c.get("distortion", (-0.15, 0.03, 0.001, -0.001, 0.0)),
            dictionary=DICTIONARY_NAMES[self.camera_settings["dictionary"]],
            robot_ids={r["name"]: ids[r["name"]] for r in self.robots_cfg},
            robot_mounts={r["name"]: MarkerMount(*self.hidden[r["name"]]["marker_offset_m"],
                                                 self.hidden[r["name"]]["heading_offset_rad"], height)
                          for r in self.robots_cfg},   # the hidden miscalibration
            robot_marker_side_m=self.camera_settings["robot_side_m"], robot_height_m=height,
            object_name="object", object_outline=self.obj.outline,
            object_markers=[BodyMarker(ids["object"], MarkerMount(0.0, 0.0, 0.0, height),
                                       self.camera_settings["object_side_m"])],
            effects=ImageEffects(blur_sigma_px=float(c.get("blur_sigma_px", 1.0)),
                                 noise_sigma=float(c.get("noise_sigma", 3.0))),
            supersample=int(c.get("supersample", 2)), seed=int(c.get("seed", 0)))
        cam_lock = threading.Lock()

        def render():
            with self._lock:
                states = self.plant.robot_states()
                ox, oy, oa = self.plant.object_state()
            bodies = {r["name"]: BodyPose(float(x), float(y), float(a))
                      for r, (x, y, a) in zip(self.robots_cfg, states)}
            bodies["object"] = BodyPose(float(ox), float(oy), float(oa))
            with cam_lock:
                return self.camera.render(bodies)
        self.camera_stream = MjpegStream(render, port=int(c.get("port", 0)), fps=float(c.get("fps", 10.0)),
                                         latency_s=float(c.get("latency_s", 0.0))).start()

    def write_camera_files(self, lab_path: str) -> dict:
        """The virtual camera's intrinsics and floor homography next to ``lab_path``;
        returns the lab configuration's ``camera:`` section."""
        import os
        stem = os.path.splitext(lab_path)[0]
        intr, floor = stem + ".camera.yaml", stem + ".floor.yaml"
        self.camera.intrinsics.save(intr)
        self.camera.floor_homography().save(floor)
        return {"intrinsics": os.path.abspath(intr), "floor": os.path.abspath(floor)}

    @property
    def reset_url(self) -> str:
        return f"http://127.0.0.1:{self.reset_port}/reset"

    def reset(self) -> dict:
        """Stop every robot; robots and object back at their start poses, at rest."""
        with self._lock:
            for robot in self.robots.values():
                robot.wheels.set_wheel_speeds(0.0, 0.0)
                robot.speeds = (0, 0)
            p = self.plant
            p.set_all_wheel_speeds(np.zeros((p.n, 2)))
            bodies = list(zip(p.robot_bodies, p.control_bodies, self.start_poses))
            ox, oy, oa = self.object_start
            for body, ctrl, (x, y, a) in bodies:
                for b in (body, ctrl):
                    b.position, b.angle = (float(x), float(y)), float(a)
                    b.velocity, b.angular_velocity = (0.0, 0.0), 0.0
                p.space.reindex_shapes_for_body(body)
            ob = p.object_body
            ob.position, ob.angle = (ox, oy), oa
            ob.velocity, ob.angular_velocity = (0.0, 0.0), 0.0
            p.space.reindex_shapes_for_body(ob)
            self.resets += 1
            t = p.time_s
        if self.camera_stream is not None:
            self.camera_stream.discard_before()    # no frame rendered before the reset is served
        # where the object is now, in the floor frame the pose sources report: the
        # server waits for a frame that shows it there (never a pose from before)
        return {"reset": True, "resets": self.resets, "t": t, "object": [ox, oy, oa]}

    def state(self) -> dict:
        with self._lock:
            states = self.plant.robot_states().tolist()
            obj = list(self.plant.object_state())
            behind = (time.monotonic() - self._loop_t0 - self._steps * self.dt) if self._loop_t0 else None
        return {"robots": {r["name"]: s for r, s in zip(self.robots_cfg, states)}, "object": obj,
                "commanded": self.commanded(), "hidden": self.hidden, "resets": self.resets,
                "physics_behind_s": behind, "physics_behind_max_s": self.physics_behind_max_s,
                "speed_log": {n: list(log)[-400:] for n, log in self.speed_log.items()}}

    def marker_pose(self, i: int, x: float, y: float, a: float) -> tuple[float, float, float]:
        """What a tracker sees of robot i at wheel-axis pose (x, y, a): its marker."""
        h = self.hidden[self.robots_cfg[i]["name"]]
        ox, oy = h["marker_offset_m"]
        c, s = math.cos(a), math.sin(a)
        yaw = a + h["heading_offset_rad"]
        return x + c * ox - s * oy, y + s * ox + c * oy, math.atan2(math.sin(yaw), math.cos(yaw))

    # ---------------------------------------------------------------- loop
    def _run(self) -> None:
        t0 = self._loop_t0 = time.monotonic()
        k = 0
        next_pose = t0
        while not self._stop.is_set():
            with self._lock:
                self.plant.step(self.dt)
                if self.operator is not None:
                    self.operator.step(self.dt)
                k = self._steps = k + 1
            self.physics_behind_max_s = max(self.physics_behind_max_s, time.monotonic() - t0 - k * self.dt)
            now = time.monotonic()
            if now >= next_pose and self.pose_source == "udp-json":
                self._send_poses()
                next_pose += self.pose_period_s
                if next_pose < now:
                    next_pose = now + self.pose_period_s
            delay = t0 + k * self.dt - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)

    def _send_poses(self) -> None:
        with self._lock:
            states = self.plant.robot_states()
            ox, oy, oa = self.plant.object_state()
            t = self.plant.time_s
            resets = self.resets
        bodies = {str(r.get("tracking", r["name"])): [float(v) for v in self.marker_pose(i, x, y, a)]
                  for i, (r, (x, y, a)) in enumerate(zip(self.robots_cfg, states))}
        bodies[self.object_tracking] = [float(ox), float(oy), float(oa)]
        msg = json.dumps({"t": round(t, 6), "frame": self.frames_sent, "bodies": bodies}).encode()
        if self._pose_key is not None:
            msg = sign_pose_datagram(msg, self._pose_key)
        with self._lock:
            if self.resets != resets:   # read before a reset that came meanwhile: drop it
                return
            try:                        # sent under the lock: no datagram read before a
                self._sock.sendto(msg, self.poses_to)     # reset leaves after it
                self.frames_sent += 1
            except OSError:
                pass

    # -------------------------------------------------------------- queries
    def commanded(self) -> dict[str, tuple[float, float]]:
        return {r["name"]: self.plant.commanded(i) for i, r in enumerate(self.robots_cfg)}

    def robot_states(self) -> np.ndarray:
        with self._lock:
            return self.plant.robot_states()

    def stopped_at(self, since: float) -> dict[str, float | None]:
        """Per robot: the first time at or after ``since`` its wheels were set to 0, 0."""
        out = {}
        for name, log in self.speed_log.items():
            out[name] = next((t for t, l, r in list(log) if t >= since and l == 0 and r == 0), None)
        return out

    def lab_config(self, pose_port: int | None = None, **extra) -> dict:
        """A lab configuration (for :mod:`hil.lab_config`) naming this sim's ptys."""
        o = self.world["object"]
        cfg = {
            "name": "lab-sim",
            "arena": {"width_m": self.arena.width_m, "height_m": self.arena.height_m},
            "objects": [{"name": "object", "rigid_body": self.object_tracking,
                         "shape": o.get("shape", "rectangle"), "size": o.get("size", [0.14, 0.48]),
                         "mass_kg": o.get("mass_kg", 0.55), "friction": o.get("friction", 0.5),
                         "pose": list(o.get("pose", (0, 0, 0)))}],
            "robots": [{"name": r["name"], "rigid_body": str(r.get("tracking", r["name"])),
                        "protocol": r.get("protocol", "epuck1-binary"), "port": self.ports[r["name"]]}
                       for r in self.robots_cfg],
            "pose_source": {"kind": "udp-json", "host": "127.0.0.1",
                            "port": int(pose_port if pose_port is not None else self.poses_to[1])},
        }
        if self._http is not None:
            cfg["twin"] = {"reset_url": self.reset_url}
        if self.pose_key_file is not None:
            cfg["pose_source"]["key_file"] = self.pose_key_file
        if self.pose_source == "natnet":
            cfg["pose_source"] = {"kind": "natnet", "server_address": "127.0.0.1",
                                  "local_interface": "127.0.0.1", "multicast": False,
                                  "command_port": self.natnet.command_port}
        elif self.pose_source == "camera":
            ids = self.camera_marker_ids()
            for r in cfg["robots"]:
                del r["rigid_body"]
                r["marker_id"] = ids[r["name"]]
            del cfg["objects"][0]["rigid_body"]
            cfg["objects"][0]["marker_id"] = ids["object"]
            cfg["pose_source"] = {"kind": "camera", "device": self.camera_stream.url}
            cfg["markers"] = {k: self.camera_settings[k] for k in
                              ("dictionary", "robot_side_m", "robot_height_m", "object_side_m")}
            cfg["arena"]["floor_markers"] = [
                {"id": fm.marker_id, "x": fm.x, "y": fm.y, "yaw": fm.yaw, "side_m": fm.side_m}
                for fm in self.camera.corner_markers]
        cfg.update(extra)
        return cfg

    def close(self) -> None:
        self._stop.set()
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
        if self._thread.is_alive():
            self._thread.join(2.0)
        if self.natnet is not None:
            self.natnet.close()
        if self.camera_stream is not None:
            self.camera_stream.close()
        for srv in self.servers.values():
            srv.close()
        self.loop.close()
        self._sock.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


def _serve_http(sim: LabSim, port: int):
    """The twin's control endpoint on 127.0.0.1 (POST /reset, GET /state) in a daemon thread."""
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    class Handler(BaseHTTPRequestHandler):
        def _send(self, code: int, body: dict) -> None:
            data = json.dumps(body).encode()
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def do_POST(self):
            n = int(self.headers.get("Content-Length") or 0)
            if n > 0:
                self.rfile.read(min(n, 65536))
            if self.headers.get("Origin") is not None:      # never from a web page
                return self._send(403, {"detail": "cross-origin request refused"})
            if self.path.split("?")[0] == "/reset":
                return self._send(200, sim.reset())
            self._send(404, {"detail": "POST /reset"})

        def do_GET(self):
            if self.path.split("?")[0] == "/state":
                return self._send(200, sim.state())
            self._send(404, {"detail": "GET /state"})

        def log_message(self, *a):
            pass

    srv = ThreadingHTTPServer(("127.0.0.1", port), Handler)
    srv.daemon_threads = True
    threading.Thread(target=srv.serve_forever, name="lab-sim-http", daemon=True).start()
    return srv


def default_world(n_robots: int = 5, pose_port: int = 5005, protocol: str = "epuck1-binary") -> dict:
    """The paper's real-robot setting, robots in a column left of the object."""
    robots = []
    for i in range(n_robots):
        y = -0.6 + 1.2 * (i + 0.5) / n_robots
        robots.append({"name": twin_robot_name(i), "tracking": twin_tracking_name(i), "pose": [-0.8, y, 0.0],
                       "protocol": protocol})
    return {"arena": {"width_m": 2.0, "height_m": 2.0},
            "object": {"shape": "rectangle", "size": [0.14, 0.48], "mass_kg": 0.55, "friction": 0.5,
                       "pose": [-0.45, 0.0, 0.0], "tracking": "object"},
            "robots": robots, "poses_to": ["127.0.0.1", pose_port], "pose_rate_hz": 50}


def main(argv=None) -> int:
    import yaml
    p = argparse.ArgumentParser(prog="python -m sim_fallback.lab_sim",
                                description="a lab simulator: virtual e-pucks on ptys, poses over UDP")
    p.add_argument("world", nargs="?", help="world YAML (default: the real-robot setting)")
    p.add_argument("--robots", type=int, default=5)
    p.add_argument("--pose-port", type=int, default=5005)
    p.add_argument("--pose-source", choices=POSE_SOURCES, default="udp-json",
                   help="what the lab presents: JSON datagrams (udp-json), a NatNet server "
                        "(natnet), or an MJPEG camera stream (camera); all on 127.0.0.1")
    p.add_argument("--write-lab", help="write a lab configuration for `hil serve --config`")
    p.add_argument("--miscalibrate", type=int, metavar="SEED",
                   help="hidden per-robot miscalibration (marker offset, heading offset, wheel factors) "
                        "drawn from SEED; only `hil calibrate robots` recovers it")
    p.add_argument("--reset-port", type=int, default=None,
                   help="port of the reset endpoint on 127.0.0.1 (default: any free port)")
    p.add_argument("--pose-key-file", help="sign the pose datagrams with the key in this file "
                                           "(the lab configuration then names it)")
    p.add_argument("--operator-delay", type=float, default=None, metavar="S",
                   help="a scripted operator puts the object back at its start pose once the robots "
                        "have stood still for S s with it elsewhere (campaigns with reset by operator)")
    p.add_argument("--radio", choices=RADIO_PROFILES, help="every robot's radio (default: the world's, "
                                                      "else realistic)")
    p.add_argument("--realtime", action="store_true",
                   help="run as hardware does: every thread of the twin in the real-time round-robin "
                        "class, so other load on the machine cannot silence the robots "
                        "(sim_fallback.realtime.run_as_hardware)")
    p.add_argument("--status-every", type=float, default=0.0,
                   help="print robots' commanded speeds as JSON every N s (0: never)")
    args = p.parse_args(argv)
    if args.world:
        with open(args.world, encoding="utf-8") as f:
            world = yaml.safe_load(f)
    else:
        world = default_world(args.robots, args.pose_port)
    if args.miscalibrate is not None:
        world["miscalibration"] = {**(world.get("miscalibration") or {}), "seed": args.miscalibrate}
    if args.reset_port is not None:
        world["reset_port"] = args.reset_port
    if args.operator_delay is not None:
        world["operator"] = {"delay_s": args.operator_delay}
    if args.radio:
        world["radio"] = args.radio
        for r in world.get("robots", []):
            r.pop("radio", None)
    if args.realtime and not run_as_hardware(whole_process=True):
        print("lab_sim: --realtime: the system refused the real-time class; running at normal priority",
              file=sys.stderr)
    try:
        sim = LabSim(world, pose_key_file=args.pose_key_file,
                     pose_source=args.pose_source).start()
    except (ValueError, KeyError, OSError) as e:
        print(f"lab_sim: {e}", file=sys.stderr)
        return 2
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: done.set())
    if args.write_lab:
        from hil.lab_config import parse_lab_config, save_lab_config
        extra = {"camera": sim.write_camera_files(args.write_lab)} if args.pose_source == "camera" else {}
        save_lab_config(parse_lab_config(sim.lab_config(**extra)), args.write_lab)
    ready = {"ports": sim.ports, "reset_url": sim.reset_url}
    if sim.natnet is not None:
        ready["natnet"] = {"command_port": sim.natnet.command_port}
    if sim.camera_stream is not None:
        ready["camera"] = sim.camera_stream.url
    print(json.dumps(ready), flush=True)
    try:
        while not done.wait(args.status_every or 1.0):
            if args.status_every:
                print(json.dumps({"commanded": sim.commanded()}), flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
