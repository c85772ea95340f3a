"""The request/reply conversation (e-puck1 text and binary, e-puck2 over
Bluetooth; WiFi on inline lockstep links): one request, read until its
acknowledgement, with pipelining, retries and the loss deadline.

Written as generators that yield what they wait for (``hil.link_hub``:
``READ``, ``IDLE``); the link (``hil.epuck_link.EpuckLink``) drives them and
owns the port.

* A newer drive or stop handed over while a reply is awaited is written at
  once (at most :data:`MAX_OUTSTANDING`): the robot answers in order, so the
  older replies are counted off and the newest one acknowledges.  Every reply
  is a latency sample from the write it answers (the oldest outstanding).
* An exchange without its acknowledgement within ``timeout_s``, counted from
  the oldest unanswered request, raises :class:`LinkTimeout`.
* A reply that proves the request was garbled or answered out of step
  (:attr:`Verdict.RETRY`) drains the input and sends again, at most
  ``max_retries`` times, each with a fresh timeout.
"""
from __future__ import annotations

import collections
import time

from hil import epuck_codec as C
from hil.link_dialects import Exchange, Verdict
from hil.link_hub import IDLE, READ
from hil.link_state import ConversationHost, LinkJob, JobKind
from hil.link_transport import LinkError, LinkTimeout

MAX_OUTSTANDING = 3


