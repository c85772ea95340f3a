"""A fallback trial whose poses come through the virtual camera and the ArUco
tracker (``hil demo --tracking camera``)."""
import numpy as np

from hil.camera_tracking import CameraPoseStream
from hil.fallback import build_plant, run_fallback_trial
from hil.scenarios import get_scenario
from hil.trial import TrialOptions


def test_camera_poses_match_the_plant():
    scn = get_scenario("real-robot")
    plant = build_plant(scn, 2)
    cam = CameraPoseStream(plant, scn, seed=2)
    truth = plant.frame(cam.names)
    got = cam()
    for name, b in truth.bodies.items():
        g = got.bodies[name]
        assert g.valid, name
        assert np.hypot(g.x - b.x, g.y - b.y) < 0.003, name
        assert abs((g.yaw - b.yaw + np.pi) % (2 * np.pi) - np.pi) < np.radians(1.5), name
    assert cam.latencies_s[-1] > 0


def test_camera_tracked_trial_delivers():
    r = run_fallback_trial(get_scenario("real-robot"), TrialOptions(seed=0, max_time_s=400),
                           tracking="camera")
    assert r.delivered, r.summary()
