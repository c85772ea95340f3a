"""The bodies of the manager's trials: a hardware trial in a thread of the
server, a fallback or replay trial in a child process watched from a thread.
Both end in :meth:`hil.trial_manager.TrialManager._finish`."""
from __future__ import annotations

import queue
import time
from typing import TYPE_CHECKING

from .gc_pause import freeze_once
from .store import StoreError
from .tick_writer import TickWriter
from .trial_child import child_main
from .trial_handle import TrialHandle
from .trial_requests import live_rerun_target

if TYPE_CHECKING:
    from .trial_manager import TrialManager



def error_text(e: Exception) -> str:
    if isinstance(e, StoreError):
        return f"recording failed: {e}"
    return f"{type(e).__name__}: {e}"


def end_child(proc, out_q, timeout_s: float = 5.0) -> None:
    """Wait for a trial child to exit, reading its queue meanwhile (a child
    cannot exit while its queue's pipe is full), then terminate / kill it."""
    deadline = time.monotonic() + timeout_s
    while proc.is_alive() and time.monotonic() < deadline:
        try:
            out_q.get(timeout=0.05)
        except (queue.Empty, OSError, EOFError, ValueError):
            pass
        except Exception:
            pass
    for end in (proc.terminate, proc.kill):
        if not proc.is_alive():
            break
        end()
        proc.join(2.0)
    proc.join(0.1)


class EstoppedStarting(RuntimeError):
    """An e-stop came while the trial's links were opening: it ends ``estopped``, nothing driven."""


def run_hardware(m: "TrialManager", h: TrialHandle) -> None:
    """A hardware trial, in its thread: built by :func:`hil.builder.build_hardware`; its ticks
    recorded by a writer thread; ends in :meth:`TrialManager._finish`."""
    from .builder import build_hardware
    from .trial import TrialOptions
    parts = writer = None
    summary = error = None

    def opened(p):
        # the links are open: an e-stop latches on them from now on
        h.io, h.latest = p.io, p.latest
        h.extra["pose_source_stats"] = getattr(p.latest.source, "stats", None)  # rate, latency (NatNet)
        if h.estop_requested.is_set():
            p.io.estop()
            raise EstoppedStarting("e-stopped while starting")
        if "stop_requested" in h.extra:
            raise RuntimeError(f"stopped while starting ({h.extra['stop_requested']})")
    try:
        opts = TrialOptions(seed=h.req.seed, max_time_s=h.scn.max_time_s,
                            record_path=(h.dir / "trial.rrd") if h.req.record_rrd else None,
                            live_rerun=live_rerun_target(h.req))
        parts = build_hardware(h.cfg, h.scn, h.robot_names, opts, event=h.event, opened=opened,
                               links=getattr(m, "links", None))      # the server's held links
        h.open_csv(h.robot_names, parts.period_s)
        runner = parts.runner()
        h.clock = parts.clock
        m._announce_live(h, runner.live_rerun_url)
        # rows are written by a writer thread: a stalled disk or database
        # delays the record, not the commands (hil/tick_writer.py)
        writer = TickWriter(h.record_ticks, lambda e: runner.stop(f"recording failed: {e}"),
                            name=f"trial-{h.id}-writer")
        runner.on_tick = lambda st: writer.put(st, parts.frames.last)
        h.runner = runner
        if h.estop_requested.is_set():
            runner.stop("estop")
        elif "stop_requested" in h.extra:       # stopped while links were opening
            runner.stop(h.extra["stop_requested"])
        h.set_state("running")
        h.event("running")
        runner.warm_up()               # compiled kernels loaded before the clock starts
        freeze_once()                  # the start-up heap out of full collections (hil/gc_pause.py)
        # the wall clock starts at the loop's first reading (the set-up above takes a while)
        result = runner.run()
        summary = result.summary()
    except EstoppedStarting:
        h.event("E-STOP while starting: the trial never drove")    # ends estopped (the flag), not failed
    except Exception as e:
        error = error_text(e)
        res = getattr(h.runner, "result", None)
        if res is not None:
            summary = res.summary()
    finally:
        if parts is not None:
            try:
                parts.close()            # stop to every robot, then close; then the pose source
            except Exception:
                pass
        if writer is not None:
            error = writer.finish(error)
        m._finish(h, summary, error)

def run_child(m: "TrialManager", h: TrialHandle) -> None:
    """A fallback / replay trial in a child process (:func:`hil.trial_child.child_main`),
    watched from a thread: its ticks recorded as they come, its controls sent down the pipe."""
    import os
    summary = error = None
    proc = None
    out_q = m._ctx.Queue()
    parent, child = m._ctx.Pipe()
    spec = {"mode": h.mode, "scenario": h.scn, "seed": h.req.seed, "max_time_s": h.scn.max_time_s,
            "parent_pid": os.getpid(),
            "record_path": str(h.dir / "trial.rrd") if h.req.record_rrd else None,
            "link": h.req.link, "realtime_factor": h.req.realtime_factor,
            "replay": h.extra.get("replay"),
            # a replay keeps its chosen velocities, as `hil replay` does (chosen_velocities.npy)
            "commands_path": str(h.dir / "chosen_velocities.npy") if h.mode == "replay" else None,
            # the lab's fitted plant constants (``hil sim2real --fit --config``)
            "plant": h.cfg.plant.constants() if h.cfg is not None and h.cfg.plant else {},
            "live_rerun": live_rerun_target(h.req)}
    try:
        from .builder import control_period_s
        h.open_csv(h.robot_names, control_period_s(h.scn))
        proc = m._ctx.Process(target=child_main, args=(spec, out_q, child), daemon=True,
                                 name=f"trial-{h.id}-{h.mode}")
        proc.start()
        child.close()
        h.proc, h.ctrl = proc, parent
        if h.estop_requested.is_set():
            h._send(("estop", None))
        from .model import BodyPose, Frame
        publish_every = 0.0 if h.req.realtime_factor else 0.05
        while True:
            try:
                first = out_q.get(timeout=0.5)
            except queue.Empty:
                if not proc.is_alive():
                    error = f"trial process exited with code {proc.exitcode}"
                    break
                continue
            batch = [first]
            while len(batch) < 500:
                try:
                    batch.append(out_q.get_nowait())
                except queue.Empty:
                    break
            ticks = []
            end = None
            for kind, a, b in batch:
                if kind == "tick":
                    frame = None
                    if b is not None:
                        t, idx, bodies = b
                        frame = Frame(t, {k: BodyPose(*v) for k, v in bodies.items()}, idx)
                    ticks.append((a, frame))
                elif kind == "running":
                    h.set_state("running")
                    h.event("running")
                elif kind == "live":
                    m._announce_live(h, a)
                else:
                    end = (kind, a, b)
            h.record_ticks(ticks, publish_every)
            if end is not None:
                if end[0] == "done":
                    summary = end[1]
                else:
                    error = end[1]
                    h.extra["traceback"] = end[2]
                break
    except Exception as e:
        error = error_text(e)
    finally:
        if proc is not None:
            if error is not None:
                h._send(("estop", None))     # the trial failed here: its robots stop now
            end_child(proc, out_q)
        try:
            parent.close()
        except Exception:
            pass
        m._finish(h, summary, error)
