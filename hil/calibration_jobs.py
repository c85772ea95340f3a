"""Calibration runs as jobs: a registry of kinds (name -> callable) run in
background threads, with progress recorded in the store.

A job callable is ``fn(params: dict, ctx: JobContext) -> dict`` (the result);
it reports ``ctx.progress(fraction, message)`` and should return early when
``ctx.cancelled`` is set.  The server exposes the kinds through thin calls
into :mod:`calibration` (camera, arena) and keeps a ``selftest`` kind (a
short job reporting progress) for checking the plumbing; other code (and
tests) add kinds with :func:`register`.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Callable

from .store import Store


class JobContext:
    def __init__(self, store: Store, job_id: int, out_dir: Path):
        self.store, self.job_id, self.out_dir = store, job_id, out_dir
        self.cancelled = threading.Event()

    def progress(self, fraction: float, message: str = "") -> None:
        self.store.update_job(self.job_id, progress=max(0.0, min(1.0, float(fraction))), message=message)


JobFn = Callable[[dict, JobContext], dict]
KINDS: dict[str, JobFn] = {}


def register(kind: str, fn: JobFn) -> None:
    KINDS[kind] = fn


def _selftest(params: dict, ctx: JobContext) -> dict:
    steps = int(params.get("steps", 5))
    steps = max(1, min(steps, 100))
    delay = max(0.0, min(float(params.get("step_s", 0.05)), 1.0))
    for k in range(steps):
        if ctx.cancelled.is_set():
            return {"steps_done": k, "cancelled": True}
        time.sleep(delay)
        ctx.progress((k + 1) / steps, f"step {k + 1} of {steps}")
    return {"steps_done": steps}


def _images(params: dict) -> list[str]:
    imgs = params.get("images")
    if not isinstance(imgs, list) or not imgs or not all(isinstance(i, str) for i in imgs):
        raise ValueError("params.images: a non-empty list of image paths on the server")
    return imgs


def _camera(params: dict, ctx: JobContext) -> dict:
    from calibration.camera import calibrate_images, save_result
    ctx.progress(0.1, "detecting the board")
    result = calibrate_images(_images(params))
    ctx.progress(0.9, "saving")
    files = save_result(result, ctx.out_dir / "camera.yaml", plot=False)
    return {"summary": result.summary(), "files": [str(f) for f in files]}


def _arena(params: dict, ctx: JobContext) -> dict:
    from calibration.arena import calibrate_floor_images, save_floor
    from calibration.lab_config import floor_markers, load_config
    cfg = load_config(params["config"]) if "config" in params else {}
    ctx.progress(0.1, "detecting floor markers")
    result = calibrate_floor_images(_images(params), floor_markers(cfg), None)
    files = save_floor(result, ctx.out_dir / "floor.yaml", plot=False)
    return {"files": [str(f) for f in files]}


register("selftest", _selftest)
register("camera", _camera)
register("arena", _arena)


class JobManager:
    def __init__(self, store: Store, data_dir: Path):
        self.store, self.data_dir = store, Path(data_dir)
        self.contexts: dict[int, JobContext] = {}

    def start(self, kind: str, params: dict) -> int:
        fn = KINDS.get(kind)
        if fn is None:
            raise KeyError(kind)
        job_id = self.store.create_job(kind, params)
        ctx = JobContext(self.store, job_id, self.data_dir / "calibrations" / str(job_id))
        ctx.out_dir.mkdir(parents=True, exist_ok=True)
        self.contexts[job_id] = ctx

        def run():
            try:
                result = fn(dict(params), ctx)
                state = "cancelled" if ctx.cancelled.is_set() else "finished"
                extra = {"progress": 1.0} if state == "finished" else {}
                self.store.update_job(job_id, state=state, result=result, ended_at=time.time(), **extra)
            except Exception as e:
                self.store.update_job(job_id, state="failed", message=f"{type(e).__name__}: {e}",
                                      ended_at=time.time())
        threading.Thread(target=run, name=f"job-{job_id}", daemon=True).start()
        return job_id

    def cancel(self, job_id: int) -> bool:
        ctx = self.contexts.get(job_id)
        if ctx is None:
            return False
        ctx.cancelled.set()
        return True
