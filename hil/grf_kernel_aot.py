"""The kernels ahead of time: one extension module (numba.pycc, pending
deprecation in numba but shipped up to the installed 0.68) holding the four
entry kernels of :mod:`hil.grf_kernel_jit` for the signatures the wrappers
call them with.  Built once per source, numba version and machine in the
background (``python -m hil.grf_kernel_build --aot``) into a folder beside
numba's cache; a later process imports it in milliseconds, without numba.
Where it cannot be built (no C compiler, pycc gone) the jit kernels and
numba's cache are used, as before.
"""
from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import platform
import sys
import tempfile

MODULE = "hil_grf_kernels"
NAMES = ("tick_kernel", "sense_kernel", "choose_kernel", "choose_kernel_real")
_SOURCES = ("grf_kernel_jit.py", "grf_kernel.py", "grf_kernel_codes.py", "grf_kernel_aot.py", "grf_kernel_build.py",
            "grf_kernel_call.py", "grf_tick.py", "mocap_emulation.py")


def _numba_version() -> str:
    from importlib import metadata
    try:
        return metadata.version("numba")
    except metadata.PackageNotFoundError:
        return "none"


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((ln for ln in f if ln.startswith("flags")), "")
    except OSError:
        return platform.processor()


def folder() -> str:
    """Where this source's module lives (NUMBA_CACHE_DIR, else the user's cache)."""
    h = hashlib.sha256()
    here = os.path.dirname(os.path.abspath(__file__))
    for name in _SOURCES:
        with open(os.path.join(here, name), "rb") as f:
            h.update(f.read())
    h.update(f"{sys.version}|{platform.machine()}|{_numba_version()}|{_cpu()}".encode())
    base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "numba")
    return os.path.join(base, "hil-grf-aot", h.hexdigest()[:20])


def _path(d: str) -> str:
    return os.path.join(d, MODULE + importlib.machinery.EXTENSION_SUFFIXES[0])


class Kernels:
    """The loaded module's kernels, each behind a check of its arguments:
    a pycc function reinterprets whatever it is given (a float32 array, a
    wrong rank: wrong results or a crash), so a call whose arguments are not
    exactly the built types is refused (TypeError) and takes the jit kernel."""

    def __init__(self, mod, sigs: dict):
        for name in NAMES:
            setattr(self, name, _checked(getattr(mod, name), sigs[name]))


def _checked(fn, spec):
    import numpy as np
    want = []
    for kind, dtype, ndim in spec:
        want.append((kind, np.dtype(dtype) if kind == "a" else None, ndim))
    n = len(want)
    ndarray = np.ndarray

    def call(*args):
        if len(args) != n:
            raise TypeError("argument count")
        for a, (kind, dt, nd) in zip(args, want):
            if kind == "a":
                if (type(a) is not ndarray or a.ndim != nd or not (a.dtype is dt or a.dtype == dt)
                        or not a.flags.c_contiguous):
                    raise TypeError("argument types")
            elif type(a) is not (int if kind == "i" else float):
                raise TypeError("argument types")
        fn(*args)
    return call


def _spec(types) -> list:
    """JSON-able (kind, dtype, ndim) of numba argument types: C-contiguous
    arrays, int64, float64 (what the wrappers pass)."""
    import numba
    out = []
    for t in types:
        if isinstance(t, numba.types.Array) and t.layout == "C":
            dt = numba.np.numpy_support.as_dtype(t.dtype)
            if isinstance(t.dtype, numba.types.Record):
                from .grf_kernel_codes import PARAMS_DTYPE
                if dt != PARAMS_DTYPE:
                    raise TypeError(f"no ahead-of-time argument check for {t}")
                out.append(("a", "PARAMS", t.ndim))           # the parameter record
            else:
                out.append(("a", dt.str, t.ndim))
        elif t == numba.types.int64:
            out.append(("i", None, 0))
        elif t == numba.types.float64:
            out.append(("f", None, 0))
        else:
            raise TypeError(f"no ahead-of-time argument check for {t}")
    return out


def load():
    """The built module's kernels (:class:`Kernels`), or None."""
    import json
    d = folder()
    path = _path(d)
    if not os.path.exists(path):
        return None
    try:
        with open(os.path.join(d, "signatures.json")) as f:
            sigs = {k: [(a, _descr(b), c) for a, b, c in v] for k, v in json.load(f).items()}
        spec = importlib.util.spec_from_file_location(MODULE, path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return Kernels(mod, sigs)
    except (ImportError, OSError, ValueError, KeyError, AttributeError, TypeError):
        return None


def _descr(d):
    """A dtype from its JSON form (its string, or "PARAMS": the parameter record)."""
    if d == "PARAMS":
        from .grf_kernel_codes import PARAMS_DTYPE
        return PARAMS_DTYPE
    return d
