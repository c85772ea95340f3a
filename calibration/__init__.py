"""Calibration: camera intrinsics (ChArUco), arena floor homography and
arena definition check, per-robot marker / heading / wheel calibration
through the link and the tracker, printable marker sheets.

CLI: ``hil calibrate camera|arena|robots|markers`` (:mod:`calibration.cli`).
Results land in OpenCV FileStorage files (intrinsics, floor homography) and
the lab configuration YAML (:mod:`calibration.lab_config`), from which the
tracker (``ArucoTracker(calibration=cfg.marker_mounts())``) and the trial
runner (``TrialRunner(calibration=cfg.wheel_calibrations(names))``) read
(the conversions are the lab model's: :class:`hil.lab_config.LabConfig`).
"""
from .errors import CalibrationError

__all__ = ["CalibrationError"]
