"""Command-line input checking shared by every ``hil`` command.

One rule for the whole CLI: a bad argument or input file is one line on
stderr naming it, exit status 2, nothing written, never a traceback.

* :class:`Parser` is the ``argparse`` parser of every command and subcommand:
  its errors raise :class:`UsageError` instead of printing usage and exiting;
* the type functions (:func:`number`, :func:`out_dir`, :func:`in_file`,
  :func:`id_list`) check bounds and paths while the arguments are parsed, so
  nothing runs (and nothing is written) before every argument is known good;
* :func:`run_command` (called by ``hil.cli.main``) turns :class:`UsageError`
  and the input errors of the stack (bad scenario, Motive CSV, body map, lab
  configuration, calibration input, experiment settings) into that one line
  and exit status 2.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Callable

__all__ = ["UsageError", "Parser", "number", "out_dir", "in_file", "id_list", "parse_ids",
           "one_line", "input_errors", "run_command", "command_name", "MAX_ROBOTS", "MAX_SEED",
           "MAX_TIME_S"]

# Bounds shared by the commands and the REST trial request (one module: hil.limits).
from .limits import MAX_ROBOTS, MAX_SEED, MAX_TIME_S  # noqa: E402


class UsageError(Exception):
    """A bad argument or input file: shown as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """``argparse`` parser whose errors are :class:`UsageError` (subparsers
    inherit the class)."""

    def error(self, message: str):  # noqa: D401 - argparse API
        raise UsageError(f"{self.prog}: {message}")


def one_line(text: object) -> str:
    """``text`` on one line (a multi-line message joined with '; ')."""
    parts = [p.strip() for p in str(text).splitlines() if p.strip()]
    if not parts:
        return type(text).__name__
    out = parts[0]
    for p in parts[1:]:
        out += (" " if out.endswith(":") else "; ") + p
    return out


# ------------------------------------------------------------ type functions
def _fmt(v: float) -> str:
    return f"{v:g}"


def number(lo: float | None = None, hi: float | None = None, *, integer: bool = False,
           lo_open: bool = False, hi_open: bool = False) -> Callable[[str], float | int]:
    """An argparse type: a finite number (an integer with ``integer``) in the
    interval given by ``lo`` / ``hi`` (closed unless ``lo_open`` / ``hi_open``)."""
    what = "an integer" if integer else "a number"
    fmt = (lambda v: str(int(v))) if integer else _fmt
    if lo is not None or hi is not None:
        lb = "-inf" if lo is None else fmt(lo)
        ub = "inf" if hi is None else fmt(hi)
        what += f" in {'(' if lo_open or lo is None else '['}{lb}, {ub}{')' if hi_open or hi is None else ']'}"

    def convert(text: str):
        t = str(text).strip()
        try:
            v = int(t) if integer else float(t)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not integer and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        if hi is not None and (v > hi or (hi_open and v == hi)):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v
    convert.__name__ = "integer" if integer else "number"
    return convert


SEED = number(0, MAX_SEED, integer=True)      # a seed argument (hil and hil calibrate)


def _nearest_existing(p: Path) -> Path:
    p = p.absolute()
    while not p.exists():
        if p.parent == p:
            break
        p = p.parent
    return p


def check_writable_dir(path: str | os.PathLike) -> Path:
    """``path`` is, or can be created as, a folder we can write in; raises
    :class:`UsageError` otherwise.  Writes nothing (a probe folder is made and
    removed in the nearest existing ancestor)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{p} exists and is not a folder")
    base = _nearest_existing(p)
    if not base.is_dir():
        raise UsageError(f"cannot create {p}: {base} is not a folder")
    try:
        probe = tempfile.mkdtemp(prefix=".hil-write-check-", dir=base)
        os.rmdir(probe)
    except OSError as e:
        raise UsageError(f"cannot write in {p}: {e.strerror or e}") from None
    return p


def out_dir(text: str) -> Path:
    """An argparse type: an output folder that exists or can be created, and is writable."""
    try:
        return check_writable_dir(text)
    except UsageError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def in_file(text: str) -> Path:
    """An argparse type: an existing, readable regular file."""
    p = Path(text)
    if not p.exists():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"not a regular file: {text}")
    if not os.access(p, os.R_OK):
        raise argparse.ArgumentTypeError(f"cannot read {text}")
    return p


def parse_ids(text: str, lo: int = 0, hi: int = 100_000, max_count: int = 10_000) -> list[int]:
    """``"10-14,20"`` -> ``[10, 11, 12, 13, 14, 20]``; ValueError naming the bad part."""
    out: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        a, sep, b = part.partition("-")
        try:
            first, last = (int(a), int(b)) if sep else (int(a), int(a))
        except ValueError:
            raise ValueError(f"expected ids like 10-19 or 0,1,2, got {part!r}") from None
        if first > last:
            raise ValueError(f"empty id range {part!r}")
        if first < lo or last > hi:
            raise ValueError(f"ids must be in [{lo}, {hi}], got {part!r}")
        out += range(first, last + 1)
        if len(out) > max_count:
            raise ValueError(f"more than {max_count} ids")
    if not out:
        raise ValueError(f"no ids in {text!r}")
    return out


def id_list(text: str) -> list[int]:
    """An argparse type: marker ids ``10-19`` or ``0,1,2,3``."""
    try:
        return parse_ids(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


# ------------------------------------------------------------ running a command
def input_errors() -> tuple[type[BaseException], ...]:
    """The exception types that mean bad input (one line, exit 2)."""
    from .experiments.spec import ExperimentError
    from .lab_config import LabConfigError
    from .replay import ReplayError
    from .scenarios import ScenarioError
    from .sources.base import BodyMapError
    from .sources.motive_csv import MotiveCsvError
    from .input_error import InputError          # calibration.errors.CalibrationError among them
    return (UsageError, InputError, ExperimentError, LabConfigError, ReplayError,
            ScenarioError, BodyMapError, MotiveCsvError)


def command_name(args: argparse.Namespace) -> str:
    parts = ["hil"]
    for attr in ("command", "what", "experiment_cmd"):
        v = getattr(args, attr, None)
        if isinstance(v, str):
            parts.append(v)
    return " ".join(parts)


def run_command(parser: argparse.ArgumentParser, argv, before_run: Callable | None = None) -> int:
    """Parse ``argv`` and run the command; bad input -> one line on stderr, 2."""
    prog = parser.prog
    try:
        args = parser.parse_args(argv)
        prog = command_name(args)
        if before_run is not None:
            before_run(args)
        return args.func(args)
    except input_errors() as e:
        msg = one_line(e)
        if not msg.startswith("hil"):
            msg = f"{prog}: {msg}"
        print(msg, file=sys.stderr)
        return 2
    except OSError as e:
        # a file that cannot be read or written (disk full, permissions, ...)
        where = f" {e.filename}" if e.filename else ""
        print(f"{prog}: cannot use{where}: {e.strerror or e}", file=sys.stderr)
        return 2
