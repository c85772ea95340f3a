"""A lab simulator that looks like hardware from the server's side.

The pymunk plant runs in real time (20 ms physics steps paced by the wall
clock) in a thread; each robot is a virtual e-puck served on its own pty
(the lab configuration names the pty path as the robot's port, exactly as
``/dev/rfcomm0``); poses go out as JSON datagrams over loopback UDP, the
``udp-json`` pose source of :mod:`hil.sources.udp_json`::

    {"t": 12.34, "frame": 1234, "bodies": {"epuck1": [x, y, yaw], "object": [x, y, yaw]}}

Like a real e-puck, a virtual robot keeps its last wheel speeds when the
server goes away: only a stop command stops it.

World description (dict or YAML file)::

    arena: {width_m: 2.0, height_m: 2.0}
    object: {shape: rectangle, size: [0.14, 0.48], mass_kg: 0.55, friction: 0.5,
             pose: [-0.45, 0, 0], tracking: object}
    robots:
      - {name: e1, tracking: epuck1, pose: [-0.8, 0.3, 0.0], protocol: epuck1-binary}
    poses_to: [127.0.0.1, 5005]
    pose_rate_hz: 50

In-process (tests)::

    sim = LabSim(world); sim.start(); sim.ports  # {name: "/dev/pts/7"}
    sim.lab_config(pose_port=5005)               # a lab configuration dict for the server
    sim.close()

As a process::

    python -m sim_fallback.lab_sim world.yaml --write-lab lab.yaml

prints ``{"ports": {...}}`` on one line once serving, writes a lab
configuration for ``hil serve --config lab.yaml`` and runs until SIGTERM /
Ctrl-C.  This module imports nothing from the controller.
"""
from __future__ import annotations

import argparse
import collections
import json
import signal
import socket
import sys
import threading
import time

import numpy as np

from hil.sources.udp_json import read_pose_key, sign_pose_datagram
from hil.model import EPUCK1, EPUCK2, Arena, ObjectSpec, as_outline
from sim_fallback.plant import Plant, PlantSettings
from sim_fallback.virtual_epuck import ServerLoop, VirtualEpuck, serve_pty

FIRMWARE = {"epuck1-text": "epuck1", "epuck1-binary": "epuck1", "epuck2": "epuck2"}


class _LoggedWheels:
    """The plant's wheel port, logging every (monotonic time, left, right) it is given."""

    def __init__(self, port, log):
        self.port, self.log = port, log

    def set_wheel_speeds(self, left, right):
        self.log.append((time.monotonic(), float(left), float(right)))
        self.port.set_wheel_speeds(left, right)

    def wheel_steps(self):
        return self.port.wheel_steps()


class LabSim:
    def __init__(self, world: dict, settings: PlantSettings = PlantSettings(),
                 pose_key_file: str | None = None):
        self.world = world
        self.pose_key_file = pose_key_file
        self._pose_key = read_pose_key(pose_key_file) if pose_key_file is not None else None
        a = world.get("arena", {})
        self.arena = Arena(float(a.get("width_m", 2.0)), float(a.get("height_m", 2.0)),
                           tuple(as_outline(o) for o in a.get("obstacles") or ()))
        o = world["object"]
        self.obj = ObjectSpec.make(o.get("shape", "rectangle"), o.get("size", [0.14, 0.48]),
                                   float(o.get("mass_kg", 0.55)), float(o.get("friction", 0.5)),
                                   vertices=o.get("vertices"))
        self.object_tracking = str(o.get("tracking", "object"))
        self.robots_cfg = list(world["robots"])
        poses = np.array([r["pose"] for r in self.robots_cfg], float)
        spec = EPUCK2 if any(r.get("protocol") == "epuck2" for r in self.robots_cfg) else EPUCK1
        self.plant = Plant(self.arena, self.obj, tuple(o.get("pose", (0, 0, 0))), poses, spec, settings)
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
            robot = VirtualEpuck(wheels, protocol=FIRMWARE[r.get("protocol", "epuck1-binary")], name=name)
            self.robots[name] = robot
            srv = serve_pty(robot, self.loop)
            self.servers[name] = srv
            self.ports[name] = srv.path
        self._thread.start()
        return self

    # ---------------------------------------------------------------- loop
    def _run(self) -> None:
        t0 = time.monotonic()
        k = 0
        next_pose = t0
        while not self._stop.is_set():
            with self._lock:
                self.plant.step(self.dt)
            k += 1
            now = time.monotonic()
            if now >= next_pose:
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
        bodies = {str(r.get("tracking", r["name"])): [float(x), float(y), float(a)]
                  for r, (x, y, a) in zip(self.robots_cfg, states)}
        bodies[self.object_tracking] = [float(ox), float(oy), float(oa)]
        msg = json.dumps({"t": round(t, 6), "frame": self.frames_sent, "bodies": bodies}).encode()
        if self._pose_key is not None:
            msg = sign_pose_datagram(msg, self._pose_key)
        try:
            self._sock.sendto(msg, self.poses_to)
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
        if self.pose_key_file is not None:
            cfg["pose_source"]["key_file"] = self.pose_key_file
        cfg.update(extra)
        return cfg

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        for srv in self.servers.values():
            srv.close()
        self.loop.close()
        self._sock.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


def default_world(n_robots: int = 5, pose_port: int = 5005, protocol: str = "epuck1-binary") -> dict:
    """The paper's real-robot setting, robots in a column left of the object."""
    robots = []
    for i in range(n_robots):
        y = -0.6 + 1.2 * (i + 0.5) / n_robots
        robots.append({"name": f"e{i + 1}", "tracking": f"epuck{i + 1}", "pose": [-0.8, y, 0.0],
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
    p.add_argument("--write-lab", help="write a lab configuration for `hil serve --config`")
    p.add_argument("--pose-key-file", help="sign the pose datagrams with the key in this file "
                                           "(the lab configuration then names it)")
    p.add_argument("--status-every", type=float, default=0.0,
                   help="print robots' commanded speeds as JSON every N s (0: never)")
    args = p.parse_args(argv)
    if args.world:
        with open(args.world, encoding="utf-8") as f:
            world = yaml.safe_load(f)
    else:
        world = default_world(args.robots, args.pose_port)
    sim = LabSim(world, pose_key_file=args.pose_key_file).start()
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: done.set())
    if args.write_lab:
        with open(args.write_lab, "w", encoding="utf-8") as f:
            yaml.safe_dump(sim.lab_config(), f, sort_keys=False)
    print(json.dumps({"ports": sim.ports}), flush=True)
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
