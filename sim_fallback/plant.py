"""The pymunk fallback plant: e-pucks, the pushed object with ground friction,
walls and obstacles.

* An e-puck is a dynamic disc driven through a traction-limited joint
  (pivot + gear, ``max_bias = 0``) to a kinematic control body that moves at
  the speed the wheels command.  Pushing a wall or a heavy object, the
  joint's force limit is reached and the robot stalls and slips instead of
  tunnelling.  Wheel commands are steps/s, clamped like the firmware; the
  step counters integrate what the stepper motors turn (they do not slip).
* The object rests on the ground through a pivot joint and a gear joint to
  the static body whose max force / torque are Coulomb friction:
  ``mu * m * g`` and ``mu * m * g * r_mean`` (r_mean: mean distance of the
  contact area from the centroid, uniform pressure).
* Fixed physics step with sub-steps per control tick.

The plant never imports the controller: it is reached only through wheel
commands (directly or via :mod:`sim_fallback.virtual_epuck`) and frames out.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np
import pymunk

from hil.model import Arena, BodyPose, Frame, ObjectSpec, RobotSpec, EPUCK1
from hil.limits import robot_names
from hil.plain_values import plain_maker

G = 9.81


@dataclass(frozen=True)
class PlantSettings:
    """Physical constants of the fallback.  Defaults (see README "Plant"):

    * ``traction_force_n = 1.5``: the most a robot's wheels push (ARGoS's
      e-puck max force).  With the real-robot object (550 g, mu 0.5:
      2.7 N friction) one robot stalls and two or more move it.
    * ``traction_torque_nm``: traction force x half the axle.
    * ``physics_dt_s``: 20 ms steps, 5 per 0.1 s control tick.
    """

    physics_dt_s: float = 0.02
    traction_force_n: float = 1.5
    traction_torque_nm: float = 1.5 * 0.053 / 2
    robot_object_friction: float = 0.3     # contact friction of each pair of surfaces
    robot_robot_friction: float = 0.2      # (pymunk would multiply two shapes' values:
    wall_friction: float = 0.2             #  the plant sets these per pair, see _pair_friction)
    wall_radius_m: float = 0.005
    solver_iterations: int = 10
    gravity_mps2: float = G


# The constants a lab (its file's ``plant`` section, a sim-to-real fit, the
# twin's hidden world) may set on the plant; the builder and the twin both
# apply them with :func:`with_lab_constants`.
LAB_CONSTANTS = ("traction_force_n", "robot_object_friction", "robot_robot_friction", "wall_friction")


def with_lab_constants(settings: PlantSettings, axle_m: float, constants: dict) -> PlantSettings:
    """``settings`` with a lab's constants (None values ignored): the traction
    torque follows the traction force (the same traction at the wheel contact,
    half the axle ``axle_m`` from the centre)."""
    kw = {k: float(v) for k, v in constants.items() if k in LAB_CONSTANTS and v is not None}
    if "traction_force_n" in kw:
        kw["traction_torque_nm"] = kw["traction_force_n"] * axle_m / 2
    return dataclasses.replace(settings, **kw) if kw else settings


ROBOT_CAT, OBJECT_CAT, WALL_CAT = 1, 2, 3


def mean_contact_radius(outline: np.ndarray, n: int = 60) -> float:
    """Mean distance from the centroid of points uniformly covering the outline."""
    lo, hi = outline.min(axis=0), outline.max(axis=0)
    xs, ys = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
    pts = np.c_[xs.ravel(), ys.ravel()]
    inside = np.ones(len(pts), bool)
    v = outline
    for a, b in zip(v, np.roll(v, -1, axis=0)):  # CCW: inside is left of every edge
        inside &= (b[0] - a[0]) * (pts[:, 1] - a[1]) - (b[1] - a[1]) * (pts[:, 0] - a[0]) >= 0
    return float(np.hypot(pts[inside, 0], pts[inside, 1]).mean())


# The physics loop calls chipmunk's accessors on the bodies' C pointers
# directly, as pymunk's own Body properties do (``lib.cpBodyGetAngle(
# self._body)``), without the property and ``__setattr__`` layers: the same
# calls, a fraction of the per-call cost.  Where pymunk's layout differs, the
# properties' own accessors on the Body objects.
try:
    from pymunk._chipmunk import lib as _cp
    _GET_ANGLE, _SET_VELOCITY = _cp.cpBodyGetAngle, _cp.cpBodySetVelocity
    _SET_ANGULAR_VELOCITY, _GET_POSITION = _cp.cpBodySetAngularVelocity, _cp.cpBodyGetPosition
    pymunk.Body(1.0, 1.0)._body                       # noqa: B018 (the pointer attribute exists)

    def _ptr(body):
        return body._body
except (ImportError, AttributeError):                 # pragma: no cover - another pymunk layout
    _GET_ANGLE, _SET_VELOCITY = pymunk.Body.angle.fget, pymunk.Body.velocity.fset
    _SET_ANGULAR_VELOCITY = pymunk.Body.angular_velocity.fset

    def _GET_POSITION(body):
        return body.position

    def _ptr(body):
        return body


def _stepper(space: pymunk.Space):
    """``space.step``, or where pymunk's layout is the known one, chipmunk's
    step called as ``Space.step`` calls it, without its per-call Python
    bookkeeping while nothing is pending (the plant adds and removes nothing
    while it runs; anything pending takes ``Space.step``)."""
    try:
        c_step, ptr = _cp.cpSpaceStep, space._space
        (space._bodies_to_check, space._add_later, space._remove_later, space._post_step_callbacks,  # noqa: B018
         space._removed_shapes, space.threaded, space._locked)
    except (NameError, AttributeError):                 # pragma: no cover - another pymunk layout
        return space.step

    def step(dt: float) -> None:
        if (space._bodies_to_check or space._add_later or space._remove_later or space._post_step_callbacks
                or space.threaded):
            space.step(dt)
            return
        try:
            space._locked = True
            c_step(ptr, dt)
            space._removed_shapes.clear()
        finally:
            space._locked = False
        if space._add_later or space._remove_later or space._post_step_callbacks:   # a callback queued work
            _finish(space)
    return step


def _finish(space: pymunk.Space) -> None:
    """The rest of ``Space.step`` after chipmunk's step: what callbacks queued."""
    space.add(*space._add_later)
    space._add_later.clear()
    removed = set()
    while space._remove_later:
        to_remove, _ = space._remove_later.popitem()
        if to_remove not in removed:
            removed.add(to_remove)
            space._remove(to_remove)
    for key in space._post_step_callbacks:
        space._post_step_callbacks[key](space)
    space._post_step_callbacks.clear()


