"""Benchmark: ArUco detection + floor poses per 1920x1080 frame, one core.

Scene (virtual camera, seeded): 2 x 2 m arena seen from 2.95 m, 20 robots
with 45 mm DICT_4X4_100 markers + 4 corner markers = 24 markers, distortion
k1 = -0.15 (k2 0.03, p1 0.001, p2 -0.001), blur sigma 1 px, noise sigma 3.

Timed: ``ArucoTracker.process(image, t)`` -- grey image in, Frame of floor
poses out (detection, undistortion, homography, height correction, rigid
fits) -- with ``cv2.setNumThreads(1)``.  Goal: median <= 15 ms per frame.
Reports median and p99 over repeated runs, the detection rate and the pose
errors, for the tuned configuration and (for comparison) OpenCV's default
detector parameters on the full frame.  Exit status 1 when the tuned
configuration misses the goal.

    python bench/bench_aruco.py [--quick] [--frames N] [--repeats R] [--goal-ms 15]
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import cv2
import numpy as np

from hil.model import BodyPose, wrap_angle
from hil.sources.aruco_tracker import ArucoTracker, MarkerRegistry, fast_detector_parameters
from sim_fallback.virtual_camera import ImageEffects, VirtualCamera

N_ROBOTS = 20
SIDE = 0.045
HEIGHT = 0.05


def make_scene(n_frames: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    ids = {f"r{i:02d}": 10 + i for i in range(N_ROBOTS)}
    cam = VirtualCamera(dist=(-0.15, 0.03, 0.001, -0.001, 0.0), tilt_deg=(2.0, -1.5),
                        robot_ids=ids, robot_marker_side_m=SIDE, robot_height_m=HEIGHT,
                        effects=ImageEffects(blur_sigma_px=1.0, noise_sigma=3.0,
                                             gradient=(0.15, -0.1), vignetting=0.2),
                        seed=seed)
    frames = []
    for _ in range(n_frames):
        pts = []
        while len(pts) < N_ROBOTS:
            p = rng.uniform(-0.93, 0.93, 2)
            if all(np.hypot(*(p - q)) > 0.075 for q in pts):
                pts.append(p)
        truth = {n: BodyPose(float(p[0]), float(p[1]), float(rng.uniform(-np.pi, np.pi)))
                 for n, p in zip(ids, pts)}
        frames.append((truth, cam.render(truth)))
    reg = MarkerRegistry()
    for n, i in ids.items():
        reg.add_robot(n, i, SIDE, HEIGHT)
    for fm in cam.corner_markers:
        reg.add_floor_marker(fm)
    return cam, reg, frames


def run(name, tracker, frames, repeats):
    tracker.process(frames[0][1], 0.0)  # warm-up
    times = []
    pos, head = [], []
    seen = total = 0
    for r in range(repeats):
        for k, (truth, img) in enumerate(frames):
            t0 = time.perf_counter()
            frame = tracker.process(img, 0.1 * k)
            times.append(time.perf_counter() - t0)
            if r == 0:
                for n, t in truth.items():
                    total += 1
                    b = frame.bodies[n]
                    if b.valid:
                        seen += 1
                        pos.append(math.hypot(b.x - t.x, b.y - t.y))
                        head.append(abs(float(wrap_angle(b.yaw - t.yaw))))
    ms = np.array(times) * 1e3
    pos_mm, head_deg = np.array(pos) * 1e3, np.degrees(head)
    res = {"name": name, "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
           "min_ms": float(ms.min()), "detected": seen / max(total, 1),
           "pos_median_mm": float(np.median(pos_mm)) if len(pos) else math.nan,
           "pos_p99_mm": float(np.percentile(pos_mm, 99)) if len(pos) else math.nan,
           "head_median_deg": float(np.median(head_deg)) if len(head) else math.nan}
    print(f"{name:44s} median {res['median_ms']:6.2f} ms  p99 {res['p99_ms']:6.2f} ms  "
          f"min {res['min_ms']:6.2f} ms | detected {100 * res['detected']:5.1f} %  "
          f"pos median {res['pos_median_mm']:.2f} mm p99 {res['pos_p99_mm']:.2f} mm  "
          f"heading median {res['head_median_deg']:.2f} deg", flush=True)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few frames and repeats")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--goal-ms", type=float, default=15.0)
    ap.add_argument("--no-baseline", action="store_true",
                    help="skip the OpenCV-default-parameters comparison")
    args = ap.parse_args(argv)
    n_frames = args.frames or (3 if args.quick else 10)
    repeats = args.repeats or (5 if args.quick else 20)

    cv2.setNumThreads(1)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"OpenCV {cv2.__version__}, threads {cv2.getNumThreads()}, cpus {os.cpu_count()}, "
          f"load average {load:.2f}; {n_frames} frames x {repeats} repeats, "
          f"{N_ROBOTS} robots + 4 corner markers = {N_ROBOTS + 4} markers, 1920x1080")
    cam, reg, frames = make_scene(n_frames)
    tuned = ArucoTracker(reg, cam.intrinsics, arena=cam.arena_size)
    tuned.calibrate_floor(frames[0][1])
    H = tuned.homography
    p = tuned.params
    print(f"tuned: adaptive windows {p.adaptiveThreshWinSizeMin}..{p.adaptiveThreshWinSizeMax} "
          f"step {p.adaptiveThreshWinSizeStep}, perspectiveRemovePixelPerCell "
          f"{p.perspectiveRemovePixelPerCell}, corner refinement CONTOUR, "
          f"detection ROI {tuned.detection_roi((1080, 1920))}")
    results = [run("tuned (default ArucoTracker)", tuned, frames, repeats)]
    if not args.no_baseline:
        p0 = cv2.aruco.DetectorParameters()
        p0.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        base = ArucoTracker(reg, cam.intrinsics, H, cam.arena_size, detector_params=p0, roi=None,
                            rescue_rejected=False)
        results.append(run("OpenCV default params+SUBPIX, full, no rescue", base, frames,
                           max(2, repeats // 4)))
        noroi = ArucoTracker(reg, cam.intrinsics, H, cam.arena_size,
                             detector_params=fast_detector_parameters(), roi=None)
        results.append(run("tuned params, full frame (no ROI)", noroi, frames,
                           max(2, repeats // 4)))
    med = results[0]["median_ms"]
    ok = med <= args.goal_ms
    print(f"RESULT: median {med:.2f} ms, p99 {results[0]['p99_ms']:.2f} ms per frame "
          f"-> goal {args.goal_ms:.1f} ms {'MET' if ok else 'MISSED'}")
    if not ok and load > 1.0:
        print(f"note: load average {load:.2f} on this machine; timings are inflated by "
              "other processes", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
