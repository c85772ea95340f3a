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
_SOURCES = ("grf_kernel_jit.py", "grf_kernel.py", "grf_kernel_aot.py", "grf_tick.py", "mocap_emulation.py")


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


def load():
    """The built module, or None."""
    path = _path(folder())
    if not os.path.exists(path):
        return None
    try:
        spec = importlib.util.spec_from_file_location(MODULE, path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    except (ImportError, OSError):
        return None
    return mod if all(hasattr(mod, n) for n in NAMES) else None


def signatures() -> dict:
    """{kernel name: numba argument types}, as the wrappers call the kernels
    (captured by running them on a small scene with the calls intercepted)."""
    import numba
    import numpy as np
    from . import grf_kernel as K
    from .grf_controller import GRFParams, choose_velocities
    from .grf_tick import control_tick
    from .mocap_emulation import sense
    out = {}
    real_run = K.run

    def capture(name, backend, *args):
        out.setdefault(name, tuple(numba.typeof(a) for a in args))
        return True
    K.run = capture
    try:
        pos, yaw = np.array([[0.0, 0.0], [0.2, 0.1]]), np.array([0.0, 1.0])
        seg, obs = np.array([[[0.3, -1.0], [0.3, 1.0]]]), np.array([[[-1.0, -1.0], [-1.0, 1.0]]])
        v = np.zeros((2, 2))
        for P in (GRFParams(), GRFParams().with_(profile="paper-real")):
            control_tick(pos, yaw, v, seg, obs, (1.0, 0.0), v, P, np.random.default_rng(0),
                         object_centre=np.zeros(2), backend="kernel")
            s = sense(pos, yaw, v, seg, obs, (1.0, 0.0), P.sensing_radius_m, object_centre=np.zeros(2),
                      backend="kernel")
            choose_velocities(s, v, P, np.random.default_rng(0), backend="kernel")
    finally:
        K.run = real_run
    return out


def build() -> str:
    """Compile the module into :func:`folder` (atomically); its path."""
    import warnings
    import numba
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from numba.pycc import CC
    from . import grf_kernel_jit as J
    sigs = signatures()
    d = folder()
    os.makedirs(d, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=d) as tmp:
        cc = CC(MODULE)
        cc.output_dir = tmp
        cc.target_cpu = "host"               # the folder is per machine
        cc.verbose = False
        for name in NAMES:
            cc.export(name, numba.void(*sigs[name]))(getattr(J, name).py_func)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cc.compile()
        os.replace(_path(tmp), _path(d))
    return _path(d)
