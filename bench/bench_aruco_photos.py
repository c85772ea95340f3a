"""Benchmark: the ArUco tracker's rescue pass on real-looking 640x480 ChArUco photos.

Photos (seeded, tests/aruco_photos.py): OpenCV's tutorial ChArUco board (5 x 7
squares, DICT_6X6_250) held in front of a 640x480 camera at random distances
and tilts, with lens distortion, defocus blur, uneven light and a shadow band,
sensor noise, a finger over the board's edge now and then, JPEG compression --
our own renders in place of opencv_contrib's real tutorial photos (binary, not
fetched here).  Every board marker is a configured body.

Timed per photo, as CPU time of this thread (``time.thread_time``: on a shared
machine a wall clock also counts other processes' turns), one OpenCV thread:

* the first pass (``tracker.detector.detectMarkers``);
* the rescue pass: ``tracker.detect`` minus its first pass (candidate screen,
  half-size outlines, crop re-reads);
* plain ``cv2.aruco.ArucoDetector`` with default parameters, the reference,
  measured in the same run (its time is printed beside ours).

And counted: markers plain OpenCV finds that the tracker does not report
(``process_detailed``'s detections; a corrected read without a prior does not
count).  Goals (exit 1 when missed): rescue pass median <= 3 ms per frame, and
no such miss.  Medians over --repeats passes over the photos; the load average
is printed.

    python bench/bench_aruco_photos.py [--quick] [--photos N] [--repeats R]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from aruco_photos import TUTORIAL_BOARD, charuco_photo, photo_camera  # noqa: E402
from hil.sources.aruco_tracker import ArucoTracker, MarkerRegistry, normalise_ids  # noqa: E402
from hil.sources.camera_model import FloorHomography  # noqa: E402

GOAL_RESCUE_MS = 3.0


def tracker_for(seed: int, rvec, tvec) -> ArucoTracker:
    reg = MarkerRegistry()
    board = TUTORIAL_BOARD.cv_board()
    for i in np.asarray(board.getIds()).ravel():
        reg.add_robot(f"m{int(i)}", int(i), side_m=TUTORIAL_BOARD.marker_m, height_m=0.0)
    cam = photo_camera(seed, 0.0, 0.0)
    obj = np.concatenate([np.asarray(o, float).reshape(4, 3) for o in board.getObjPoints()])
    px, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), np.asarray(rvec, float), np.asarray(tvec, float),
                              cam.K, cam.dist)
    H = FloorHomography.from_correspondences(cam.intrinsics.undistort_points(px.reshape(-1, 2)),
                                             obj[:, :2] * [1.0, -1.0])
    return ArucoTracker(reg, cam.intrinsics, H, dictionary=TUTORIAL_BOARD.dictionary)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="30 photos, 2 repeats")
    ap.add_argument("--photos", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--goal-ms", type=float, default=GOAL_RESCUE_MS)
    args = ap.parse_args(argv)
    n = args.photos or (30 if args.quick else 200)
    repeats = args.repeats or (2 if args.quick else 3)
    cv2.setNumThreads(1)
    print(f"OpenCV {cv2.__version__}, threads {cv2.getNumThreads()}, cpus {os.cpu_count()}, "
          f"load average {os.getloadavg()[0]:.2f}; {n} photos x {repeats} repeats, 640x480, "
          f"{TUTORIAL_BOARD.describe()}")
    plain = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250),
                                    cv2.aruco.DetectorParameters())
    photos = [(s, *charuco_photo(s)) for s in range(n)]
    T = time.thread_time
    first, rescue, ref, reads = [], [], [], []
    n_plain = 0
    missed: dict[int, list[int]] = {}
    for seed, img, rvec, tvec in photos:
        tr = tracker_for(seed, rvec, tvec)
        want = set(normalise_ids(plain.detectMarkers(img)[1]).tolist())
        n_plain += len(want)
        got = {d.marker_id for d in tr.process_detailed(img, 0.0).detections}
        if want - got:
            missed[seed] = sorted(want - got)
        for _ in range(repeats):
            t0 = T()
            plain.detectMarkers(img)
            t1 = T()
            tr.detector.detectMarkers(img)
            t2 = T()
            tr.detect(img)
            t3 = T()
            ref.append(t1 - t0)
            first.append(t2 - t1)
            rescue.append(max(0.0, (t3 - t2) - (t2 - t1)))
            reads.append(getattr(tr, "last_rescue_reads", float("nan")))   # (older trackers: absent)
    ms = {k: np.array(v) * 1e3 for k, v in (("first", first), ("rescue", rescue), ("plain", ref))}
    for k, label in (("plain", "plain ArucoDetector, default parameters"), ("first", "tracker first pass"),
                     ("rescue", "tracker rescue pass")):
        a = ms[k]
        print(f"{label:40s} median {np.median(a):6.2f} ms  p90 {np.percentile(a, 90):6.2f} ms  "
              f"max {a.max():6.2f} ms")
    med = float(np.median(ms["rescue"]))
    print(f"rescue / plain detector time (same run): {med / float(np.median(ms['plain'])):.2f}; "
          f"crops re-read per photo: {np.mean(reads):.1f}")
    n_missed = sum(map(len, missed.values()))
    print(f"markers plain OpenCV finds: {n_plain}; not tracked by ours: {n_missed}"
          + (f" (photo: ids {missed})" if missed else ""))
    ok = med <= args.goal_ms and n_missed == 0
    print(f"RESULT: rescue median {med:.2f} ms (goal <= {args.goal_ms:.1f}), misses {n_missed} (goal 0) -> "
          f"{'MET' if ok else 'MISSED'}; load average {os.getloadavg()[0]:.2f} at the end")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
