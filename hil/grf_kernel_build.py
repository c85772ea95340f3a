"""Compile one kernel of :mod:`hil.grf_kernel_jit` for one signature into
numba's cache, in a process of its own (started by ``hil.grf_kernel`` when a
kernel is not cached, so the caller runs the numpy path meanwhile).

    python -m hil.grf_kernel_build NAME < pickled signature (tuple of numba types)
    python -m hil.grf_kernel_build --aot      (hil.grf_kernel_aot's module; one build at a time)
"""
from __future__ import annotations

import pickle
import sys


# ------------------------------------------- the ahead-of-time module's build
# (here, not in hil.grf_kernel_aot: the loader stays below the controller it
# serves; the build runs the controller to capture the kernels' signatures)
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
    """Compile :mod:`hil.grf_kernel_aot`'s module into its folder (atomically); its path."""
    import os
    import tempfile
    import warnings
    import numba
    from . import grf_kernel_aot as A
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from numba.pycc import CC
    from . import grf_kernel_jit as J
    sigs = signatures()
    d = A.folder()
    os.makedirs(d, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=d) as tmp:
        cc = CC(A.MODULE)
        cc.output_dir = tmp
        cc.target_cpu = "host"               # the folder is per machine
        cc.verbose = False
        for name in A.NAMES:
            cc.export(name, numba.void(*sigs[name]))(getattr(J, name).py_func)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cc.compile()
        import json
        with open(os.path.join(tmp, "signatures.json"), "w") as f:
            json.dump({k: A._spec(v) for k, v in sigs.items()}, f)
        os.replace(os.path.join(tmp, "signatures.json"), os.path.join(d, "signatures.json"))
        os.replace(A._path(tmp), A._path(d))            # last: the module's presence means both are there
    return A._path(d)


def build_aot() -> int:
    import os
    import time
    from . import grf_kernel_aot
    d = grf_kernel_aot.folder()
    os.makedirs(d, exist_ok=True)
    lock = os.path.join(d, "building")
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        if time.time() - os.path.getmtime(lock) < 900:
            return 0                     # another process builds it
        os.unlink(lock)                  # a build that died
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    try:
        if grf_kernel_aot.load() is None:
            build()
    finally:
        os.close(fd)
        os.unlink(lock)
    return 0


def main() -> int:
    if sys.argv[1] == "--aot":
        return build_aot()
    from . import grf_kernel_jit
    name = sys.argv[1]
    sig = pickle.loads(sys.stdin.buffer.read())
    getattr(grf_kernel_jit, name).compile(sig)      # cache=True: written to numba's cache
    return 0


if __name__ == "__main__":
    sys.exit(main())
