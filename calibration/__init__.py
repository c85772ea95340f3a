"""Calibration: camera intrinsics (ChArUco), arena floor homography and
arena definition check, per-robot marker / heading / wheel calibration
through the link and the tracker, printable marker sheets.

CLI: ``hil calibrate camera|arena|robots|markers`` (:mod:`calibration.cli`).
Results land in OpenCV FileStorage files (intrinsics, floor homography) and
the lab configuration YAML (:mod:`calibration.lab_config`), from which the
tracker (``ArucoTracker(calibration=robot_mounts(cfg))``) and the trial
runner (``TrialRunner(calibration=wheel_calibrations(cfg, names))``) read.
"""
from .errors import CalibrationError

__all__ = ["CalibrationError"]
