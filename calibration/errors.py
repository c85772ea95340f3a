"""The one exception type of the calibration package: a clear message for bad
input (nothing is written when it is raised)."""

from hil.input_error import InputError


class CalibrationError(RuntimeError, InputError):
    """Calibration cannot proceed from this input; the message says why."""


class LinkInterrupted(CalibrationError):
    """A robot's link dropped mid-routine (it reconnects with a stop); the
    routine may drive that robot again (``rig.link_retries``)."""
