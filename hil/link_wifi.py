"""The e-puck2 WiFi stream protocol (threaded and hub links; inline lockstep
links use the request/reply conversation, ``hil.link_exchange``).

The robot streams a sensor packet on every loop of its socket task (tag and
body in two ``send()`` calls, several packets per read without TCP_NODELAY).
The conversation parses the stream continuously (the decoder is never reset
or flushed while the port is open), keeps the latest state with its arrival
time, judges a command applied only on evidence (:mod:`hil.link_evidence`;
``confirm="packet"``: the first packet after the write), re-sends a command
not shown applied within ``confirm_timeout_s`` (every request carries the
actuators), and raises :class:`LinkTimeout` when no packet came for
``timeout_s``.  Keep-alive repeats the speeds.
"""
from __future__ import annotations

import collections
import time
from dataclasses import dataclass, field

from hil import epuck_codec as C
from hil.link_evidence import AppliedEvidence
from hil.link_hub import READ
from hil.link_state import ConversationHost, ConfirmMode, JobKind
from hil.link_transport import LinkError, LinkTimeout


@dataclass
class Outstanding:
    """A drive/stop written and not yet shown applied."""
    kind: JobKind
    seq: int
    left: int
    right: int
    t_write: float                  # last (re-)write: the re-send clock
    t_first: float                  # first write: latency and evidence start here
    evidence: AppliedEvidence = field(init=False)

    def __post_init__(self) -> None:
        self.evidence = AppliedEvidence(self.left, self.right)


STREAM_COUNTERS = ("packets", "confirmed", "resent", "superseded", "skipped_bytes")


