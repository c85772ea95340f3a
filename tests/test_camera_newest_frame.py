"""A live camera is read newest-frame-first (hil.sources.aruco_video.VideoFrameSource).

The known intermittent camera end-to-end test
(test_lab_end_to_end::test_camera_trial_after_a_delivered_one_starts_from_the_reset)
timed out because the camera pose source read the twin's MJPEG stream one frame
after the other: once tracking took longer than a frame period (a loaded
machine), frames queued up in the socket and FFmpeg buffers, so the trial got
poses seconds old, stamped with the time they were read (measured: 4.2 s median
with a 0.2 s tracker, against 0.36 s when the newest frame is read), and the
robots, steered on them, spun and left the object.  Here a reader slower than
the camera must still get the frame the camera sent last, on a real stream.
"""
from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from hil.sources.aruco_video import VideoFrameSource
from sim_fallback.camera_stream import MjpegStream

W, H, BITS, BLOCK = 320, 240, 16, 20


class CountingCamera:
    """Renders frame k with k written in black / white blocks (JPEG-proof)."""

    def __init__(self):
        self.k = 0
        self.rendered_at: dict[int, float] = {}
        self.lock = threading.Lock()

    def render(self) -> np.ndarray:
        with self.lock:
            k = self.k = self.k + 1
            self.rendered_at[k] = time.monotonic()
        img = np.full((H, W), 128, np.uint8)
        for b in range(BITS):
            r, c = divmod(b, W // BLOCK)
            img[r * BLOCK:(r + 1) * BLOCK, c * BLOCK:(c + 1) * BLOCK] = 255 if (k >> b) & 1 else 0
        return img

    @staticmethod
    def number(image) -> int:
        g = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        m = BLOCK // 4
        out = 0
        for b in range(BITS):
            r, c = divmod(b, W // BLOCK)
            if g[r * BLOCK + m:(r + 1) * BLOCK - m, c * BLOCK + m:(c + 1) * BLOCK - m].mean() > 128:
                out |= 1 << b
        return out


@pytest.fixture
def stream():
    cam = CountingCamera()
    st = MjpegStream(cam.render, fps=20.0).start()
    try:
        yield cam, st
    finally:
        st.close()


def test_a_slow_reader_of_a_live_stream_gets_the_newest_frame(stream):
    cam, st = stream
    src = VideoFrameSource(st.url, tracker=None).open()
    try:
        first = src.read()
        assert first is not None
        behind, stamp_after_render = [], []
        for _ in range(8):
            time.sleep(0.25)              # tracking slower than the camera's 50 ms frames
            item = src.read()
            assert item is not None
            t, _, image = item
            k = CountingCamera.number(image)
            behind.append(cam.k - k)
            stamp_after_render.append(round(t - cam.rendered_at[k], 3))
        # read in order, the 8th frame read would be ~35 frames behind the camera
        # (and further with every read); the newest frame is at most a couple behind
        assert max(behind[2:]) <= 5, behind
        # and its time is when it came (the grab), not when a queue let it be read
        assert max(stamp_after_render[2:]) < 0.3, stamp_after_render
        assert src.frames_dropped > 0
    finally:
        src.close()


def test_the_camera_pose_source_counts_the_frames_it_skipped(stream):
    """GET /trials/{id} shows them (``pose_source``): a lab sees its tracker lag."""
    from hil.sources.factory import CameraPoseSource

    class SlowTracker:
        def __init__(self):
            self.n = 0

        def process(self, image, t, idx):
            time.sleep(0.15)
            self.n += 1
            return idx

        def latency_summary(self):
            return {"n": self.n, "median_s": 0.15, "p99_s": 0.15, "max_s": 0.15}

    _, st = stream
    src = CameraPoseSource(VideoFrameSource(st.url, SlowTracker()).open())
    try:
        it = iter(src)
        got = [next(it) for _ in range(6)]
        s = src.stats()
    finally:
        src.close()
    assert got == sorted(got) and len(set(got)) == 6
    assert s["kind"] == "camera" and s["frames_dropped"] > 0 and s["frames_grabbed"] > got[-1]
    assert s["tracking_ms_median"] == 150.0


def test_a_video_file_is_read_frame_by_frame_none_skipped(tmp_path):
    path = tmp_path / "count.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (W, H), False)
    if not writer.isOpened():
        pytest.skip("no video writer backend")
    cam = CountingCamera()
    for _ in range(6):
        writer.write(cam.render())
    writer.release()
    src = VideoFrameSource(str(path), tracker=None)
    assert not src.newest_only
    with src:
        got = []
        while (item := src.read()) is not None:
            got.append(CountingCamera.number(item[2]))
            time.sleep(0.05)
    assert got == [1, 2, 3, 4, 5, 6] and src.frames_dropped == 0


def test_closing_ends_a_reader_waiting_for_a_frame(stream):
    _, st = stream
    src = VideoFrameSource(st.url, tracker=None).open()
    assert src.read() is not None
    out = []
    th = threading.Thread(target=lambda: out.append([src.read() for _ in range(1000)]), daemon=True)
    th.start()
    time.sleep(0.2)
    src.close()
    th.join(3.0)
    assert not th.is_alive()