def drive_speeds(commands: list, factors: list, metres_per_step: float,
                 axle_m: float) -> tuple[list[float], list[float]]:
    """Per robot, from its ``[left, right]`` wheel commands (steps/s) and
    wheel factors: its control body's forward speed (m/s, the wheels' mean)
    and turn rate (rad/s, their difference over the axle).  Python floats,
    bit for bit the numpy expressions ``mps = commands * metres_per_step *
    factors``, ``mps.mean(axis=1)``, ``(mps[:, 1] - mps[:, 0]) / axle_m``
    (tests/test_plant.py checks them), but for the sign of a zero mean
    (numpy's sum starts from +0.0), which does not matter: a body whose
    speed is zero is not driven."""
    lin, ang = [], []
    for (cl, cr), (fl, fr) in zip(commands, factors):
        ml, mr = cl * metres_per_step * fl, cr * metres_per_step * fr
        lin.append((ml + mr) / 2)
        ang.append((mr - ml) / axle_m)
    return lin, ang


_body_pose = plain_maker(BodyPose)     # BodyPose(x, y, yaw, valid), cheaply


class Plant:
    """A pymunk world of robots, one pushed object, walls and obstacles."""

    def __init__(self, arena: Arena, obj: ObjectSpec, object_pose: tuple[float, float, float],
                 robot_poses: np.ndarray, robot_spec: RobotSpec = EPUCK1,
                 settings: PlantSettings = PlantSettings(),
                 wheel_factors: np.ndarray | None = None):
        self.arena, self.obj, self.spec, self.settings = arena, obj, robot_spec, settings
        robot_poses = np.asarray(robot_poses, float).reshape(-1, 3)
        self.n = len(robot_poses)
        # Hidden per-robot wheel factors (true m/s per nominal m/s): calibration tests.
        self.wheel_factors = (np.ones((self.n, 2)) if wheel_factors is None
                              else np.asarray(wheel_factors, float).reshape(self.n, 2))
        self.space = pymunk.Space()
        self.space.iterations = settings.solver_iterations
        self.space.gravity = (0.0, 0.0)
        self.time_s = 0.0
        self._commands = np.zeros((self.n, 2))   # clamped steps/s (changed in place only)
        self._command_rows = list(self._commands)   # its rows, as views
        self._steps = np.zeros((self.n, 2))      # cumulative wheel steps
        self._build_walls()
        self._build_object(object_pose)
        self._build_robots(robot_poses)
        self._pair_friction()

    def _pair_friction(self) -> None:
        """Contact friction per pair of surfaces, as the settings name them.

        pymunk's default for a contact is the product of the two shapes'
        values, so per-shape 0.3 and 0.2 would give robot-object 0.06.  Shape
        values are chosen so that the frequent pairs come out right as
        products (robot-robot = r*r, robot-object = r*o, robot-wall = r*w);
        the one pair that cannot also be a product (object-wall) is set in a
        pre-solve callback, which only runs while the object touches a wall.
        """
        s = self.settings
        r = math.sqrt(s.robot_robot_friction)
        for body in self.robot_bodies:
            for sh in body.shapes:
                sh.friction = r
        o = s.robot_object_friction / r if r > 0 else 0.0
        for sh in self.object_body.shapes:
            sh.friction = o
        w = s.wall_friction / r if r > 0 else 0.0
        for sh in self.space.static_body.shapes:
            sh.friction = w
        if r == 0:       # no product can give the robot pairs: every pair in callbacks
            self._friction_callback(ROBOT_CAT, ROBOT_CAT, s.robot_robot_friction)
            self._friction_callback(ROBOT_CAT, OBJECT_CAT, s.robot_object_friction)
            self._friction_callback(ROBOT_CAT, WALL_CAT, s.wall_friction)
        self._friction_callback(OBJECT_CAT, WALL_CAT, s.wall_friction)

    def _friction_callback(self, a: int, b: int, mu: float) -> None:
        def pre_solve(arbiter, space, data):
            arbiter.friction = mu
        self.space.on_collision(a, b, pre_solve=pre_solve)

    # ---------------------------------------------------------------- build
    def _build_walls(self):
        s = self.settings
        static = self.space.static_body
        for seg in self.arena.obstacle_segments():
            sh = pymunk.Segment(static, tuple(seg[0]), tuple(seg[1]), s.wall_radius_m)
            sh.friction = s.wall_friction
            sh.elasticity = 0.0
            sh.collision_type = WALL_CAT
            self.space.add(sh)
        for outline in self.arena.obstacles:
            sh = pymunk.Poly(static, [tuple(p) for p in outline])
            sh.friction = s.wall_friction
            sh.elasticity = 0.0
            sh.collision_type = WALL_CAT        # fixed obstacles are walls to the plant
            self.space.add(sh)

    def _build_object(self, pose):
        o, s = self.obj, self.settings
        verts = [tuple(p) for p in o.outline]
        moment = pymunk.moment_for_poly(o.mass_kg, verts)
        body = pymunk.Body(o.mass_kg, moment)
        body.position = (pose[0], pose[1])
        body.angle = pose[2]
        shape = pymunk.Poly(body, verts)
        shape.friction = s.robot_object_friction
        shape.elasticity = 0.0
        shape.collision_type = OBJECT_CAT
        fmax = o.friction * o.mass_kg * s.gravity_mps2
        self.object_friction_n = fmax
        self.object_friction_torque_nm = fmax * mean_contact_radius(o.outline)
        pivot = pymunk.PivotJoint(self.space.static_body, body, (0, 0), (0, 0))
        pivot.max_bias = 0
        pivot.max_force = fmax
        gear = pymunk.GearJoint(self.space.static_body, body, 0.0, 1.0)
        gear.max_bias = 0
        gear.max_force = self.object_friction_torque_nm
        self.space.add(body, shape, pivot, gear)
        self.object_body = body
        self._object_ptr = _ptr(body)

    def _build_robots(self, poses):
        s, spec = self.settings, self.spec
        self.robot_bodies, self.control_bodies = [], []
        for x, y, yaw in poses:
            body = pymunk.Body(spec.mass_kg, pymunk.moment_for_circle(spec.mass_kg, 0, spec.radius_m))
            body.position = (x, y)
            body.angle = yaw
            shape = pymunk.Circle(body, spec.radius_m)
            shape.friction = s.robot_robot_friction
            shape.elasticity = 0.0
            shape.collision_type = ROBOT_CAT
            ctrl = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            ctrl.position = (x, y)
            ctrl.angle = yaw
            pivot = pymunk.PivotJoint(ctrl, body, (0, 0), (0, 0))
            pivot.max_bias = 0
            pivot.max_force = s.traction_force_n
            gear = pymunk.GearJoint(ctrl, body, 0.0, 1.0)
            gear.max_bias = 0
            gear.max_force = s.traction_torque_nm
            self.space.add(body, shape, ctrl, pivot, gear)
            self.robot_bodies.append(body)
            self.control_bodies.append(ctrl)
        self._space_step = _stepper(self.space)
        self._body_ptrs = [_ptr(b) for b in self.robot_bodies]
        self._ctrl_ptrs = [_ptr(c) for c in self.control_bodies]
        self._names = robot_names(len(self.robot_bodies))

    # ------------------------------------------------------------- commands
    def set_wheel_speeds(self, i: int, left_steps_per_s: float, right_steps_per_s: float) -> None:
        """Command robot i's wheels (steps/s), clamped to the firmware's limit."""
        lim = self.spec.max_steps_per_s
        row = self._command_rows[i]          # a view of self._commands[i]
        # max(-lim, min(lim, v)), inlined (the same value, NaN included: min keeps lim)
        v = float(left_steps_per_s)
        v = v if v < lim else lim
        row[0] = v if v > -lim else -lim
        v = float(right_steps_per_s)
        v = v if v < lim else lim
        row[1] = v if v > -lim else -lim

    def set_all_wheel_speeds(self, steps: np.ndarray) -> None:
        lim = self.spec.max_steps_per_s
        self._commands[:] = np.clip(np.asarray(steps, float).reshape(self.n, 2), -lim, lim)

    def wheel_steps(self, i: int) -> tuple[float, float]:
        """Cumulative steps turned by robot i's wheels since the start."""
        return float(self._steps[i, 0]), float(self._steps[i, 1])

    def wheel_port(self, i: int) -> "PlantWheelPort":
        return PlantWheelPort(self, i)

    def commanded(self, i: int) -> tuple[float, float]:
        return float(self._commands[i, 0]), float(self._commands[i, 1])

    # --------------------------------------------------------------- stepping
    def step(self, duration_s: float) -> None:
        """Advance by ``duration_s`` in fixed physics steps."""
        dt = self.settings.physics_dt_s
        n_sub = max(1, int(round(duration_s / dt)))
        ctrls, bodies = self._ctrl_ptrs, self._body_ptrs
        set_w, set_velocity, get_angle = _SET_ANGULAR_VELOCITY, _SET_VELOCITY, _GET_ANGLE
        lin, ang = drive_speeds(self._commands.tolist(), np.asarray(self.wheel_factors, float).tolist(),
                                self.spec.metres_per_step, self.spec.axle_m)
        moving, still = [], (0.0, 0.0)
        for ctrl, body, v, w in zip(ctrls, bodies, lin, ang):
            set_w(ctrl, w)
            if v != 0.0:
                moving.append((body, ctrl, v))     # its velocity is set before each sub-step
            else:
                set_velocity(ctrl, still)
        cos, sin, space_step = math.cos, math.sin, self._space_step
        for _ in range(n_sub):
            # The control body drives along the robot's current heading.
            for body, ctrl, v in moving:
                a = get_angle(body)
                set_velocity(ctrl, (v * cos(a), v * sin(a)))
            space_step(dt)
        self._steps += self._commands * dt * n_sub
        self.time_s += dt * n_sub

    # ----------------------------------------------------------------- state
    def robot_states(self) -> np.ndarray:
        """(N, 3) x, y, yaw of every robot."""
        return np.array([(b.position.x, b.position.y, b.angle) for b in self.robot_bodies])

    def _poses(self) -> list[tuple[float, float, float]]:
        """(x, y, yaw) of every robot, as Python floats."""
        out = []
        for ptr in self._body_ptrs:
            p = _GET_POSITION(ptr)
            out.append((p.x, p.y, _GET_ANGLE(ptr)))
        return out

    def robot_velocities(self) -> np.ndarray:
        return np.array([(b.velocity.x, b.velocity.y) for b in self.robot_bodies])

    def object_state(self) -> tuple[float, float, float]:
        ptr = self._object_ptr               # (the accessors Body.position / .angle call)
        p = _GET_POSITION(ptr)
        return p.x, p.y, _GET_ANGLE(ptr)

    def object_speed(self) -> float:
        return float(abs(self.object_body.velocity))

    def frame(self, names: list[str] | None = None) -> Frame:
        """The plant as a pose source: every robot and the object."""
        names = names or self._names
        pose = _body_pose
        bodies = {nm: pose(x, y, a, True) for nm, (x, y, a) in zip(names, self._poses())}
        x, y, a = self.object_state()
        bodies["object"] = pose(float(x), float(y), float(a), True)
        return Frame(self.time_s, bodies)


class PlantWheelPort:
    """One robot's motors, as :mod:`sim_fallback.virtual_epuck` drives them."""

    def __init__(self, plant: Plant, i: int):
        self.plant, self.i = plant, i
        # the firmware's every motor command: plant.set_wheel_speeds(i, ...), one call less
        self.set_wheel_speeds = functools.partial(plant.set_wheel_speeds, i)

    def set_wheel_speeds(self, left_steps_per_s: float, right_steps_per_s: float) -> None:
        self.plant.set_wheel_speeds(self.i, left_steps_per_s, right_steps_per_s)

    def wheel_steps(self) -> tuple[float, float]:
        return self.plant.wheel_steps(self.i)
