"""The e-puck2 ESP32 WiFi socket task, one loop at a time, as the firmware runs it.

Written from GCtronic's ESP32 firmware ``socket_e-puck2.c`` (``socket_task``;
cited ``socket_e-puck2.c:LINE`` in the stored version, Stefano Morgani, REV 1.0
"22 March 2018" -- the search index's only version with the 0x02/0x03 packet
states).  Our own code; what a PC client can notice:

* one client at a time: ``listen(server_sock, 1)`` (:110) and ``accept`` only
  when the previous client is gone (state 2, :119-135): a second client waits
  in the backlog, its bytes buffered, until the first one's send fails;
* the task loops with ``vTaskDelay(10)`` between states (:279): state 3 reads
  a command (:145-197), the next loop sends a packet (states 4-6), the next
  reads again -- a packet every second loop;
* nothing is sent before the first *valid* command of a connection: 21 bytes
  read in one ``recv`` whose first byte is 0x80 (:121, 171-172, 182);
* a command that arrives short (``recv`` got fewer than 21 bytes), or whole with
  another first byte, is completed with a blocking ``recv(MSG_WAITALL)`` and
  copied as the command (:174-178) **without** the 0x80 check -- but it does not
  make the connection valid: before the first valid command it is dropped;
* with 105 or more bytes waiting (5 commands) the older whole ones are thrown
  away (:149-162);
* the request byte of the latest command picks what each loop sends: 0x00 an
  empty packet (tag 0x03, :266-276), bit0 the 38,400-byte image (tag 0x01,
  :200-238, then the sensors one loop later if bit1), bit1 the 104-byte
  sensor packet (tag 0x02, :240-264); tag and body are two ``send()`` calls;
  any other request byte: nothing is sent, the actuators are still applied;
* the actuators of the latest command are applied on every reading loop
  (``uart_set_actuators_state``, :188);
* the firmware sets no ``TCP_NODELAY``, so small sends coalesce on the way;
* a peer that closes: ``recv`` returns 0, ``MSG_WAITALL`` returns 0 at once and
  the stale buffer is re-applied; the next ``send`` fails and the task goes
  back to ``accept`` (:206-209).  Before the first valid command nothing is
  ever sent, so a peer that closes then leaves the task reading a dead socket
  (:182): the robot serves nobody until its WiFi reconnects
  (``wedge_on_silent_close``; ``drop_link()``/``restore_link()`` model that).
"""
from __future__ import annotations

from hil import epuck_codec as C

REQUEST_SIZE = C.WIFI_REQUEST_SIZE             # ACTUATORS_BUFF_LEN = 21
FLUSH_AT = REQUEST_SIZE * 5                    # socket_e-puck2.c:149


class WifiSocketTask:
    """The state of ``socket_task`` for one accepted connection.

    The endpoint calls :meth:`feed` with bytes the socket received,
    :meth:`peer_closed` at EOF, and :meth:`loop` once per task loop; ``loop``
    returns the ``send()`` calls of that loop (each a ``bytes``), or ``None``
    when the task gives the connection up (a send would fail)."""

    def __init__(self, robot, wedge_on_silent_close: bool = True) -> None:
        self.robot = robot
        self.rx = bytearray()             # the socket's receive buffer
        self.state = 3                    # 3 read, 4 image, 5 sensors, 6 empty
        self.valid = False                # valid_cmd_received (:121)
        self.last = bytes(REQUEST_SIZE)   # actuators_buff_last, zeroed at accept (:131)
        self.cur = bytes(REQUEST_SIZE)    # actuators_buff
        self.waiting = 0                  # bytes MSG_WAITALL still needs (the task blocks)
        self.partial = b""
        self.eof = False
        self.wedged = False
        self.wedge_on_silent_close = wedge_on_silent_close
        self.frames = 0                   # commands taken
        self.dropped = 0                  # commands thrown away (flush, or short before valid)

    # ----------------------------------------------------------- socket side
    def feed(self, data: bytes) -> bool:
        """Bytes arrived; True when a blocked ``recv(MSG_WAITALL)`` completed
        (the task runs on at once)."""
        self.rx += data
        if self.waiting and len(self.rx) >= self.waiting:
            self._complete()
            return True
        return False

    def peer_closed(self) -> None:
        self.eof = True
        if self.waiting:                  # MSG_WAITALL returns what there is: 0 more bytes
            self._complete()

    @property
    def blocked(self) -> bool:
        return self.waiting > 0

    # ------------------------------------------------------------ the task
    def loop(self) -> list[bytes] | None:
        if self.blocked or self.wedged:
            return []
        if self.state == 3:
            self._read()
            return []
        return self._send_state()

    def _read(self) -> None:
        n = len(self.rx)
        if n >= FLUSH_AT:                 # :149-162: keep the newest command
            whole = n // REQUEST_SIZE
            drop = (whole - 1 if whole * REQUEST_SIZE == n else whole) * REQUEST_SIZE
            del self.rx[:drop]
            self.dropped += drop // REQUEST_SIZE
        if not self.rx:
            if self.eof:                  # recv() == 0: the else branch, WAITALL gives 0
                self._take(self.cur, valid=False)
            elif self.valid:              # EAGAIN: re-apply the last command (:182-196)
                self._apply()
            return
        got = bytes(self.rx[:REQUEST_SIZE])
        del self.rx[:len(got)]
        if len(got) == REQUEST_SIZE and got[0] == C.WIFI_REQUEST_START:   # :171
            self.valid = True
            self._take(got, valid=True)
            return
        self.partial = got                # :174-177: wait for the rest, no tag check
        self.waiting = REQUEST_SIZE - len(got)
        if len(self.rx) >= self.waiting or self.eof:
            self._complete()

    def _complete(self) -> None:
        need, self.waiting = self.waiting, 0
        rest = bytes(self.rx[:need])
        del self.rx[:len(rest)]
        frame = (self.partial + rest + self.cur[len(self.partial) + len(rest):])[:REQUEST_SIZE]
        self.partial = b""
        self._take(frame, valid=False)

    def _take(self, frame: bytes, valid: bool) -> None:
        self.cur = frame
        self.last = frame
        self.frames += 1
        if not self.valid:
            self.dropped += 1
            if self.eof and self.wedge_on_silent_close:
                self.wedged = True        # nothing will ever be sent on this connection
            return
        self._apply(log=True)

    def _apply(self, log: bool = False) -> None:
        req = C.WifiRequest(self.last[1], C.Actuators.decode(self.last[2:]))
        self.robot._wifi_apply(req, log)
        bits = self.last[1]
        if self.eof:
            self.state = 7                # the next send fails
        elif bits == 0:
            self.state = 6
        elif bits & C.WIFI_REQ_IMAGE:
            self.state = 4
        elif bits & C.WIFI_REQ_SENSORS:
            self.state = 5

    def _send_state(self) -> list[bytes] | None:
        st, self.state = self.state, 3
        if st == 7:
            return None
        tag = {4: C.WIFI_TAG_IMAGE, 5: C.WIFI_TAG_SENSORS, 6: C.WIFI_TAG_EMPTY}[st]
        out = [p for p in self.robot.wifi_packets() if p[:1] == bytes([tag])]
        if st == 4 and self.cur[1] & C.WIFI_REQ_SENSORS:    # :229-231 (actuators_buff, not _last)
            self.state = 5
        sends = []
        for p in out:
            sends += [p[:1], p[1:]] if len(p) > 1 else [p]
        return sends
