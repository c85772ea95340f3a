"""How a process that plays robots is scheduled: in the real-time round-robin
class, as robots run on their own processors (:func:`run_as_hardware`), and
back to normal time-sharing for the PC side it starts (:func:`run_as_pc`)."""
from __future__ import annotations

import os


def run_as_hardware(whole_process: bool = False) -> bool:
    """Put the calling thread (``whole_process``: every thread the process has),
    and every thread and process started from it afterwards, in the real-time
    round-robin class (SCHED_RR, lowest priority 1): a process
    that plays robots (and their radios) then runs as robots do, on their own
    processors, whatever else loads the machine.  On a shared machine a twin at
    normal priority got no CPU at all for 0.5-1.8 s at a time (measured by
    bench/bench_twin_radio.py --probe), and every robot fell silent at once,
    which no real robot does.  The PC side (``hil serve``) must not be started
    this way (see :func:`run_as_pc`): its stalls are real ones.  False (and
    nothing changed) where the system refuses it."""
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(1))
    except (AttributeError, OSError):
        return False
    if whole_process:               # threads started before (numpy's BLAS workers, ...)
        for tid in os.listdir("/proc/self/task"):
            try:
                os.sched_setscheduler(int(tid), os.SCHED_RR, os.sched_param(1))
            except OSError:
                pass
    return True


def run_as_pc() -> None:
    """The normal time-sharing class again (a ``preexec_fn`` for the server a
    :func:`run_as_hardware` process starts)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def is_hardware_thread(native_id: int | None = None) -> bool:
    """Whether a thread (default: the calling one) runs in the class :func:`run_as_hardware` sets."""
    try:
        return os.sched_getscheduler(native_id or 0) == os.SCHED_RR
    except (AttributeError, OSError):
        return False
