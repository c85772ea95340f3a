"""Fallback pose stream through the vision pipeline: the plant rendered by the
virtual camera, tracked by the ArUco tracker (``hil demo --tracking camera``).

The floor homography is fitted by the tracker from the arena's corner markers
in the first image, as it would be with a real camera.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import Frame
from .scenarios import Scenario
from .sources.aruco_tracker import ArucoTracker, MarkerRegistry
from .sources.camera_model import MarkerMount

ROBOT_FIRST_ID = 10
OBJECT_FIRST_ID = 60


@dataclass(frozen=True)
class CameraSettings:
    """Documented degradations of the simulated camera (see README)."""

    image_size: tuple[int, int] = (1920, 1080)
    distortion: tuple[float, float, float, float, float] = (-0.15, 0.03, 0.001, -0.001, 0.0)
    blur_sigma_px: float = 1.0
    noise_sigma: float = 3.0
    marker_side_m: float = 0.045
    marker_height_m: float = 0.05
    object_marker_side_m: float = 0.05
    supersample: int = 2   # anti-aliasing of the renderer (4 is the accuracy tests' setting)


def object_marker_mounts(scn: Scenario, height_m: float) -> list[tuple[int, MarkerMount]]:
    """Markers along the object's longer extent (two, or one for small objects)."""
    lo, hi = scn.obj.outline.min(axis=0), scn.obj.outline.max(axis=0)
    ext = hi - lo
    if ext.max() < 0.2:
        return [(OBJECT_FIRST_ID, MarkerMount(0.0, 0.0, 0.0, height_m))]
    axis = int(np.argmax(ext))
    off = ext[axis] / 4
    mounts = []
    for k, s in enumerate((-1, 1)):
        dx, dy = (s * off, 0.0) if axis == 0 else (0.0, s * off)
        mounts.append((OBJECT_FIRST_ID + k, MarkerMount(dx, dy, 0.0, height_m)))
    return mounts


def virtual_camera(arena_size, settings: CameraSettings = CameraSettings(), *, seed: int = 0,
                   supersample: int | None = None, corner_markers=None, robot_ids=None, robot_mounts=None,
                   object_outline=None, object_markers=()):
    """The simulated overhead camera (:class:`sim_fallback.virtual_camera.VirtualCamera`)
    with ``settings``' image, lens and degradations: the fallback's camera
    tracking and the calibration routines' virtual camera and rig (which reach
    the twin through here).  ``object_markers``: (marker id, MarkerMount) pairs."""
    from sim_fallback.virtual_camera import BodyMarker, ImageEffects, VirtualCamera
    kw = {}
    if corner_markers is not None:
        kw["corner_markers"] = corner_markers
    if robot_ids is not None:
        kw.update(robot_ids=robot_ids, robot_marker_side_m=settings.marker_side_m,
                  robot_height_m=settings.marker_height_m)
    if robot_mounts is not None:
        kw["robot_mounts"] = robot_mounts
    if object_outline is not None:
        kw["object_outline"] = object_outline
    if object_markers:
        kw["object_markers"] = [BodyMarker(i, m, settings.object_marker_side_m) for i, m in object_markers]
    return VirtualCamera(arena_size=tuple(arena_size), image_size=settings.image_size, dist=settings.distortion,
                         effects=ImageEffects(blur_sigma_px=settings.blur_sigma_px, noise_sigma=settings.noise_sigma),
                         supersample=settings.supersample if supersample is None else supersample, seed=seed, **kw)


class CameraPoseStream:
    """Callable frame source: render the plant, track the image, return a Frame."""

    def __init__(self, plant, scn: Scenario, settings: CameraSettings = CameraSettings(), seed: int = 0):
        self.plant = plant
        from .limits import robot_names
        self.names = robot_names(plant.n)
        ids = {nm: ROBOT_FIRST_ID + i for i, nm in enumerate(self.names)}
        mounts = object_marker_mounts(scn, settings.marker_height_m)
        self.camera = virtual_camera((scn.arena.width_m, scn.arena.height_m), settings, seed=seed, robot_ids=ids,
                                     object_outline=scn.obj.outline, object_markers=mounts)
        reg = MarkerRegistry()
        for nm, mid in ids.items():
            reg.add_robot(nm, mid, side_m=settings.marker_side_m, height_m=settings.marker_height_m)
        reg.add_object("object", mounts, side_m=settings.object_marker_side_m)
        for fm in self.camera.corner_markers:
            reg.add_floor_marker(fm)
        self.tracker = ArucoTracker(reg, intrinsics=self.camera.intrinsics,
                                    arena=self.camera.arena_size)
        self.tracker.calibrate_floor(self.camera.render(plant.frame(self.names)))
        self.latencies_s: list[float] = []

    def __call__(self) -> Frame:
        truth = self.plant.frame(self.names)
        image = self.camera.render(truth)
        frame = self.tracker.process(image, t=truth.t)
        self.latencies_s.append(self.tracker.last_latency_s)
        return frame
