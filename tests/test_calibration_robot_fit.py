"""The drive-model fit on synthetic tracks (no camera): exact recovery
without noise, and the right answer under tracker-like noise."""
import math

import numpy as np
from hypothesis import given, settings, strategies as st

from calibration.robot_fit import DriveLog, _predict, fit_robot
from hil.model import EPUCK1


def schedule(sign=1):
    cmd = [(-300, 300)] * 25 + [(0, 0)] * 2 + [(sign * 600, sign * 600)] * 15 + [(0, 0)] * 2 \
        + [(-sign * 600, -sign * 600)] * 15 + [(0, 0)] * 2
    return np.array(cmd, float)


def synth(p, noise_m=0.0, noise_rad=0.0, seed=0, sign=1):
    cmd = schedule(sign)
    t = np.arange(len(cmd) + 1) * 0.1
    log = DriveLog(t, cmd, np.zeros((len(t), 3)))
    obs = _predict(np.asarray(p, float), log, EPUCK1.metres_per_step)
    rng = np.random.default_rng(seed)
    obs[:, :2] += rng.normal(0, noise_m, (len(t), 2))
    obs[:, 2] += rng.normal(0, noise_rad, len(t))
    obs[:, 2] = (obs[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return DriveLog(t, cmd, obs)


@settings(max_examples=12, deadline=None)
@given(x=st.floats(-0.8, 0.8), y=st.floats(-0.8, 0.8), th=st.floats(-3.1, 3.1),
       r=st.floats(0.0, 0.01), a=st.floats(-3.1, 3.1), phi=st.floats(-0.26, 0.26),
       fl=st.floats(0.9, 1.1), fr=st.floats(0.9, 1.1), axle=st.floats(0.050, 0.056),
       lag=st.floats(0.0, 0.05), sign=st.sampled_from([1, -1]))
def test_noise_free_track_is_recovered_exactly(x, y, th, r, a, phi, fl, fr, axle, lag, sign):
    p = [x, y, th, r * math.cos(a), r * math.sin(a), phi, fl, fr, axle, lag]
    f = fit_robot(synth(p, sign=sign), EPUCK1)
    assert abs(math.remainder(f.mount.heading_offset_rad - phi, 2 * math.pi)) < 1e-4
    assert math.hypot(f.mount.offset_x_m - p[3], f.mount.offset_y_m - p[4]) < 1e-5
    assert abs(f.wheels.left_factor - fl) < 1e-4 and abs(f.wheels.right_factor - fr) < 1e-4
    assert abs(f.wheels.axle_m - axle) < 1e-5 and abs(f.latency_s - lag) < 1e-3


def test_tracker_like_noise():
    p = [0.2, -0.3, 1.0, 0.007, -0.006, math.radians(-14), 0.92, 1.08, 0.053, 0.02]
    errs = []
    for seed in range(5):
        f = fit_robot(synth(p, noise_m=0.0005, noise_rad=math.radians(0.7), seed=seed), EPUCK1)
        errs.append((math.degrees(f.mount.heading_offset_rad - p[5]),
                     1000 * math.hypot(f.mount.offset_x_m - p[3], f.mount.offset_y_m - p[4]),
                     100 * (f.wheels.left_factor / p[6] - 1), 100 * (f.wheels.right_factor / p[7] - 1)))
    e = np.abs(np.array(errs))
    print(f"\nwith 0.5 mm / 0.7 deg noise: max heading {e[:, 0].max():.2f} deg, offset {e[:, 1].max():.2f} mm, "
          f"factors {e[:, 2:].max():.2f} %")
    assert e[:, 0].max() < 1.0 and e[:, 1].max() < 2.0 and e[:, 2:].max() < 2.0
