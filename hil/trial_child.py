"""A server trial in a child process (fallback, replay): the parts come from
the builder (:func:`hil.builder.build_child_trial`); ticks go up a queue,
controls come down a pipe, and the child e-stops itself when the pipe breaks
or the server dies."""
from __future__ import annotations

import threading
import time
import traceback
from typing import Callable

import numpy as np


def frame_msg(frame):
    """A frame as plain data for the queue (time, index, body -> (x, y, yaw, valid))."""
    if frame is None:
        return None
    return (frame.t, frame.index, {k: (b.x, b.y, b.yaw, b.valid) for k, b in frame.bodies.items()})


def watch_parent(parent_pid: int | None, on_gone: Callable[[], None], every_s: float = 0.2,
                 grace_s: float = 5.0) -> threading.Thread | None:
    """In a child process: when ``parent_pid`` is no longer the parent (it
    died; the child was re-parented), call ``on_gone`` and, if the process is
    still alive ``grace_s`` later, exit it."""
    import os
    if not parent_pid:
        return None

    def run():
        while os.getppid() == parent_pid:
            time.sleep(every_s)
        try:
            on_gone()
        finally:
            time.sleep(grace_s)
            os._exit(3)
    t = threading.Thread(target=run, name="watch-parent", daemon=True)
    t.start()
    return t


def _controls(ctrl, parts, runner, info: dict) -> None:
    """The server's controls, until a stop or an e-stop (a broken pipe is an e-stop)."""
    while True:
        try:
            op, arg = ctrl.recv()
        except (EOFError, OSError):
            op, arg = "estop", "server gone"
        if op == "estop":
            info["estop_plant_t"] = parts.sim_time_s()
            info["estop_tick_t"] = parts.clock.now()
            runner.stop("estop")
            if parts.direct_io:        # no link to race: stop the plant's wheels now
                parts.io.stop_all()
            return
        if op == "stop":
            runner.stop(arg or "stopped")
            return
        if op == "goal":
            runner.change_goal(arg)
        elif op == "fail":
            try:
                runner.fail_robot(arg)
            except ValueError:
                pass


def child_main(spec: dict, out_q, ctrl) -> None:
    """Entry point of a fallback / replay child process (spawn)."""
    from .builder import build_child_trial
    from .jsonable import jsonable as _jsonable
    try:
        parts = build_child_trial(spec)
        try:
            runner = parts.runner()
            if runner.live_rerun_url:
                out_q.put(("live", runner.live_rerun_url, None))
            runner.on_tick = lambda status: out_q.put(("tick", status, frame_msg(parts.frames.last)))
            info: dict = {}
            threading.Thread(target=_controls, args=(ctrl, parts, runner, info), daemon=True).start()

            def parent_gone():
                # the server died without closing the pipe (or it is held open):
                # stop the robots and end; never outlive the server for long
                info["parent_gone"] = True
                runner.stop("estop")
                try:
                    parts.io.stop_all()
                except Exception:
                    pass
            watch_parent(spec.get("parent_pid"), parent_gone)
            out_q.put(("running", None, None))
            result = runner.run()
        finally:
            try:
                parts.close()
            except Exception:
                pass
        summary = result.summary()
        if spec.get("commands_path"):       # a replay's product: what the controller chose, tick by tick
            np.save(spec["commands_path"], np.array(result.chosen_velocities))
        if parts.plant_stepped:
            info["final_plant_t"] = parts.plant.time_s
            info["final_commands_zero"] = bool(np.all(parts.plant._commands == 0))
            if "estop_plant_t" in info:
                info["estop_latency_ticks"] = parts.estop_latency_ticks(info["estop_plant_t"])
        summary["process"] = info
        if spec.get("plant"):
            summary["plant"] = spec["plant"]
        out_q.put(("done", _jsonable(summary), None))
    except BaseException as e:
        out_q.put(("error", f"{type(e).__name__}: {e}", traceback.format_exc()))
