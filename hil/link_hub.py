"""Run robot-link conversations written as generators: in one thread each, or
all of them on one shared I/O thread (the hub) with a ``selectors`` loop.

A conversation (see :class:`hil.epuck_link.EpuckLink`) yields what it waits for:

* ``(READ, timeout_s)`` -> the bytes that arrived (``b""`` after a wake-up or
  when ``timeout_s`` passed); a transport error is raised at the ``yield``;
* ``(IDLE, timeout_s)`` -> ``None`` after a wake-up or ``timeout_s`` (``None``:
  until woken);
* ``(CALL, fn)`` -> ``fn()``'s result (or its exception, raised at the
  ``yield``): blocking work such as opening a Bluetooth port, which the hub
  runs in a short-lived helper thread so it never stalls the other links.

Why a hub: with one thread per link, 20 links are 20 threads that the control
loop's ``send_all`` wakes one by one, each taking the GIL (and on a loaded
machine, a CPU) from the caller and from each other.  With the hub,
``send_all`` only fills the links' mailboxes and wakes one thread once; that
thread writes every link's command with non-blocking writes (a per-link
outgoing buffer takes what the OS does not; a buffer older than the
transport's write timeout is a transport error), then waits on all the ports
at once.

The hub thread exists while it has conversations: it ends with the last one
(and a new one starts with the next link).
"""
from __future__ import annotations

import collections
import functools
import math
import os
import selectors
import threading
import time
from collections.abc import Callable, Generator

READ, IDLE, CALL = "read", "idle", "call"
POLL_S = 0.002          # a transport without a file descriptor is polled this often
MAX_WAIT_S = 0.25       # the hub never sleeps longer: a lost wake-up costs at most this

_tls = threading.local()


def _fileno(tr):
    f = getattr(tr, "fileno", None)
    return f() if f is not None else None


def _out_deadline(tr):
    f = getattr(tr, "out_deadline", None)
    return f() if f is not None else None


def run_here(gen: Generator, read: Callable[[float], bytes], idle: Callable[[float | None], None]):
    """Drive ``gen`` in this thread: ``read(timeout_s)`` and ``idle(timeout_s)``
    do the waiting; returns the generator's return value."""
    try:
        req = next(gen)
        while True:
            kind, arg = req
            try:
                if kind is READ:
                    val = read(arg)
                elif kind is IDLE:
                    val = idle(arg)
                else:
                    val = arg()
            except BaseException as e:   # raised where the conversation waited
                req = gen.throw(e)
                continue
            req = gen.send(val)
    except StopIteration as stop:
        return stop.value


class deferred_wakes:
    """``with deferred_wakes(): ...`` -- wake-ups of hub tasks made by this
    thread inside the block are collected and signalled once at its end (one
    system call for a whole ``send_all``)."""

    def __enter__(self):
        _tls.depth = getattr(_tls, "depth", 0) + 1
        if _tls.depth == 1:
            _tls.hubs = set()
        return self

    def __exit__(self, *exc):
        _tls.depth -= 1
        if _tls.depth == 0:
            hubs, _tls.hubs = _tls.hubs, set()
            for hub in hubs:
                hub._signal()


class LinkTask:
    """One conversation on the hub.  ``transport()`` returns the port the
    conversation currently owns (or None); it needs ``fileno()`` (int or None),
    ``read(0.0)`` and, for buffered writes, ``out_deadline()`` / ``flush()``."""

    __slots__ = ("deadline", "done", "gen", "hub", "kind", "mask", "on_exit", "reg", "transport")

    def __init__(self, gen, transport: Callable[[], object], on_exit: Callable[[BaseException | None], None]):
        self.gen, self.transport, self.on_exit = gen, transport, on_exit
        self.hub: LinkHub | None = None
        self.kind = None
        self.deadline = math.inf
        self.reg = None                 # (transport, fd) registered with the selector
        self.mask = 0
        self.done = False

    def in_hub(self) -> bool:
        """Whether the calling thread is this task's hub thread."""
        hub = self.hub
        return hub is not None and threading.current_thread() is hub._thread

    def wake(self) -> None:
        """From any thread: end the task's current wait (a new command, close)."""
        hub = self.hub
        if hub is not None and not self.done:
            hub._woken.append(self)
            if getattr(_tls, "depth", 0):
                _tls.hubs.add(hub)
            else:
                hub._signal()


