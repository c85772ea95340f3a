"""A trial never starts from a pose older than the lab twin's reset (issue 13,
the camera trial that "delivered" in 0.0 s after a delivered one).

* the twin's MJPEG stream serves a client only frames whose render began after
  the client connected, and the reset drops frames begun before it (also the
  one being rendered);
* the server's trial start waits for a frame that shows the reset (the object
  where the twin's answer says it put it), else fails with one clear line.

The whole chain (real twin, real server, two camera trials in a row):
tests/test_lab_end_to_end.py::test_camera_trial_after_a_delivered_one_starts_from_the_reset."""
from __future__ import annotations

import socket
import threading
import time

import cv2
import numpy as np
import pytest

from hil.model import BodyPose, Frame
from hil.sources.base import BodyMap, PoseSource
from hil.sources.latest import LatestFrame
from hil.trial_manager import wait_reset_seen
from sim_fallback.camera_stream import MjpegStream


class SlowWorld:
    """A world whose renders take ``render_s`` after reading its state (as the
    virtual camera under load): ``started`` is set when a render has read it."""

    def __init__(self, render_s=0.4):
        self.level, self.render_s = 40, render_s
        self.started = threading.Event()

    def render(self):
        v = self.level
        self.started.set()
        time.sleep(self.render_s)
        return np.full((60, 80), v, np.uint8)


def read_jpegs(port, n, timeout_s=10.0):
    """The first ``n`` JPEGs of the stream (a plain multipart reader), as mean levels."""
    s = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
    try:
        s.sendall(b"GET /stream.mjpg HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
        buf, out = b"", []
        while len(out) < n:
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
            while True:
                i = buf.find(b"Content-Length: ")
                if i < 0:
                    break
                j = buf.find(b"\r\n\r\n", i)
                if j < 0:
                    break
                size = int(buf[i + 16:buf.index(b"\r\n", i)])
                if len(buf) < j + 4 + size:
                    break
                img = cv2.imdecode(np.frombuffer(buf[j + 4:j + 4 + size], np.uint8), cv2.IMREAD_GRAYSCALE)
                out.append(float(img.mean()))
                buf = buf[j + 4 + size:]
        return out
    finally:
        s.close()


def _watch(port, stop):
    """A client that stays connected (the previous trial's camera, still counted)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.sendall(b"GET /stream.mjpg HTTP/1.0\r\n\r\n")
    while not stop.is_set():
        try:
            if not s.recv(65536):
                break
        except OSError:
            break
    s.close()


def test_a_new_client_never_gets_a_frame_whose_render_began_before_it_came():
    """Old code: a render that read the world before it changed (a reset) and
    finished after the next trial connected was that trial's first frame."""
    w = SlowWorld()
    stop = threading.Event()
    with MjpegStream(w.render, fps=20) as st:
        t = threading.Thread(target=_watch, args=(st.port, stop), daemon=True)
        t.start()
        try:
            for _ in range(3):
                w.started.clear()
                assert w.started.wait(5)
                # a render of the old world is under way; the world changes, a client comes
                w.level = 200 if w.level == 40 else 40
                first = read_jpegs(st.port, 1)
                assert first and abs(first[0] - w.level) < 3, (first, w.level)
        finally:
            stop.set()
            t.join(5)


def test_reset_drops_the_frame_being_rendered_for_a_client_already_watching():
    w = SlowWorld()
    with MjpegStream(w.render, fps=20) as st:
        got = []
        w.started.clear()
        reader = threading.Thread(target=lambda: got.extend(read_jpegs(st.port, 3)), daemon=True)
        reader.start()
        assert w.started.wait(5)
        time.sleep(0.05)
        w.started.clear()
        assert w.started.wait(5)         # a render of level 40 under way, begun after the client came
        w.level = 200
        st.discard_before()              # the twin's reset
        reader.join(10)
        assert st.frames_discarded >= 1
        assert got and got[-1] > 190
        assert all(v < 45 or v > 190 for v in got)
        # everything after the reset shows the new world
        k = next(i for i, v in enumerate(got) if v > 190)
        assert all(v > 190 for v in got[k:])


class _Timed(PoseSource):
    """Frames (delay_s, object x) as they would arrive after a reset."""

    def __init__(self, items):
        self.items = items

    def _frames(self):
        for k, (delay, x) in enumerate(self.items):
            time.sleep(delay)
            yield Frame(float(k), {"obj": BodyPose(x, 0.0, 0.0), "r": BodyPose(-0.8, 0.0, 0.0)}, k)


def _latest(items):
    return LatestFrame(_Timed(items), BodyMap({"obj": "object", "r": "e1"}), stale_after_s=5.0)


def test_trial_start_waits_for_a_frame_that_shows_the_reset():
    # two frames from before the reset (the object at the goal, 0.9 m on), then fresh ones
    latest = _latest([(0.0, 0.45), (0.1, 0.45), (0.3, -0.45), (0.1, -0.45)])
    try:
        assert latest.wait_first(2.0)
        f = wait_reset_seen(latest, {"reset": True, "object": [-0.45, 0.0, 0.0]}, "camera", timeout_s=3.0)
        assert abs(f.bodies["object"].x + 0.45) < 1e-9 and f.index >= 2
        assert latest().bodies["object"].x == pytest.approx(-0.45)
    finally:
        latest.close()


def test_trial_start_refuses_a_source_that_never_shows_the_reset():
    latest = _latest([(0.0, 0.45)] + [(0.05, 0.45)] * 40)
    try:
        assert latest.wait_first(2.0)
        with pytest.raises(RuntimeError) as e:
            wait_reset_seen(latest, {"reset": True, "object": [-0.45, 0.0, 0.0]}, "camera", timeout_s=0.5)
        msg = str(e.value)
        assert "\n" not in msg and "camera source still shows 0.90 m" in msg and "before the reset" in msg
    finally:
        latest.close()


def test_a_twin_answer_without_the_object_pose_is_not_checked():
    latest = _latest([(0.0, 0.45)])
    try:
        assert latest.wait_first(2.0)
        assert wait_reset_seen(latest, {"reset": True}, "udp-json", timeout_s=0.2).index == 0
        assert wait_reset_seen(latest, {}, "udp-json", timeout_s=0.2).index == 0
    finally:
        latest.close()


def test_twin_reset_answer_gives_the_object_pose():
    from sim_fallback.lab_sim import LabSim, default_world
    w = default_world(2, 0)
    w["poses_to"] = ["127.0.0.1", 9]       # discard port: nothing listens
    with LabSim(w) as sim:
        sim.plant.object_body.position = (0.3, 0.2)
        r = sim.reset()
        assert r["object"] == pytest.approx([-0.45, 0.0, 0.0])
