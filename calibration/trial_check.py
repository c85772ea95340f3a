"""Does the calibration matter?  The same fallback trial, with the robots'
hidden miscalibration (marker mounts, wheel factors, shuffled ids), run with
the recovered calibration and with calibration switched off, side by side.

    python -m calibration.trial_check [--seed 3] [--tracking camera|projected]

Both trials start from the same plant state (same seed).  The pose stream is
the virtual camera + ArUco tracker (``camera``), or for speed
(``projected``) the same tracker fed with the markers' exact projected image
corners plus pixel noise instead of detections in a rendered image -- the
tracker's undistortion, homography, height correction and mount
(calibration) handling all still run.  Calibration off means: the tracker
assumes every marker centred and aligned on its robot, and the wheel mapping
uses factors 1 and the nominal axle.  The robot <-> marker mapping always
comes from the routine (without it no trial can run at all).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from hil.sources.aruco_tracker import ArucoTracker, MarkerRegistry

__all__ = ["ProjectedTracker", "run_check_trial", "compare", "main"]


class ProjectedTracker(ArucoTracker):
    """An ArucoTracker whose detector is replaced by the virtual camera's
    exact marker corners (distorted pixels) + Gaussian noise."""

    def __init__(self, *a, camera, noise_px: float = 0.1, seed: int = 0, **kw):
        super().__init__(*a, **kw)
        self.camera, self.noise_px = camera, float(noise_px)
        self.rng = np.random.default_rng(seed)
        self._truth = {}

    def set_truth(self, bodies) -> None:
        self._truth = bodies

    def detect(self, image, use_roi=True):
        world = self.camera.marker_corners_world(self._truth)
        ids = [i for i in world if i in self.registry.markers or i in self.registry.floor_markers]
        corners = [self.camera.project(world[i]) + self.rng.normal(0, self.noise_px, (4, 2)) for i in ids]
        return corners, np.asarray(ids, np.int64)


def run_check_trial(rig_factory, calib, use_calibration: bool, seed: int, tracking: str = "projected",
                    max_time_s: float | None = None):
    """One trial on a fresh rig (same seed -> same start and hidden truth)."""
    from hil.builder import build_rig_trial
    from hil.camera_tracking import object_marker_mounts
    from hil.trial import TrialOptions

    rig = rig_factory()
    try:
        scn, cam, plant = rig.scn, rig.camera, rig.plant
        ids = {r.name: r.marker_id for r in calib.robots}
        reg = MarkerRegistry()
        for nm in rig.robot_names:
            reg.add_robot(nm, ids[nm], side_m=rig.marker_side_m, height_m=rig.marker_height_m)
        reg.add_object("object", object_marker_mounts(scn, rig.marker_height_m), side_m=0.05)
        for fm in cam.corner_markers:
            reg.add_floor_marker(fm)
        mounts = calib.mounts() if use_calibration else None
        wheels = calib.wheels(rig.robot_names) if use_calibration else None
        if tracking == "camera":
            tracker = ArucoTracker(reg, intrinsics=cam.intrinsics, arena=scn.arena, calibration=mounts)
        else:
            tracker = ProjectedTracker(reg, intrinsics=cam.intrinsics, arena=scn.arena, calibration=mounts,
                                       camera=cam, seed=seed)
        truth0 = plant.frame(rig.robot_names)
        if tracking != "camera":
            tracker.set_truth(truth0)
        tracker.homography = rig.tracker.homography

        def frames():
            truth = plant.frame(rig.robot_names)
            if tracking == "camera":
                return tracker.process(cam.render(truth), t=truth.t)
            tracker.set_truth(truth)
            return tracker.process(None, t=truth.t)

        opts = TrialOptions(seed=seed, max_time_s=max_time_s or scn.max_time_s)
        return build_rig_trial(rig, frames, opts, calibration=wheels).runner().run()
    finally:
        rig.close()


def compare(seed: int = 3, tracking: str = "projected", n_robots: int | None = None,
            max_time_s: float | None = None, progress: bool = False):
    """Calibrate on the fallback rig, then run the trial with and without the
    calibration.  Returns (calibration, result_on, result_off)."""
    from .rig import FallbackRig
    from .robots import calibrate_robots

    def factory():
        return FallbackRig(n_robots=n_robots, seed=seed)

    rig = factory()
    try:
        calib = calibrate_robots(rig, progress=progress)
    finally:
        rig.close()
    on = run_check_trial(factory, calib, True, seed, tracking, max_time_s)
    off = run_check_trial(factory, calib, False, seed, tracking, max_time_s)
    return calib, on, off


def format_comparison(on, off) -> str:
    def row(label, r):
        what = (f"delivered in {r.transport_time_s:6.1f} s" if r.delivered
                else f"NOT delivered ({r.ended_by}, {r.final_distance_m:.2f} m to go)")
        return f"  {label:16s} {what}; first contact {r.time_to_first_contact_s}; sim {r.sim_time_s:.0f} s"
    return "\n".join(["trial with hidden miscalibration:", row("calibration on", on),
                      row("calibration off", off)])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m calibration.trial_check", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--tracking", choices=["projected", "camera"], default="projected")
    ap.add_argument("--robots", type=int, default=None)
    ap.add_argument("--max-time", type=float, default=None)
    a = ap.parse_args(argv)
    calib, on, off = compare(a.seed, a.tracking, a.robots, a.max_time, progress=True)
    print(calib.report())
    print(format_comparison(on, off))
    return 0


if __name__ == "__main__":
    sys.exit(main())
