"""Compiled (numba) kernels of the emulated sensing and of one GRF controller
tick: serial loops per robot, ``cache=True``, no fastmath, numpy's division
semantics (``error_model="numpy"``).

They compute what the numpy reference in :mod:`hil.mocap_emulation` and
:mod:`hil.grf_controller` computes, operation for operation where it matters
(same formulas in the same order, the same summation order per robot), so the
chosen velocities agree to the last bits and the energies to rounding of a
few sums.  Everything random is drawn in numpy by the caller, and cos/sin/log
are evaluated there too, so results do not depend on the path (numpy's SIMD
log differs from libm's in the last bit on AVX-512 machines).

The kernels (in :mod:`hil.grf_kernel_jit`, imported at first use) know
nothing about Sensing or GRFParams: the wrappers pass plain arrays and one
typed parameter record (:data:`PARAMS_DTYPE`, built once per GRFParams by
:func:`hil.grf_tick.kernel_params`), whose option fields hold the named
codes below.  Where numba is missing (``available()`` is False) the numpy
path runs.
"""
from __future__ import annotations

import os

import numpy as np

# "auto" (kernel where numba imports), "numpy" (the reference path) or "kernel".
BACKEND_ENV = "HIL_GRF_BACKEND"
BACKENDS = ("auto", "numpy", "kernel")
_JIT: list = []                          # the imported grf_kernel_jit module, or None when numba is missing


def jit():
    """The compiled kernels' module (imported at the first call), or None
    where numba does not import."""
    if not _JIT:
        try:
            from . import grf_kernel_jit
        except ImportError:
            grf_kernel_jit = None
        _JIT.append(grf_kernel_jit)
    return _JIT[0]


AOT_ENV = "HIL_GRF_AOT"          # "0": never load or build the ahead-of-time module
_AOT: list = []                  # the loaded ahead-of-time module (hil.grf_kernel_aot), or None


def aot():
    """The ahead-of-time compiled kernels (:mod:`hil.grf_kernel_aot`) where
    built for this source and machine, else None (looked up once)."""
    if not _AOT:
        mod = None
        if os.environ.get(AOT_ENV) != "0" and _numba_installed():
            try:
                from . import grf_kernel_aot
                mod = grf_kernel_aot.load()
            except Exception:        # a broken build must not stop the controller: the jit kernels
                mod = None
        _AOT.append(mod)
    return _AOT[0]


def _numba_installed() -> bool:
    """numba can be imported (without importing it); the ahead-of-time
    module is numba's build and is used only where numba is."""
    import importlib.util
    try:
        return importlib.util.find_spec("numba") is not None
    except (ImportError, ValueError):        # sys.modules["numba"] = None
        return False


def available() -> bool:
    return aot() is not None or jit() is not None


def loaded() -> set[str]:
    """Kernels loaded in this process so far (all four once the ahead-of-
    time module is; else those loaded from numba's cache or compiled)."""
    from .grf_kernel_aot import NAMES
    return set(NAMES) if _AOT and _AOT[0] is not None else set(_LOADED)


# the option codes and the parameter record (hil.grf_kernel_codes: the kernels' own description)
from .grf_kernel_codes import (CIRCLE_CURRENT, CIRCLE_PER_SAMPLE, CIRCLING_CODES, PARAMS_DTYPE,  # noqa: E402,F401
                               PUSH_OCCLUSION, PUSH_RULE_CODES, PUSH_TOWARDS_GOAL, PUSH_TOWARDS_GOAL_CONTACT,
                               SAT_EUCLIDEAN, SAT_LINF, SATURATION_CODES, TIE_CODES, TIE_CXX, TIE_EXACT)


_ENV_BACKEND: list[str] = []     # HIL_GRF_BACKEND, read once


def _resolve(backend: str | None) -> str:
    if backend is None:
        if not _ENV_BACKEND:
            _ENV_BACKEND.append(os.environ.get(BACKEND_ENV, "auto"))
        backend = _ENV_BACKEND[0]
    return backend


def use_kernel(backend: str | None) -> bool:
    """Whether to run the compiled kernel for ``backend`` (None: the
    HIL_GRF_BACKEND environment variable, read once; default "auto")."""
    b = _resolve(backend)
    if b == "auto":
        return available()
    if b not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {b!r}")
    if b == "kernel" and not available():
        raise RuntimeError("backend 'kernel' needs numba, which is not importable here")
    return b == "kernel"


