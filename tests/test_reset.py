"""The reset before a campaign run (hil/reset.py) on the fallback plant with a
simulated clock: the object back by the swarm or by a (scripted) operator, the
robots to their seeded start poses, measured; a reset that cannot reach its
tolerance fails with the reason."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hil.clock import SimClock
from hil.fallback import DirectPlantIO, build_plant, control_period_s
from hil.reset import OPERATOR_TOLERANCE_M, SWARM_TOLERANCE_M, Reset, ResetFailed, ResetSettings
from hil.scenarios import get_scenario, place_robots
from sim_fallback.lab_sim import ScriptedOperator

SCN = get_scenario("real-robot")
NAMES = [f"r{i}" for i in range(SCN.n_robots)]
KEYS = {"robots_max_error_m", "robots_max_heading_error_deg", "object_error_m", "object_yaw_error_deg",
        "duration_s", "by"}


class _Lab:
    """The plant as a lab: its frames, direct I/O (through the choke point), a
    fresh simulated clock per phase, optionally a scripted operator."""

    def __init__(self, seed=0, operator_delay_s=None):
        self.plant = build_plant(SCN, seed)
        self.io = DirectPlantIO(self.plant)
        self.op = (ScriptedOperator(self.plant, SCN.object_pose, operator_delay_s)
                   if operator_delay_s is not None else None)
        self.commands = []
        cmd = self.io.command

        def command(steps):
            self.commands.append(np.asarray(steps).copy())
            cmd(steps)
        self.io.command = command

    def advance(self, dt):
        self.plant.step(dt)
        if self.op is not None:
            self.op.step(dt)

    def clock(self):
        return SimClock(control_period_s(SCN), advance=self.advance)

    def frames(self):
        return self.plant.frame(NAMES)

    def move_object(self, x, y, yaw):
        ob = self.plant.object_body
        ob.position, ob.angle = (x, y), yaw
        self.plant.space.reindex_shapes_for_body(ob)

    def reset(self, **kw):
        return Reset(self.frames, self.io, self.clock, SCN, NAMES, ResetSettings(**kw))


def _targets(seed=5):
    return place_robots(SCN, np.random.default_rng(seed))


def _robot_errors(plant, tg):
    s = plant.robot_states()
    d = np.hypot(*(s[:, :2] - tg[:, :2]).T)
    h = np.degrees(np.abs(np.angle(np.exp(1j * (s[:, 2] - tg[:, 2])))))
    return d, h


def test_swarm_brings_the_object_back_then_robots_drive_to_their_start_poses():
    lab = _Lab(seed=0)
    lab.move_object(-0.05, 0.05, 0.3)           # where a run left it
    tg = _targets()
    rec = lab.reset(by="swarm", object_timeout_s=400).run(SCN.object_pose, tg, seed=7)
    assert KEYS <= set(rec) and rec["by"] == "swarm"
    assert rec["object_returned_by_swarm"] is True
    ox, oy, oyaw = lab.plant.object_state()
    true_err = math.hypot(ox - SCN.object_pose[0], oy - SCN.object_pose[1])
    assert true_err <= SWARM_TOLERANCE_M + 0.01 and rec["object_error_m"] == pytest.approx(true_err, abs=1e-3)
    d, h = _robot_errors(lab.plant, tg)
    assert d.max() <= 0.03 and h.max() <= 10.0
    assert rec["robots_max_error_m"] == pytest.approx(d.max(), abs=2e-3)
    assert rec["duration_s"] == pytest.approx(rec["object_duration_s"] + rec["robots_duration_s"], abs=1e-6)
    assert rec["object_duration_s"] > 5.0      # it pushed: not already there
    assert lab.commands and all(lab.plant.commanded(i) == (0, 0) for i in range(lab.plant.n))


def test_operator_places_the_object_and_the_reset_waits_for_the_poses_to_show_it():
    lab = _Lab(seed=1, operator_delay_s=4.0)
    lab.move_object(0.5, 0.3, 1.0)
    tg = _targets(6)
    rec = lab.reset(by="operator", object_timeout_s=60).run(SCN.object_pose, tg)
    assert rec["by"] == "operator" and lab.op.placements == 1
    assert rec["object_error_m"] <= OPERATOR_TOLERANCE_M
    assert rec["object_duration_s"] >= 4.0               # it waited for the operator
    assert rec["object_returned_by_swarm"] is None
    d, h = _robot_errors(lab.plant, tg)
    assert d.max() <= 0.03 and h.max() <= 10.0


def test_no_operator_fails_with_the_reason_and_the_robots_never_moved():
    lab = _Lab(seed=2)
    lab.move_object(0.5, 0.3, 1.0)
    before = lab.plant.robot_states().copy()
    with pytest.raises(ResetFailed) as e:
        lab.reset(by="operator", object_timeout_s=5).run(SCN.object_pose, _targets())
    assert "operator" in e.value.reason and "0.9" in e.value.reason    # 0.96 m from its start
    assert e.value.record["by"] == "operator"
    assert all((c == 0).all() for c in lab.commands)
    assert np.allclose(lab.plant.robot_states()[:, :2], before[:, :2], atol=1e-3)


def test_a_start_pose_that_cannot_be_reached_fails_in_bounded_time():
    lab = _Lab(seed=3)
    tg = _targets()
    tg[0, :2] = (0.995, 0.0)                    # in the wall: never within 3 cm
    with pytest.raises(ResetFailed) as e:
        lab.reset(by="swarm", robots_timeout_s=60).run(SCN.object_pose, tg)
    assert "did not reach their start poses" in e.value.reason and "r0" in e.value.reason
    assert e.value.record["robots_duration_s"] == pytest.approx(60.0, abs=0.2)


def test_reset_settings_are_bounded():
    with pytest.raises(ValueError):
        ResetSettings(by="teleport")
    with pytest.raises(ValueError):
        ResetSettings(object_timeout_s=float("nan"))


def test_start_poses_under_a_displaced_object_move_just_clear_of_it():
    from hil.model import transform
    from hil.reset import clear_of_object
    from hil.goto_pose import closest_on_segments
    from hil.model import outline_segments
    outline = transform(SCN.obj.outline, -0.35, 0.0, 0.0)      # 0.1 m off its start
    tg = np.array([[-0.35, 0.0, 1.0], [-0.25, 0.1, 0.5], [0.8, 0.8, 0.2]])
    new, shift = clear_of_object(tg, outline, R := SCN.robot_spec.radius_m)
    d = np.hypot(*(new[:, None, :2] - closest_on_segments(new[:, :2], outline_segments(outline))).transpose(2, 0, 1))
    assert (d.min(axis=1) >= R + 0.03 - 1e-9).all()
    assert np.allclose(new[:, 2], tg[:, 2]) and np.allclose(new[2], tg[2])     # headings kept; clear ones untouched
    assert 0 < shift < 0.2


def test_when_the_swarm_gives_up_the_operator_is_asked_and_the_record_says_so():
    lab = _Lab(seed=4, operator_delay_s=2.0)
    lab.move_object(0.5, 0.3, 1.0)
    tg = _targets(8)
    rec = lab.reset(by="swarm", object_timeout_s=3.0).run(SCN.object_pose, tg)    # 3 s: the swarm cannot
    assert rec["by"] == "swarm" and rec["object_returned_by_swarm"] is False
    assert rec["parked_s"] + rec["operator_after_swarm_s"] >= 2.0 and lab.op.placements == 1
    assert rec["after_swarm"]["object"][:2] == pytest.approx([0.5, 0.3], abs=0.05)   # where the swarm left it
    assert rec["object_error_m"] <= OPERATOR_TOLERANCE_M


def test_without_the_fallback_a_swarm_that_gives_up_fails_the_reset():
    lab = _Lab(seed=4, operator_delay_s=2.0)
    lab.move_object(0.5, 0.3, 1.0)
    with pytest.raises(ResetFailed) as e:
        lab.reset(by="swarm", object_timeout_s=3.0, operator_fallback=False).run(SCN.object_pose, _targets(8))
    assert "the swarm" in e.value.reason and e.value.record["object_returned_by_swarm"] is False
    assert lab.op.placements == 0


def _after_a_delivery(seed):
    """The plant where a real-robot trial of ``seed`` left it: the object
    delivered (within 0.1 m of the goal, ~1 m from its start), the robots
    round it."""
    from hil.builder import make_runner
    from hil.trial import TrialOptions
    lab = _Lab(seed=seed)
    res = make_runner(SCN, lab.frames, lab.io, lab.clock(), TrialOptions(seed=seed), NAMES).run()
    assert res.ended_by == "delivered"
    return lab


def _object_off(lab):
    ox, oy, _ = lab.plant.object_state()
    return math.hypot(ox - SCN.object_pose[0], oy - SCN.object_pose[1])


@pytest.mark.parametrize("seed", [1, 3])
def test_the_swarm_returns_the_object_within_5_cm_not_just_the_delivery_radius(seed):
    lab = _after_a_delivery(seed)
    assert _object_off(lab) > 0.9
    rec = lab.reset(by="swarm", object_timeout_s=600).run(SCN.object_pose, _targets(seed), seed=seed + 1)
    assert _object_off(lab) <= 0.05 and rec["object_error_m"] == pytest.approx(_object_off(lab), abs=1e-3)
    assert rec["object_returned_by_swarm"] is True and "operator_after_swarm_s" not in rec
    assert rec["object_tolerance_m"] == SWARM_TOLERANCE_M == OPERATOR_TOLERANCE_M == 0.05
    goal = np.array(rec["swarm_passes"][0]["goal"])
    # the pass aimed 0.1 m beyond the start, on the far side from where the object was
    assert np.hypot(*(goal - SCN.object_pose[:2])) == pytest.approx(0.1, abs=1e-3)
    assert goal[0] < SCN.object_pose[0]


def test_a_pass_that_ends_outside_the_tolerance_is_followed_by_another():
    lab = _after_a_delivery(1)

    class Nudged(Reset):
        def _swarm_pass(self, *a, **kw):
            out = super()._swarm_pass(*a, **kw)
            if not hasattr(self, "nudged"):            # someone knocks it 8 cm sideways
                self.nudged = True
                ox, oy, oa = lab.plant.object_state()
                lab.move_object(ox, oy + 0.08, oa)
            return out

    reset = Nudged(lab.frames, lab.io, lab.clock, SCN, NAMES, ResetSettings(object_timeout_s=600))
    rec = reset.run(SCN.object_pose, _targets(1), seed=2)
    passes = rec["swarm_passes"]
    assert len(passes) == 2 and passes[0]["object_error_m"] > 0.05
    assert rec["object_returned_by_swarm"] is True and _object_off(lab) <= 0.05
    assert rec["object_duration_s"] == pytest.approx(sum(p["duration_s"] for p in passes), abs=1e-3)


def test_a_swarm_return_that_stops_at_the_delivery_radius_is_not_in_tolerance_and_fails_with_the_reason():
    lab = _after_a_delivery(1)
    with pytest.raises(ResetFailed) as e:     # aimed at the start itself: it stops ~0.1 m short
        lab.reset(by="swarm", object_timeout_s=600, return_aim_m=0.0, return_passes=1,
                  operator_fallback=False).run(SCN.object_pose, _targets(1), seed=2)
    rec = e.value.record
    assert 0.05 < rec["object_error_m"] <= 0.1 and rec["object_returned_by_swarm"] is False
    assert "tolerance 0.05 m" in e.value.reason and "the swarm" in e.value.reason
    ox, oy, oa = lab.plant.object_state()
    assert rec["after_swarm"]["object"] == pytest.approx([ox, oy, oa], abs=1e-3)    # where it was left
    assert set(rec["after_swarm"]) == {*NAMES, "object"}
    assert all(lab.plant.commanded(i) == (0, 0) for i in range(lab.plant.n))


@pytest.mark.parametrize("kw", [{"return_aim_m": -0.01}, {"return_aim_m": float("nan")}, {"return_aim_m": 0.5},
                                {"return_passes": 0}, {"return_passes": 2.5}])
def test_return_settings_are_bounded(kw):
    with pytest.raises(ValueError):
        ResetSettings(**kw)


# Where a real-robot trial that started with the object turned ~100 deg (left so by
# an earlier swarm return: pushing does not set its yaw) delivered it: the long
# axis along x, its far end 0.14 m from the wall at x = 1.  On the way back one
# robot gets into that gap and pushes alone (it cannot: 1.5 N against 2.7 N of
# friction) while the others circle; the twin's campaigns paused on it (run 6,
# "the object is 1.077 m from its start pose after 600 s").
TRAP_OBJECT = (0.6158, 0.0938, 1.76)
TRAP_ROBOTS = np.array([[0.2812, 0.0636, 5.787], [0.2982, -0.0974, 18.7317], [0.3467, 0.0397, -0.7257],
                        [0.3595, -0.029, 0.6071], [0.2938, -0.0046, 7.068]])


def _trap_lab():
    from sim_fallback.plant import Plant
    from hil.fallback import plant_settings_for
    from sim_fallback.plant import PlantSettings
    lab = _Lab(seed=0)
    lab.plant = Plant(SCN.arena, SCN.obj, TRAP_OBJECT, TRAP_ROBOTS, SCN.robot_spec,
                      plant_settings_for(SCN, PlantSettings()))
    lab.io = DirectPlantIO(lab.plant)
    return lab


def test_a_return_stuck_with_the_objects_end_at_the_wall_escapes_and_reaches_the_tolerance():
    stuck = _trap_lab()       # without the escape (never "stalled"): the trap holds for the whole 600 s
    with pytest.raises(ResetFailed) as e:
        stuck.reset(by="swarm", object_timeout_s=600, stall_s=1e6, operator_fallback=False).run(
            SCN.object_pose, _targets(1), seed=3)
    assert e.value.record["object_error_m"] > 1.0
    lab = _trap_lab()
    rec = lab.reset(by="swarm", object_timeout_s=600, operator_fallback=False).run(SCN.object_pose, _targets(1), seed=3)
    kinds = [p["kind"] for p in rec["swarm_passes"]]
    assert kinds[0] == "return" and rec["swarm_passes"][0]["ended_by"] == "stalled" and "escape" in kinds
    assert rec["object_returned_by_swarm"] is True and _object_off(lab) <= 0.05
    assert rec["object_duration_s"] <= 600.0 + 1e-6


def test_when_the_swarm_gives_up_the_robots_make_way_before_the_operator_is_asked():
    # a robot stands where the object goes: the (scripted) operator cannot put it there
    tg = _targets(8)
    poses = tg.copy()
    poses[0] = (SCN.object_pose[0], SCN.object_pose[1], 0.0)      # inside the object's start outline
    from hil.fallback import plant_settings_for
    from sim_fallback.plant import Plant, PlantSettings
    lab = _Lab(seed=4)
    lab.plant = Plant(SCN.arena, SCN.obj, (0.5, 0.3, 1.0), poses, SCN.robot_spec,
                      plant_settings_for(SCN, PlantSettings()))
    lab.io = DirectPlantIO(lab.plant)
    lab.op = ScriptedOperator(lab.plant, SCN.object_pose, 0.1)
    assert not lab.op._start_is_clear()
    # 0.5 s: no swarm pass (under 1 s left), the robots stay where they are
    rec = lab.reset(by="swarm", object_timeout_s=0.5).run(SCN.object_pose, tg)
    assert lab.op.placements == 1 and rec["object_error_m"] <= OPERATOR_TOLERANCE_M
    assert rec["object_returned_by_swarm"] is False and rec["parked_s"] > 0
    swarm_s = sum(p["duration_s"] for p in rec["swarm_passes"])
    assert rec["object_duration_s"] == pytest.approx(swarm_s + rec["parked_s"] + rec["operator_after_swarm_s"], abs=1e-3)
    d, h = _robot_errors(lab.plant, tg)
    assert d.max() <= 0.03 and h.max() <= 10.0


def test_a_swarm_return_then_no_operator_in_time_fails_naming_both():
    lab = _Lab(seed=4)                 # no scripted operator: nobody puts it back
    lab.move_object(0.5, 0.3, 1.0)
    with pytest.raises(ResetFailed) as e:
        lab.reset(by="swarm", object_timeout_s=3.0).run(SCN.object_pose, _targets(8))
    assert "the swarm, then 3 s waiting for the operator" in e.value.reason
    assert e.value.record["operator_after_swarm_s"] == pytest.approx(3.0, abs=0.2)
