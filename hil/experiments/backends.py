"""Where a sweep's runs execute: this process, a local process pool, or Ray.

A backend has one method, ``run(fn, jobs)``, a generator yielding
``(job, fn(job))`` in completion order.  Closing the generator (or Ctrl-C
while it waits) stops every worker it started.  Results do not depend on
the backend: each job carries its own seed.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
from typing import Callable, Iterable, Iterator


def _worker_init() -> None:
    # Ctrl-C goes to the whole process group: only the driver handles it,
    # and it stops the pool.  If the driver dies (SIGKILL), so do we.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import ctypes
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _call_indexed(arg):
    fn, i, job = arg
    return i, fn(job)


class SerialBackend:
    """Runs the jobs one after the other in this process."""

    name = "serial"

    def run(self, fn: Callable, jobs: Iterable) -> Iterator:
        for job in jobs:
            yield job, fn(job)


class LocalBackend:
    """A pool of ``workers`` processes (default: every core); one worker runs in-process."""

    name = "local"

    def __init__(self, workers: int | None = None, start_method: str = "spawn"):
        self.workers = workers or os.cpu_count() or 1
        if self.workers < 1:
            raise ValueError("workers must be at least 1")
        self.start_method = start_method

    def run(self, fn: Callable, jobs: Iterable) -> Iterator:
        jobs = list(jobs)
        if self.workers == 1 or len(jobs) <= 1:
            yield from SerialBackend().run(fn, jobs)
            return
        ctx = mp.get_context(self.start_method)
        pool = ctx.Pool(min(self.workers, len(jobs)), initializer=_worker_init)
        clean = False
        try:
            for i, result in pool.imap_unordered(_call_indexed, [(fn, i, j) for i, j in enumerate(jobs)],
                                                 chunksize=1):
                yield jobs[i], result
            clean = True
        finally:
            if clean:
                pool.close()
            else:          # interrupted, closed early or failed: stop the workers now
                pool.terminate()
            pool.join()


class RayBackend:
    """Ray tasks, one CPU each.  ``address=None`` or ``"local"`` starts a private
    local instance (loopback only, no dashboard, no usage reporting); any other
    address (``auto``, ``ray://head:10001``) joins that cluster, whose nodes
    must have this package installed."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, **init_kwargs):
        self.address = address or "local"
        self.num_cpus = num_cpus
        self.init_kwargs = init_kwargs

    def _init(self):
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")   # no usage report to the internet
        if self.address == "local":
            # A single-node instance that uses (and listens on) the loopback
            # address only, as Ray does on macOS/Windows; its processes
            # inherit the variable.
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        import ray
        if ray.is_initialized():
            return ray, False
        kw = dict(self.init_kwargs)
        kw.setdefault("log_to_driver", False)
        if self.address == "local":
            try:   # ray imported before the variable was set
                from ray._private import ray_constants
                ray_constants.ENABLE_RAY_CLUSTER = os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] not in ("0", "false", "False")
            except (ImportError, AttributeError):
                pass
            kw.setdefault("include_dashboard", False)
            kw.setdefault("object_store_memory", 128 * 1024 * 1024)
            if self.num_cpus:
                kw.setdefault("num_cpus", self.num_cpus)
        ray.init(address=self.address, **kw)
        return ray, True

    def run(self, fn: Callable, jobs: Iterable) -> Iterator:
        jobs = list(jobs)
        if not jobs:
            return
        ray, started = self._init()
        try:
            remote = ray.remote(num_cpus=1)(fn)
            refs = {remote.remote(j): j for j in jobs}
            pending = list(refs)
            try:
                while pending:
                    ready, pending = ray.wait(pending, num_returns=1)
                    for ref in ready:
                        yield refs[ref], ray.get(ref)
            finally:
                for ref in pending:
                    try:
                        ray.cancel(ref, force=True)
                    except Exception:
                        pass
        finally:
            if started:
                ray.shutdown()


def make_backend(kind: str = "local", workers: int | None = None, ray_address: str | None = None):
    if kind == "local":
        return LocalBackend(workers)
    if kind == "serial":
        return SerialBackend()
    if kind == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise RuntimeError("the ray backend needs Ray: pip install 'grf-hil[ray]'") from None
        return RayBackend(ray_address, num_cpus=workers)
    raise ValueError(f"unknown backend {kind!r} (local, ray)")