# ------------------------------------------------------ first compile
# A kernel that numba's cache does not hold takes 2-10 s to compile.  With
# the "auto" backend that compile runs in a background process while the
# caller takes the numpy path, whose results are the same: the build of the
# ahead-of-time module (hil.grf_kernel_aot, all four kernels), used as soon
# as it has ended; where that build is disabled or failed, each kernel's own
# build into numba's cache (hil.grf_kernel_build, one at a time), loaded
# from the cache once ended.  HIL_GRF_BUILD=inline compiles in the calling
# process instead (as the "kernel" backend always does).
BUILD_ENV = "HIL_GRF_BUILD"
_LOADED: set[str] = set()            # kernels that run now (loaded, or compiled here on their next call)
_QUEUE: list[tuple[str, bytes]] = []     # builds waiting for the running one: (name, pickled signature)
_BUILD: dict = {}                    # "proc", "name": the running build


def run(name: str, backend: str | None, *args) -> bool:
    """Run kernel ``name`` on ``args`` (the caller has checked
    :func:`use_kernel`): the ahead-of-time module's where it is built, else
    the jit kernel.  False, and nothing run, when the backend is "auto" and
    the kernel is still being compiled in the background: the caller takes
    the numpy path for this call."""
    m = aot()
    if m is None:
        m = _aot_build_ended()
    if m is not None:
        try:
            getattr(m, name)(*args)
            return True
        except TypeError:            # argument types it was not built for: the jit kernel
            pass
    elif "aot_proc" not in _BUILD and os.environ.get(AOT_ENV) != "0":
        _BUILD["aot_proc"] = _spawn(["--aot"], b"")      # once per process; for this one and the next
    if name not in _LOADED and _resolve(backend) == "auto" and not _ready(name, args):
        return False
    getattr(jit(), name)(*args)
    return True


def _aot_build_ended():
    """The ahead-of-time module once this process' background build of it
    has ended (None before, or when the build failed)."""
    proc = _BUILD.get("aot_proc")
    if proc is None or proc.poll() is None:
        return None
    _BUILD["aot_proc"] = None
    _AOT.clear()
    return aot()


def _ready(name: str, args) -> bool:
    """Whether kernel ``name`` can run now: loaded, or loadable from numba's
    cache; else False while the ahead-of-time build runs, or its own build
    is started or queued (the ahead-of-time module disabled or failed)."""
    _poll_builds()
    if name == _BUILD.get("name") or any(n == name for n, _ in _QUEUE):
        return False                         # being built: one process poll per call
    checked = _BUILD.setdefault("checked", set())
    if name in checked and _BUILD.get("aot_proc") is not None:
        return False                         # not in numba's cache: wait for the module
    checked.add(name)
    try:
        disp = getattr(jit(), name)
        import numba
        sig = tuple(numba.typeof(a) for a in args)
        if (os.environ.get(BUILD_ENV) == "inline" or name in _BUILD.setdefault("done", set())
                or disp.overloads.get(sig) is not None or _load(disp, sig)):
            _LOADED.add(name)                # (a finished build that did not fill the cache: compile here)
            return True
        if _BUILD.get("aot_proc") is not None:
            return False
        import pickle
        _QUEUE.append((name, pickle.dumps(sig)))
    except Exception:            # numba's cache API moved: compile here, as before
        _LOADED.add(name)
        return True
    _poll_builds()
    return False


def _load(disp, sig) -> bool:
    """Load ``disp``'s overload for ``sig`` from numba's cache (as
    ``Dispatcher.compile`` does before it compiles); False when not cached."""
    cres = disp._cache.load_overload(sig, disp.targetctx)
    if cres is None:
        return False
    disp.targetctx.insert_user_function(cres.entry_point, cres.fndesc, [cres.library])
    disp.add_overload(cres)
    return True


def _poll_builds() -> None:
    """Note a finished build, start the next queued one."""
    proc = _BUILD.get("proc")
    if proc is not None:
        if proc.poll() is None:
            return
        _BUILD.setdefault("done", set()).add(_BUILD.pop("name"))
        _BUILD["proc"] = None
    if _QUEUE:
        name, blob = _QUEUE.pop(0)
        proc = _spawn([name], blob)
        if proc is None:
            _BUILD.setdefault("done", set()).add(name)     # compile here on the next call
            return
        _BUILD["proc"], _BUILD["name"] = proc, name


def _spawn(argv: list[str], stdin: bytes):
    """``python -m hil.grf_kernel_build ARGV`` in the background (its own
    session: it finishes, filling the cache, after a Ctrl-C here), or None."""
    import subprocess
    import sys
    try:
        proc = subprocess.Popen([sys.executable, "-m", "hil.grf_kernel_build", *argv], stdin=subprocess.PIPE,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        proc.stdin.write(stdin)
        proc.stdin.close()
    except OSError:
        return None
    return proc


def building() -> list[str]:
    """What is being compiled in the background or queued for it: "aot"
    (the ahead-of-time module), kernel names (their own builds)."""
    _poll_builds()
    proc = _BUILD.get("aot_proc")
    return ((["aot"] if proc is not None and proc.poll() is None else []) +
            ([_BUILD["name"]] if _BUILD.get("proc") is not None else []) + [n for n, _ in _QUEUE])