class LinkHub:
    _lock = threading.Lock()            # guards _current and every hub's task count
    _current: LinkHub | None = None

    @classmethod
    def start(cls, task: LinkTask) -> LinkTask:
        """Run ``task`` on the shared hub (started if there is none)."""
        with cls._lock:
            hub = cls._current
            if hub is None:
                hub = cls._current = cls()
            hub._count += 1
            task.hub = hub
            hub._new.append(task)
        hub._signal()
        return task

    def __init__(self) -> None:
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._signalled = False
        self._closed = False
        self._count = 0
        self.errors: collections.deque = collections.deque(maxlen=100)   # the latest, for diagnosis
        self.lost_wakes = 0             # wake-ups only the MAX_WAIT_S cap delivered
        self._tasks: list[LinkTask] = []
        self._new: collections.deque = collections.deque()
        self._woken: collections.deque = collections.deque()
        self._results: collections.deque = collections.deque()
        self._thread = threading.Thread(target=self._run, name="epuck-link-hub", daemon=True)
        self._thread.start()

    def _signal(self) -> None:
        if self._signalled:
            return
        with LinkHub._lock:                   # never write to the pipe of a hub that ended
            if self._closed:
                return
            self._signalled = True
            try:
                os.write(self._wake_w, b"x")
            except (BlockingIOError, OSError):
                pass

    # ------------------------------------------------------------ hub thread
    def _run(self) -> None:
        while True:
            try:
                self._once()
            except Exception as e:        # keep serving the other links
                self.errors.append(e)
                time.sleep(0.001)
            if self._exit_if_idle():
                return

    def _timeout(self, now: float):
        timeout = None
        for t in self._tasks:
            d = t.deadline
            if t.mask & selectors.EVENT_WRITE:
                tr = t.transport()
                if tr is not None:
                    d = min(d, _out_deadline(tr) or math.inf)
            if d < math.inf:
                timeout = d - now if timeout is None else min(timeout, d - now)
        return None if timeout is None else max(0.0, timeout)

    def _once(self) -> None:
        timeout = self._timeout(time.monotonic())
        capped = timeout is None or timeout > MAX_WAIT_S
        events = self._sel.select(MAX_WAIT_S if capped else timeout)
        if capped and not events and (self._new or self._woken or self._results):
            self.lost_wakes += 1        # work was queued but nobody woke us: a bug, counted
        ready: dict[LinkTask, int] = {}
        for key, mask in events:
            if key.data is None:
                try:
                    while os.read(self._wake_r, 4096):
                        pass
                except (BlockingIOError, OSError):
                    pass
            else:
                ready[key.data] = mask
        # After draining the pipe, before taking the queues: a wake from now on
        # writes a new byte (the next select returns at once), and a wake that
        # saw the flag still set has queued its task before this point.  The
        # other order (clear, then drain) could drain a wake's byte and leave
        # the flag set with an empty pipe: every later wake was then skipped
        # and a hub with only untimed waits slept for ever.
        self._signalled = False
        while self._new:
            t = self._new.popleft()
            self._tasks.append(t)
            self._step(t, t.gen.__next__)
        while self._results:
            t, ok, val = self._results.popleft()
            self._step(t, functools.partial(t.gen.send if ok else t.gen.throw, val))
        woken = set()
        while self._woken:
            woken.add(self._woken.popleft())
        now = time.monotonic()
        for t in list(self._tasks):
            if t.done or t.kind is CALL:
                continue
            mask = ready.get(t, 0)
            tr = t.transport()
            try:
                if t.mask & selectors.EVENT_WRITE and tr is not None and (
                        mask & selectors.EVENT_WRITE or now >= (_out_deadline(tr) or math.inf)):
                    tr.flush()              # raises when the OS took nothing for too long
                readable = bool(mask & selectors.EVENT_READ)
                if t in woken or now >= t.deadline or (t.kind is READ and readable):
                    data = None
                    if t.kind is READ:
                        data = tr.read(0.0) if tr is not None and (readable or now >= t.deadline) else b""
                    self._step(t, functools.partial(t.gen.send, data))
                elif (t.mask & selectors.EVENT_WRITE) != self._want_write(tr):
                    self._rearm(t)
            except Exception as e:     # a transport error: raised where the task waits
                self._step(t, functools.partial(t.gen.throw, e))

    @staticmethod
    def _want_write(tr) -> int:
        return selectors.EVENT_WRITE if _out_deadline(tr) is not None else 0

    def _step(self, t: LinkTask, advance) -> None:
        for _ in range(10):
            try:
                req = advance()
            except StopIteration:
                self._finish(t, None)
                return
            except BaseException as e:      # the conversation crashed (it has stopped its robot)
                self._finish(t, e)
                return
            try:
                self._arm(t, req)
                return
            except Exception as e:          # e.g. the selector refused the port: the task hears of it
                advance = functools.partial(t.gen.throw, e)
        self._finish(t, RuntimeError("link task kept failing to wait"))

    def _arm(self, t: LinkTask, req) -> None:
        kind, arg = req
        now = time.monotonic()
        t.kind = kind
        if kind is CALL:
            t.deadline = math.inf
            self._register(t, None, None, 0)
            threading.Thread(target=self._call, args=(t, arg), name="epuck-link-open",
                             daemon=True).start()
            return
        if kind is READ:
            t.deadline = now + max(0.0, arg)
        else:
            t.deadline = math.inf if arg is None else now + max(0.0, arg)
        tr = self._rearm(t)
        if kind is READ and _fileno(tr) is None:
            t.deadline = min(t.deadline, now + POLL_S)   # no descriptor: poll

    def _rearm(self, t: LinkTask):
        tr = t.transport()
        fd = _fileno(tr)
        mask = 0
        if fd is not None:
            mask = (selectors.EVENT_READ if t.kind is READ else 0) | self._want_write(tr)
        self._register(t, tr, fd, mask)
        return tr

    def _register(self, t: LinkTask, tr, fd, mask: int) -> None:
        sel = self._sel
        same = t.reg is not None and t.reg[0] is tr and t.reg[1] == fd
        if t.reg is not None and (not same or not mask):
            try:
                sel.unregister(t.reg[1])
            except (KeyError, ValueError, OSError):
                pass
            t.reg, t.mask = None, 0
        if not mask:
            return
        if t.reg is None:
            sel.register(fd, mask, t)
            t.reg = (tr, fd)
        elif mask != t.mask:
            sel.modify(fd, mask, t)
        t.mask = mask

    def _call(self, t: LinkTask, fn) -> None:
        try:
            res = (t, True, fn())
        except BaseException as e:
            res = (t, False, e)
        self._results.append(res)
        self._signal()

    def _finish(self, t: LinkTask, err: BaseException | None) -> None:
        t.done = True
        try:
            self._register(t, None, None, 0)
        finally:
            if t in self._tasks:
                self._tasks.remove(t)
            try:
                t.on_exit(err)
            except Exception as e:
                self.errors.append(e)
            with LinkHub._lock:
                self._count -= 1

    def _exit_if_idle(self) -> bool:
        with LinkHub._lock:
            if self._count or self._new or self._results:
                return False
            if LinkHub._current is self:
                LinkHub._current = None
            self._closed = True
        self._sel.close()
        os.close(self._wake_r)
        os.close(self._wake_w)
        return True
