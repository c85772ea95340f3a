"""Pose-source construction from the lab configuration (``pose_source.kind``):

* ``udp-json``: :class:`hil.sources.udp_json.UdpJsonSource`;
* ``natnet``: Motive over NatNet (:class:`hil.sources.natnet_live.NatNetSource`);
* ``camera``: the overhead camera (``pose_source.device``: an index, URL or
  video file) through the ArUco tracker, with the intrinsics and floor
  homography files named in ``camera:`` (``hil calibrate camera|arena``),
  each robot's ``marker_id`` and ``marker_mount``, and the object's
  ``marker_id``.

:func:`open_pose_source` gives the raw source (tracking names, poses as the
tracker reports them); :func:`open_lab_frames` gives what a hardware trial
reads: roles (robot names, ``object``), robots' marker mounts applied (the
wheel-axis pose, see :mod:`hil.sources.latest`), stale frames emptied.
"""
from __future__ import annotations

from typing import Iterator

from hil.lab_config import LabConfig
from hil.model import Frame

from .base import BodyMap, PoseSource
from .latest import LatestFrame, MountCorrection
from .udp_json import UdpJsonSource, read_pose_key

__all__ = ["open_pose_source", "open_camera_source", "CameraPoseSource", "open_lab_frames", "lab_mounts"]


def open_pose_source(cfg: LabConfig) -> PoseSource:
    ps = cfg.pose_source
    if ps.kind == "udp-json":
        return UdpJsonSource(ps.host, ps.port, key=read_pose_key(cfg.checked_file("pose_source.key_file")) if ps.key_file
                             else None, allowed_hosts=cfg.allow.hosts if cfg.allow else ())
    if ps.kind == "natnet":
        from .natnet_live import NatNetSource
        return NatNetSource.from_config(ps)
    if ps.kind == "camera":
        return open_camera_source(cfg)
    raise ValueError("the lab configuration has no pose source (pose_source.kind is 'none')")


class CameraPoseSource(PoseSource):
    """Frames of the overhead camera tracked by ArUco, as a pose source."""

    def __init__(self, video):
        super().__init__()
        self.video = video

    def _frames(self) -> Iterator[Frame]:
        yield from self.video

    def _close(self) -> None:
        self.video.close()

    def stats(self) -> dict:
        """Frames grabbed, frames skipped for a newer one (a tracker slower than the
        camera, see :mod:`hil.sources.aruco_video`), tracking time per frame."""
        v = self.video
        lat = v.tracker.latency_summary() if v.tracker is not None else {"n": 0}
        return {"kind": "camera", "frames_grabbed": v.index, "frames_dropped": v.frames_dropped,
                "tracking_ms_median": round(1000 * lat["median_s"], 2) if lat.get("n") else None,
                "tracking_ms_p99": round(1000 * lat["p99_s"], 2) if lat.get("n") else None}


def open_camera_source(cfg: LabConfig) -> PoseSource:
    """The camera pose source a lab configuration describes (tracking names:
    marker ids as strings, as the body map expects)."""
    from .aruco_tracker import VideoFrameSource, tracker_from_lab_config

    ps, cam = cfg.pose_source, cfg.camera
    if not ps.device:
        raise ValueError("pose_source.device: the camera source needs a device index, URL or video file")
    if cam is None or not cam.intrinsics or not cam.floor:
        raise ValueError("camera.intrinsics and camera.floor: the camera source needs both calibration "
                         "files (hil calibrate camera / hil calibrate arena)")
    # dictionary, marker sizes, floor markers, mounts from the lab file
    tracker = tracker_from_lab_config(cfg)
    device = int(ps.device) if ps.device.isdigit() else ps.device
    return CameraPoseSource(VideoFrameSource(device, tracker).open())


def lab_mounts(cfg: LabConfig) -> dict:
    """Robot name -> calibrated MarkerMount for the sources whose poses are the
    marker's (udp-json, natnet); the camera source applies them itself."""
    return {} if cfg.pose_source.kind == "camera" else cfg.marker_mounts()


def open_lab_frames(cfg: LabConfig) -> LatestFrame:
    """The configured pose source as a hardware trial reads it (see module doc)."""
    return LatestFrame(open_pose_source(cfg), BodyMap(cfg.body_map()), cfg.pose_source.stale_after_s,
                       correction=MountCorrection(lab_mounts(cfg)))