class RequestReply:
    def __init__(self, link: ConversationHost) -> None:
        self.link = link                    # the host: port, open/lose/release, options
        self.st = link.st
        self.dialect = link.dialect
        self.decoder = self.dialect.new_decoder()
        self._dirty = True                  # drain before the first write on a fresh port
        self._ex_job: LinkJob | None = None
        # inline (lockstep) links read in the caller's thread: the conversation
        # calls the read itself instead of yielding it to run_here (the same
        # call with the same timeout, one generator round trip less a reply)
        self._read_now = link._read if link.options.inline else None

    # ------------------------------------------------------------ worker
    def connect(self):
        """Open the port and send a stop; connected once it is acknowledged."""
        if not (yield from self.link.open()):
            return False
        self._dirty = True
        try:
            yield from self.exchange(self.dialect.stop())
        except LinkError as e:
            self.link.lose(e)
            return False
        with self.st.cv:
            self.st.count["stops_acked"] += 1
        self.st.connected()
        return True

    def step(self):
        """Wait for the next job (command, deadman stop, keep-alive) and run it."""
        st = self.st
        while not st.closing:
            with st.cv:
                job, wait = st.due_job(time.monotonic(), streaming=False)
            if job is not None:
                yield from self.run_job(job)
                return
            try:
                yield (IDLE, wait)
            except LinkError as e:          # hub: an earlier write the OS never took
                self.link.lose(e)
                return

    def shutdown(self):
        """Worker exit: stop the robot (reconnecting once if needed), close."""
        try:
            if self.link.tr is None:
                yield from self.connect()              # sends and awaits a stop
            else:
                try:
                    yield from self.exchange(self.dialect.stop())
                except LinkError:
                    try:                     # one more chance
                        yield from self.exchange(self.dialect.stop())
                    except LinkError as e:
                        self.st.last_error = f"final stop not acknowledged: {e}"
        except Exception as e:
            self.st.last_error = f"final stop failed: {e!r}"
        finally:
            self.link.release()

    def _job_exchange(self, job: LinkJob) -> Exchange:
        if job.kind is JobKind.DRIVE:
            return self.dialect.drive(job.left, job.right)
        if job.kind is JobKind.STOP:
            return self.dialect.stop()
        return self.dialect.poll(self.st.speeds)

    def run_job(self, job: LinkJob):
        ex = self._job_exchange(job)
        poll = job.kind is JobKind.POLL
        try:
            # inline (lockstep) links: exactly one exchange per command, as before
            yield from self.exchange(ex, None if poll else job.t_enqueued,
                                     job=None if self.link.options.inline else job)
        except LinkError as e:
            self.link.lose(e)
            return
        done = self._ex_job or job          # a later command may have been pipelined
        self.st.acked(done.kind, done.seq, done.left, done.right)

    def run_inline(self, job: LinkJob) -> None:
        """Inline links (the caller's thread): :meth:`run_job`, where a reply
        the port already holds when the write returns (the in-process
        loopback) is read and judged at once, without a generator; any other
        course (no reply yet, part of one, a retry, an error) goes on in
        :meth:`exchange` from where it stands."""
        ex = self._job_exchange(job)
        try:
            try:
                outstanding = self._start(ex, None if job.kind is JobKind.POLL else job.t_enqueued, None)
                data = self.link.tr.read(0.0)       # inline: what link._read(0.0) reads
                verdict = None
                if data:
                    verdict, _ = self._replies(data, ex, outstanding, self.link.options.max_retries > 0)
            except LinkError:
                raise
            except Exception as e:         # transport-specific errors (OSError, ...)
                raise LinkError(f"{self.link.name}: {e!r}") from e
            if verdict is not Verdict.ACK:
                self.link._sync(self.exchange(ex, started=(outstanding, verdict)))
        except LinkError as e:
            self.link.lose(e)
            return
        self.st.acked(job.kind, job.seq, job.left, job.right)

    # ---------------------------------------------------------- exchange
    def _observe(self, rep) -> None:
        st = self.st
        if isinstance(rep, C.Battery):
            st.battery_raw, st.battery_t = rep.raw, time.monotonic()
        elif isinstance(rep, C.SensorPacket):
            st.battery_raw, st.battery_t = rep.battery_raw, time.monotonic()
        elif isinstance(rep, C.Banner):
            st.count["banners"] += 1
        elif isinstance(rep, C.CommandNotFound):
            st.count["not_found"] += 1
        elif isinstance(rep, C.Stray):
            st.count["stray"] += 1

    def _send(self, ex: Exchange, drain: bool) -> float:
        tr = self.link.tr
        self.dialect.begin(self.decoder, ex)
        if drain:
            self.st.count["discarded_bytes"] += tr.discard_input() or 0
        t0 = time.monotonic()
        tr.write(ex.request)
        return t0

    def _pipeline(self, outstanding: collections.deque) -> Exchange | None:
        """Write a newer drive/stop now, while earlier replies are awaited."""
        nxt = self.st.take_pipelined()
        if nxt is None:
            return None
        ex = self.dialect.drive(nxt.left, nxt.right) if nxt.kind is JobKind.DRIVE else self.dialect.stop()
        self.dialect.more(self.decoder, ex)
        t0 = time.monotonic()
        self.link.tr.write(ex.request)
        self.st.record_write(nxt.t_enqueued, t0)
        self.st.count["exchanges"] += 1
        self.st.count["pipelined"] += 1
        outstanding.append(t0)
        self._ex_job = nxt
        return ex

    def _start(self, ex: Exchange, t_enqueued: float | None, job: LinkJob | None) -> collections.deque:
        """Write an exchange's request; the outstanding write times (oldest first)."""
        st = self.st
        st.count["exchanges"] += 1
        self._ex_job = job
        t0 = self._send(ex, self.dialect.drain_before_write or self._dirty)
        self._dirty = False
        st.record_write(t_enqueued, t0)
        return collections.deque([t0])

    def exchange(self, ex: Exchange, t_enqueued: float | None = None, job: LinkJob | None = None,
                 started: tuple | None = None):
        """Write one request and read until it is acknowledged (or raise).

        With ``job`` (a worker's drive/stop/poll), newer commands handed over
        meanwhile are pipelined (see the module doc).  ``started``:
        (outstanding write times, verdict of the replies read so far) of a
        request :meth:`run_inline` wrote already.  Returns the reply."""
        st = self.st
        opt = self.link.options
        try:
            outstanding, verdict = started or (self._start(ex, t_enqueued, job), None)
            retries = 0
            while True:
                if verdict is Verdict.RETRY:
                    retries += 1
                    st.count["retries"] += 1
                    outstanding = collections.deque([self._send(ex, True)])
                if job is not None and len(outstanding) < MAX_OUTSTANDING:
                    ex = self._pipeline(outstanding) or ex
                deadline = outstanding[0] + opt.timeout_s
                # read first: a preempted worker must not time out on a reply
                # that is already waiting
                wait = max(0.0, deadline - time.monotonic())
                data = self._read_now(wait) if self._read_now is not None else (yield (READ, wait))
                verdict = None
                if not data:
                    if time.monotonic() >= deadline:
                        raise LinkTimeout(f"{self.link.name}: no acknowledgement within "
                                          f"{opt.timeout_s * 1000:.0f} ms")
                    continue
                verdict, rep = self._replies(data, ex, outstanding, retries < opt.max_retries)
                if verdict is Verdict.ACK:
                    return rep
        except LinkError:
            raise
        except Exception as e:             # transport-specific errors (OSError, ...)
            raise LinkError(f"{self.link.name}: {e!r}") from e

    def _replies(self, data: bytes, ex: Exchange, outstanding: collections.deque, may_retry: bool):
        """Feed the decoder: (ACK, reply) once the newest request is
        acknowledged, (RETRY, None) when it must be sent again (and
        ``may_retry``), else (None, None)."""
        st = self.st
        for rep in self.decoder.feed(data):
            if type(rep) is not C.Speeds:    # a drive's acknowledgement: nothing to note
                self._observe(rep)
            if len(outstanding) > 1:           # an older request's reply
                if self.dialect.answers(rep):
                    # its latency runs from its own write (the oldest
                    # outstanding), not from the newest
                    st.rtt.add(time.monotonic() - outstanding.popleft())
                continue
            verdict = ex.accept(rep)
            if verdict is Verdict.ACK:
                now = time.monotonic()
                st.rtt.add(now - outstanding[0])
                st.last_io = now
                st.count["acked"] += 1
                if not self.dialect.drain_before_write:
                    st.count["discarded_bytes"] += self.link.tr.discard_input() or 0
                return Verdict.ACK, rep
            if verdict is Verdict.RETRY and may_retry:
                return Verdict.RETRY, None
        return None, None
