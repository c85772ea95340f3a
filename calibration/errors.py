"""The one exception type of the calibration package: a clear message for bad
input (nothing is written when it is raised)."""


class CalibrationError(RuntimeError):
    """Calibration cannot proceed from this input; the message says why."""