class WifiStream:
    def __init__(self, link: ConversationHost) -> None:
        self.link = link                # the host: port, open/lose/release, options
        self.st = link.st
        self.decoder = C.WifiReplyDecoder()
        self.latest: C.SensorPacket | None = None
        self.latest_t: float | None = None
        self.pkt_times: collections.deque = collections.deque(maxlen=64)
        self.outstanding: Outstanding | None = None
        self.t0 = time.monotonic()
        self.st.count.update(dict.fromkeys(STREAM_COUNTERS, 0))

    # ------------------------------------------------------------ worker
    def step(self):
        st, o = self.st, self.link.options
        try:
            now = time.monotonic()
            with st.cv:
                job, wait = st.due_job(now, streaming=True)
            if job is not None:
                left, right = st.last_req if job.kind is JobKind.POLL else (job.left, job.right)
                self._write(job.kind, job.seq, left, right,
                            None if job.kind is JobKind.POLL else job.t_enqueued)
                wait = 0.0
            deadlines = [self._loss_deadline()]
            if self.outstanding is not None:
                deadlines.append(self.outstanding.t_write + o.confirm_timeout_s)
            if wait is not None:
                deadlines.append(now + wait)
            yield from self._read(max(0.0, min(deadlines) - time.monotonic()))
            self._watch(time.monotonic())
        except LinkError as e:
            self.link.lose(e)

    def connect(self):
        """Open, send a stop, wait until the stream shows it applied."""
        if not (yield from self._open()):
            return False
        o = self.link.options
        try:
            seq = self.st.next_seq()
            self._write(JobKind.STOP, seq, 0, 0, None)
            if not (yield from self._until_confirmed(
                    seq, time.monotonic() + o.timeout_s + 2 * o.confirm_timeout_s)):
                raise LinkTimeout(f"{self.link.name}: stop not shown applied by the sensor stream")
        except LinkError as e:
            self.link.lose(e)
            return False
        self.st.connected()
        return True

    def shutdown(self):
        st = self.st
        try:
            if self.link.tr is None:
                yield from self.connect()      # sends a stop and waits for it
            else:
                seq = st.next_seq()
                try:
                    self._write(JobKind.STOP, seq, 0, 0, None)
                    deadline = time.monotonic() + self.link.options.timeout_s
                    if not (yield from self._until_confirmed(seq, deadline)):
                        st.last_error = "final stop not shown applied by the sensor stream"
                except LinkError as e:
                    st.last_error = f"final stop failed: {e}"
        except Exception as e:
            st.last_error = f"final stop failed: {e!r}"
        finally:
            self.link.release()

    # ------------------------------------------------------------ stream
    def _watch(self, now: float) -> None:
        """After a read: LinkTimeout when no sensor packet came for the loss
        time; the outstanding command sent again when no packet has shown it
        applied in time."""
        if now >= self._loss_deadline():
            raise LinkTimeout(f"{self.link.name}: no sensor packet for "
                              f"{self.link.options.timeout_s * 1000:.0f} ms")
        o = self.outstanding
        if o is not None and now >= o.t_write + self.link.options.confirm_timeout_s:
            self.st.count["resent"] += 1
            self._write(o.kind, o.seq, o.left, o.right, None, resend=True)

    def _loss_deadline(self) -> float:
        return max(self.latest_t or 0.0, self.t0) + self.link.options.timeout_s

    def _write(self, kind: JobKind, seq: int, left: int, right: int, t_enq, resend: bool = False) -> None:
        st = self.st
        req = C.WifiRequest(C.WIFI_REQ_SENSORS, C.Actuators(left=left, right=right))
        t0 = time.monotonic()
        self.link.tr.write(C.encode_wifi_request(req))
        st.count["exchanges"] += 1
        st.last_write_t = t0
        st.last_req = (left, right)
        st.record_write(t_enq, t0)
        if kind is JobKind.POLL:
            return
        o = self.outstanding
        if resend and o is not None:
            o.t_write = t0
            return
        if o is not None and o.seq != seq:
            st.count["superseded"] += 1
        self.outstanding = Outstanding(kind, seq, left, right, t0, t0)

    def _read(self, timeout_s: float):
        data = yield (READ, timeout_s)
        if not data:
            return
        t_read = time.monotonic()              # every packet of one read: one receive time
        before = self.decoder.skipped_bytes
        for rep in self.decoder.feed(data):
            if isinstance(rep, C.SensorPacket):
                self._on_packet(rep, t_read)
        self.st.count["skipped_bytes"] += self.decoder.skipped_bytes - before

    def _on_packet(self, pkt: C.SensorPacket, t: float) -> None:
        st = self.st
        with st.cv:
            self.latest, self.latest_t = pkt, t
            self.pkt_times.append(t)
            st.count["packets"] += 1
            st.battery_raw, st.battery_t = pkt.battery_raw, t
            st.last_io = t
            o = self.outstanding
            if o is None or t <= o.t_first:
                return
            # "state": only evidence that bursts and repeated buffers cannot
            # fake (hil.link_evidence); "packet": the first packet after the write
            if self.link.options.confirm is ConfirmMode.STATE and not o.evidence.add(t, pkt.steps):
                return
            self.outstanding = None
            st.rtt.add(t - o.t_first)
            st.count["acked"] += 1
            st.count["confirmed"] += 1
            st.speeds = (o.left, o.right)
            st.acked_seq = max(st.acked_seq, o.seq)
            if o.kind is JobKind.STOP:
                st.count["stops_acked"] += 1
            st.cv.notify_all()

    def _open(self):
        if not (yield from self.link.open()):
            return False
        self.decoder = C.WifiReplyDecoder()          # fresh port: fresh parser
        self.outstanding = None
        self.t0 = time.monotonic()
        with self.st.cv:
            self.latest = self.latest_t = None
            self.pkt_times.clear()
        return True

    def _until_confirmed(self, seq: int, deadline: float):
        while time.monotonic() < deadline:
            yield from self._read(max(0.0, min(deadline, self._loss_deadline()) - time.monotonic()))
            if self.st.acked_seq >= seq:
                return True
            self._watch(time.monotonic())
        return False

    # ------------------------------------------------------------ figures
    def health(self, now: float) -> dict:
        """Stream figures for health() (caller holds the state's cv)."""
        ts = list(self.pkt_times)
        rate = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) >= 2 and ts[-1] > ts[0] else None
        pkt = self.latest
        return dict(packet_rate_hz=rate,
                    state_age_s=None if self.latest_t is None else now - self.latest_t,
                    latest_steps=None if pkt is None else pkt.steps,
                    confirm_timeout_s=self.link.options.confirm_timeout_s)
