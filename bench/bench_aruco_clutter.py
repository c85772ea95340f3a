"""False detections of the ArUco tracker on cluttered images, and tracking with
a non-default dictionary (seeded).

1. --frames (1000) cluttered 1920x1080 images with no configured marker
   (floor textures, text, tables, checkerboards, barcodes, QR-like blocks,
   markers of other dictionaries, blobs, blur, lighting, noise:
   :func:`sim_fallback.clutter.clutter_image`) through a tracker configured
   like a lab (5 robots ids 10-14, object id 60) for each --dictionary;
   counts detections (markers in a tracked pose), configured-id candidates
   the rigid-fit check refused, valid bodies, ids the rescue pass added that
   are not configured, and the rejections by reason.
2. With DICT_6X6_250 configured (tracker built from a lab configuration):
   the virtual camera's 6X6 markers at random poses are tracked; the same
   ids printed from DICT_4X4_100 are not.

Goal (exit status 1 when missed): zero detections and zero unconfigured
rescued ids on clutter; >= 97 % of 6X6 robots tracked, 0 % of 4X4.

    PYTHONPATH=. python bench/bench_aruco_clutter.py --frames 1000
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import cv2
import numpy as np

from hil.lab_config import parse_lab_config
from hil.model import BodyPose
from hil.sources.aruco_tracker import ArucoTracker, MarkerRegistry, tracker_from_lab_config
from hil.sources.camera_model import MarkerMount
from sim_fallback.clutter import clutter_image
from sim_fallback.virtual_camera import ImageEffects, VirtualCamera

CONFIGURED = {10, 11, 12, 13, 14, 60}


def clutter_run(dictionary: str, frames: int, seed: int) -> dict:
    cam = VirtualCamera(image_size=(1920, 1080))
    reg = MarkerRegistry()
    for i in range(5):
        reg.add_robot(f"r{i}", 10 + i)
    reg.add_object("object", [(60, MarkerMount(height_m=0.05))])
    tr = ArucoTracker(reg, None, cam.floor_homography(), cam.arena_size, dictionary=dictionary)
    rng = np.random.default_rng(seed)
    det = cand = valid = invented = rescued = 0
    rejected: dict[str, int] = {}
    lat = []
    for k in range(frames):
        img = clutter_image(rng, (1920, 1080), dictionary)
        res = tr.process_detailed(img, 0.1 * k)
        lat.append(res.latency_s)
        det += sum(d.body in res.fit_rms_m for d in res.detections)   # markers in a tracked pose
        cand += len(res.detections)                                # before the rigid-fit check
        valid += sum(b.valid for b in res.frame.bodies.values())
        rescued += tr.last_rescued
        for why, ids in res.rejected.items():
            rejected[why] = rejected.get(why, 0) + len(ids)
        # ids the rescue pass added beyond the first pass must be configured
        with_rescue = set(tr.detect(img)[1].tolist())
        tr.rescue_rejected = False
        first = set(tr.detect(img)[1].tolist())
        tr.rescue_rejected = True
        invented += len(with_rescue - first - CONFIGURED)
    return {"dictionary": dictionary, "frames": frames, "detections": det,
            "candidates_refused_by_fit": cand - det, "valid_bodies": valid,
            "detect_errors": tr.detect_errors,
            "rescued_configured_ids": rescued, "rescued_unconfigured_ids": invented,
            "rejected": rejected, "latency_ms_median": round(1e3 * float(np.median(lat)), 1),
            "latency_ms_p99": round(1e3 * float(np.percentile(lat, 99)), 1)}


def dictionary_run(frames: int, seed: int) -> dict:
    ids = {f"e{i + 1}": 10 + i for i in range(5)}
    cfg = parse_lab_config({
        "robots": [{"name": n, "marker_id": m, "port": f"/dev/ttyUSB{m}"} for n, m in ids.items()],
        "objects": [{"name": "object", "marker_id": 60}],
        "markers": {"dictionary": "DICT_6X6_250", "robot_side_m": 0.06}})
    rng = np.random.default_rng(seed)
    out = {}
    for printed in ("DICT_6X6_250", "DICT_4X4_100"):
        cam = VirtualCamera(robot_ids=ids, robot_marker_side_m=0.06, dist=(-0.15, 0.03, 0.001, -0.001, 0),
                            dictionary=getattr(cv2.aruco, printed),
                            effects=ImageEffects(blur_sigma_px=1.0, noise_sigma=3.0), supersample=2, seed=seed)
        tr = tracker_from_lab_config(cfg, cam.intrinsics, cam.floor_homography())
        seen = total = 0
        for k in range(frames):
            pts = []
            while len(pts) < len(ids):
                p = rng.uniform(-0.9, 0.9, 2)
                if all(np.hypot(*(p - q)) > 0.12 for q in pts):
                    pts.append(p)
            truth = {n: BodyPose(float(p[0]), float(p[1]), float(rng.uniform(-np.pi, np.pi)))
                     for n, p in zip(ids, pts)}
            f = tr.process(cam.render(truth), 0.1 * k)
            for n, m in ids.items():
                total += 1
                b = f.bodies[str(m)]
                seen += bool(b.valid and np.hypot(b.x - truth[n].x, b.y - truth[n].y) < 0.01)
        out[f"printed_{printed}_tracked"] = round(seen / total, 4)
    out["tracker_dictionary_marker_bits"] = int(tr.dictionary.markerSize)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--dictionary", action="append", default=None)
    ap.add_argument("--tracking-frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=20261215)
    a = ap.parse_args(argv)
    t0 = time.time()
    runs = [clutter_run(d, a.frames, a.seed) for d in (a.dictionary or ["DICT_4X4_100", "DICT_6X6_250"])]
    dic = dictionary_run(a.tracking_frames, a.seed)
    print(json.dumps({"clutter": runs, "dictionary_6x6": dic, "seconds": round(time.time() - t0, 1)}, indent=1))
    ok = all(r["detections"] == 0 and r["valid_bodies"] == 0 and r["rescued_unconfigured_ids"] == 0
             for r in runs)
    ok = ok and dic["printed_DICT_6X6_250_tracked"] >= 0.97 and dic["printed_DICT_4X4_100_tracked"] == 0
    print("OK" if ok else "GOAL MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
