"""The mark of an exception that means bad input (DESIGN.md: one line on
stderr, exit 2, never a traceback).  A package's own error type derives from
it (e.g. :class:`calibration.errors.CalibrationError`), so the command line
(:func:`hil.cli_args.input_errors`) recognises it without importing that
package."""
from __future__ import annotations

__all__ = ["InputError"]


class InputError(Exception):
    """Bad input; its message is the one line shown."""
