"""The ArUco tracker's rescue pass: markers the fast first pass did not read.

:class:`RescuePass` (mixed into :class:`hil.sources.aruco_tracker.ArucoTracker`)
collects candidate quads -- the first pass's rejected candidates and the convex
quads an adaptive threshold of the half-size image outlines -- drops those that
lie over a marker already found, repeat a quad already read, or hold cells of one
shade only (:func:`_has_cells_of_two_shades`: a chessboard square, a dark box),
and re-reads each remaining one in a small crop.  A read is *trusted* (a
first-pass marker) when it needs no more bit correction than the first pass
allows, with the rescue's parameters or OpenCV's default detector (so a marker
plain ``cv2.aruco.ArucoDetector`` reads at the candidate is never lost for want
of trust); a read that needs the rescue's permissive correction is kept only
for a body tracked nearby shortly before (``ArucoTracker.process_detailed``),
unless OpenCV's default detector reads it in a crop framed on the marker.  When
the crop re-reads leave a wanted marker unfound, OpenCV's detector with its
smallest default threshold window (3 px) reads the whole image, and its rejected
quads are re-read too.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["RescuePass", "normalise_ids", "fast_detector_parameters", "rescue_detector_parameters"]


def normalise_ids(ids) -> np.ndarray:
    """``ids`` from detectMarkers -> int array (N,).  Accepts None, (N,), (N, 1)."""
    if ids is None:
        return np.zeros(0, dtype=np.int64)
    return np.asarray(ids).reshape(-1).astype(np.int64)


def fast_detector_parameters(window_px: int = 5) -> "cv2.aruco.DetectorParameters":
    """Detector parameters tuned for a 1920x1080 overhead view of a 2 x 2 m
    arena with ~20-25 px markers (figures in bench/bench_aruco.py):

    * one adaptive-threshold pass with a small window (5 px) instead of three
      (3, 13, 23): ~1/3 of the thresholding + contour time; small windows
      also found more of the small blurred markers than 11-15 px ones;
    * perspectiveRemovePixelPerCell 8 (default 4): reads the bits of small,
      blurred, 45-degree-rotated markers reliably (4 missed ~10 % of them);
    * CORNER_REFINE_CONTOUR: line fits to the marker contour; with small
      markers it gives ~2-3x lower heading / position error than
      CORNER_REFINE_SUBPIX, whose window (relative to the ~4 px cell) is tiny.

    The few markers this single pass misses are mostly among the detector's
    rejected candidates; :class:`ArucoTracker` re-reads those in small crops
    with :func:`rescue_detector_parameters`.
    """
    p = cv2.aruco.DetectorParameters()
    p.adaptiveThreshWinSizeMin = int(window_px)
    p.adaptiveThreshWinSizeMax = int(window_px)
    p.adaptiveThreshWinSizeStep = 10
    p.perspectiveRemovePixelPerCell = 8
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    return p


def rescue_detector_parameters() -> "cv2.aruco.DetectorParameters":
    """Second look at rejected candidates, in small crops: threshold windows
    7, 15, 23 and errorCorrectionRate 1.0 (DICT_4X4_100 can correct 1 bit:
    its markers are >= 3 bits apart, so a 1-bit correction cannot turn one
    id into another; the default rate 0.6 corrects none).  Figures (the
    rescue pass as a whole): bench/bench_aruco_photos.py on 640x480 photos,
    bench/bench_aruco.py on the 1920x1080 lab scene."""
    p = fast_detector_parameters(7)
    p.adaptiveThreshWinSizeMax = 23
    p.adaptiveThreshWinSizeStep = 8
    p.errorCorrectionRate = 1.0
    p.minMarkerPerimeterRate = 0.1  # relative to the crop (~2x the marker)
    return p


def _has_cells_of_two_shades(gray, quad: np.ndarray, marker_size: int, px_per_cell: int = 3) -> bool:
    """Could ``quad`` hold a marker?  False when the cells inside its border are
    all of one shade: every marker of every predefined dictionary has at least
    two white and two black cells, a chessboard square or a dark box has none.
    The quad is resampled to cells (a few microseconds); "two shades" means the
    brightest inner cell is at least a quarter of the way from the darkest cell
    to the brightest pixel around the quad."""
    n = marker_size + 2
    side = n * px_per_cell
    dst = np.array([[0, 0], [side, 0], [side, side], [0, side]], np.float32)
    try:
        M = cv2.getPerspectiveTransform(quad.astype(np.float32), dst)
    except cv2.error:
        return True   # a degenerate quad: let the detector judge it
    patch = cv2.warpPerspective(gray, M, (side, side), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE)
    cells = cv2.resize(patch, (n, n), interpolation=cv2.INTER_AREA)   # cell means
    dark = cv2.minMaxLoc(cells)[0]
    inner_hi = cv2.minMaxLoc(cells[1:-1, 1:-1])[1]
    x0, y0 = (int(v) for v in np.maximum(quad.min(axis=0) - 2, 0))
    x1, y1 = (int(v) + 3 for v in quad.max(axis=0))
    bright = cv2.minMaxLoc(gray[y0:y1, x0:x1])[1]
    return inner_hi - dark >= 0.25 * (bright - dark)


def _boxes(quads):
    """Bounding boxes of (n, 4, 2) quads: lo, hi, larger side, centre."""
    lo, hi = quads.min(axis=1), quads.max(axis=1)
    return lo, hi, (hi - lo).max(axis=1), 0.5 * (lo + hi)


def _unread_candidates(candidates, found, earlier=()) -> list[tuple]:
    """The candidate quads worth a crop read, in order, as (quad, lo, hi, size, cx, cy)
    (bounding box, its larger side, its centre): not over a marker already found
    (``found``: corner arrays; the inside or the outline of a marker), not the same
    quad as an earlier candidate or one of ``earlier`` (the same outline from another
    candidate source)."""
    if not candidates:
        return []
    q = np.stack(candidates)
    lo, hi, size, ctr = _boxes(q)
    keep = np.ones(len(q), bool)
    if found:
        f = np.stack([c.mean(axis=0) for c in found])
        d = np.abs(ctr[:, None, :] - f[None, :, :]).max(axis=2)
        keep &= ~(d < 0.5 * size[:, None]).any(axis=1)
    out, kept = [], []
    if len(earlier):
        _, _, es, ec = _boxes(np.stack(earlier))
        kept = [(x, y, s) for (x, y), s in zip(ec.tolist(), es.tolist())]
    for k in np.flatnonzero(keep):
        s, (cx, cy) = float(size[k]), ctr[k].tolist()
        if any(abs(kx - cx) < 0.2 * s and abs(ky - cy) < 0.2 * s and 0.7 < ks / s < 1.4
               for kx, ky, ks in kept):
            continue
        kept.append((cx, cy, s))
        out.append((q[k], lo[k], hi[k], s, cx, cy))
    return out


def _quad_outline(contour, eps: float):
    """The convex quad a contour outlines, or None.  ``eps``: the polygon fit's
    tolerance (OpenCV's ``polygonalApproxAccuracyRate`` x perimeter).  At half
    size a marker of ~20 px is a ~10 px outline whose blurred corners the fit
    at ``eps`` (under a pixel) keeps as 5 or 6 vertices; those get a second fit
    at twice the tolerance (a marker turned 45 degrees in a white ChArUco
    square, photos 62 and 183 of bench/bench_aruco_photos.py: plain OpenCV
    reads it, the first pass does not outline it)."""
    a = cv2.approxPolyDP(contour, eps, True)
    for k in (2.0, 3.0):
        if not 4 < len(a) <= 8:
            break
        a = cv2.approxPolyDP(contour, k * eps, True)
    if len(a) == 4 and cv2.isContourConvex(a):
        return a.reshape(4, 2)
    return None


class RescuePass:
    """The rescue pass's methods (state lives on the tracker: detectors, registry,
    ``max_rescue``, counters)."""

    def _init_rescue(self, rp) -> None:
        """The crop readers: the permissive rescue (``rp``), the same with the first
        pass's bit correction (strict), and OpenCV's default (plain)."""
        self.rescue_detector = cv2.aruco.ArucoDetector(self.dictionary, rp)
        self.half_scale_candidates = True
        self.plain_fallback = True   # a crop the rescue reads nothing in: OpenCV's default reads it
        strict = cv2.aruco.DetectorParameters()
        for name in dir(rp):
            if not name.startswith("_"):
                try:
                    setattr(strict, name, getattr(rp, name))
                except (AttributeError, TypeError):
                    pass
        strict.errorCorrectionRate = self.params.errorCorrectionRate
        self.strict_detector = cv2.aruco.ArucoDetector(self.dictionary, strict)
        plain = cv2.aruco.DetectorParameters()
        plain.cornerRefinementMethod = self.params.cornerRefinementMethod   # corners as the first pass's
        self.exact_detector = cv2.aruco.ArucoDetector(self.dictionary, plain)
        small = cv2.aruco.DetectorParameters()
        small.adaptiveThreshWinSizeMin = small.adaptiveThreshWinSizeMax = 3
        small.cornerRefinementMethod = self.params.cornerRefinementMethod
        small.errorCorrectionRate = self.params.errorCorrectionRate
        self.small_window_detector = cv2.aruco.ArucoDetector(self.dictionary, small)
        self.small_window_pass = True

    def _rescue_all(self, gray, rejected, corners, ids, wanted=None):
        """The whole rescue after the first pass, until every ``wanted`` id (None:
        every configured one) is found: crop re-reads of the first pass's rejected
        quads and the half-size outlines; then OpenCV's 3 px window pass over the
        whole image and crop re-reads of its rejected quads."""
        self.last_rescue_reads = 0
        wanted = set(self.registry.markers) | set(self.registry.floor_markers) if wanted is None \
            else set(wanted)
        if wanted <= set(ids.tolist()):
            return corners, ids
        cands = [np.asarray(r, np.float64).reshape(4, 2) for r in (rejected if rejected is not None else ())]
        if self.half_scale_candidates:
            cands += self._half_scale_candidates(gray)
        corners, ids = self._rescue(gray, cands, corners, ids)
        if self.small_window_pass and not wanted <= set(ids.tolist()):
            corners, ids, more = self._small_window_read(gray, corners, ids)
            corners, ids = self._rescue(gray, more, corners, ids, earlier=cands)
        return corners, ids

    def _small_window_read(self, gray, corners, ids):
        """OpenCV's detector with its smallest default threshold window (3 px) on the
        whole image: configured markers it reads that the first pass did not join
        (trusted: the first pass's bit correction); its rejected quads are returned
        as candidates."""
        masked = gray.copy()            # markers already found: white, nothing to re-read there
        for c in corners:
            q = np.asarray(c, np.float64).reshape(4, 2)
            mid = q.mean(axis=0)
            cv2.fillConvexPoly(masked, np.rint((q - mid) * 1.1 + mid).astype(np.int32), 255)
        try:
            c3, i3, rej = self.small_window_detector.detectMarkers(masked)
        except cv2.error:
            self.detect_errors += 1
            return corners, ids, []
        have = set(int(i) for i in ids)
        configured = self.registry.markers.keys() | self.registry.floor_markers.keys()
        add_c, add_i = [], []
        for c, i in zip(c3, normalise_ids(i3)):
            if int(i) not in have and int(i) in configured:
                have.add(int(i))
                add_c.append(np.asarray(c, np.float64).reshape(4, 2))
                add_i.append(int(i))
        if add_i:
            self.last_rescued += len(add_i)
            corners = corners + add_c
            ids = np.concatenate([ids, np.asarray(add_i, np.int64)])
        return corners, ids, [np.asarray(r, np.float64).reshape(4, 2) for r in (rej if rej is not None else ())]

    def _rescue_plausible(self, spec, floor_corners, t: float) -> bool:
        """A rescued marker counts only near where its body was last tracked, recently."""
        last = self._last_tracked.get(spec.body)
        if last is None or not (0.0 <= t - last[0] <= self.rescue_max_age_s):
            return False
        m = self.mount_for(spec)
        cx, cy = np.asarray(floor_corners, float).mean(axis=0)
        reach = self.rescue_radius_m + math.hypot(m.offset_x_m, m.offset_y_m)
        return math.hypot(cx - last[1], cy - last[2]) <= reach

    def _half_scale_candidates(self, gray) -> list[np.ndarray]:
        """Convex quads (full-resolution pixels) outlined by an adaptive threshold
        of the image at half size with a 7 px window (about 14 px at full size,
        what OpenCV's default 13 px window sees): markers whose outline the fast
        pass's small window did not close (blur, JPEG blocks, cells of 2-3 px)
        have one there.  Only outlines, no bits: a fraction of a pass."""
        h, w = gray.shape[:2]
        if min(h, w) < 64:
            return []
        small = cv2.resize(gray[:h // 2 * 2, :w // 2 * 2], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        th = cv2.adaptiveThreshold(small, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY_INV, 7,
                                   self.params.adaptiveThreshConstant)
        contours, tree = cv2.findContours(th, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
        lo = max(8.0, self.params.minMarkerPerimeterRate * max(w, h) / 2)
        hi = self.params.maxMarkerPerimeterRate * max(w, h) / 2
        quads = []
        if tree is None:
            return []
        n_px = np.fromiter(map(len, contours), np.int64, len(contours))
        for k in np.flatnonzero((tree[0, :, 3] < 0) & (n_px >= lo) & (n_px <= hi)).tolist():
            c = contours[k]
            a = _quad_outline(c, self.params.polygonalApproxAccuracyRate * len(c))
            if a is not None:
                quads.append((a.astype(np.float64) + 0.5) * 2.0 - 0.5)
        return quads

    def _rescue(self, gray, candidates, corners, ids, earlier=()):
        """Re-read candidate quads (the first pass's rejected ones, then the half-size
        outlines) in crops around them; only configured ids are kept (the position
        check follows in :meth:`process_detailed`).

        Candidates whose inside is one flat grey (a chessboard square of a ChArUco
        board, a dark box, a robot's shadow: no marker has fewer than two white
        cells) and candidates over a marker already found are skipped before any
        crop is read: on a ChArUco photo that is most of them."""
        have = set(int(i) for i in ids)
        configured = set(self.registry.markers) | set(self.registry.floor_markers)
        corrected: set[int] = set()
        h, w = gray.shape[:2]
        found_at: list[list[float]] = []     # markers the rescue adds
        extra_c, extra_i = [], []
        n_read = 0
        for q, lo, hi, size, cx, cy in _unread_candidates(candidates, corners, earlier):
            if n_read >= self.max_rescue:
                break
            if any(abs(fx - cx) < 0.5 * size and abs(fy - cy) < 0.5 * size for fx, fy in found_at):
                continue   # the inside (or the outline) of a marker the rescue found
            centre = q.mean(axis=0)
            if not _has_cells_of_two_shades(gray, q, self.dictionary.markerSize):
                continue
            n_read += 1
            pad = max(8.0, 0.5 * size)
            x0, y0 = max(int(lo[0] - pad), 0), max(int(lo[1] - pad), 0)
            x1, y1 = min(int(hi[0] + pad) + 1, w), min(int(hi[1] + pad) + 1, h)
            if x1 - x0 < 8 or y1 - y0 < 8:
                continue
            crop = np.ascontiguousarray(gray[y0:y1, x0:x1])
            for c, i, trusted in self._read_crop(crop, centre - [x0, y0], pad, have, configured):
                c = c + [x0, y0]
                if not trusted and not self._plain_reads_at(gray, c, i):
                    corrected.add(i)
                have.add(i)
                found_at.append(c.mean(axis=0).tolist())
                extra_c.append(c)
                extra_i.append(i)
        self.last_rescue_reads += n_read
        if extra_i:
            self.last_rescued += len(extra_i)
            self._rescued_ids |= corrected
            corners = corners + extra_c
            ids = np.concatenate([ids, np.asarray(extra_i, np.int64)])
        return corners, ids

    def _plain_reads_at(self, gray, corners, marker_id: int) -> bool:
        """Does OpenCV's default detector read ``marker_id`` at ``corners`` (full-image
        pixels) in a crop framed on the marker itself (a margin of one marker side)?
        The candidate's own crop can be framed on a larger outline (a ChArUco square)
        where the default detector's windows see the marker differently."""
        h, w = gray.shape[:2]
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        pad = max(8.0, float(max(hi - lo)))
        x0, y0 = max(int(lo[0] - pad), 0), max(int(lo[1] - pad), 0)
        x1, y1 = min(int(hi[0] + pad) + 1, w), min(int(hi[1] + pad) + 1, h)
        crop = np.ascontiguousarray(gray[y0:y1, x0:x1])
        centre = corners.mean(axis=0) - [x0, y0]
        return any(i == marker_id for _, i in self._detect_in(self.exact_detector, crop, centre, pad,
                                                                (), {marker_id}))

    def _detect_in(self, det, crop, centre, pad, have, configured) -> list[tuple[np.ndarray, int]]:
        """Configured, not yet found markers ``det`` reads at the candidate's centre
        (``centre`` and the corners in crop pixels)."""
        try:
            c2, i2, _ = det.detectMarkers(crop)
        except cv2.error:   # e.g. CORNER_REFINE_CONTOUR's line fit on a degenerate crop
            self.detect_errors += 1
            return []
        out = []
        for c, i in zip(c2, normalise_ids(i2)):
            c = np.asarray(c, np.float64).reshape(4, 2)
            # the marker found must be the candidate, not a neighbour
            if int(i) not in have and int(i) in configured and \
                    np.linalg.norm(c.mean(axis=0) - centre) <= 0.25 * pad + 2:
                out.append((c, int(i)))
        return out

    def _read_crop(self, crop, centre, pad, have, configured) -> list[tuple[np.ndarray, int, bool]]:
        """(corners in the crop, id, trusted) of the candidate's marker.  Trusted: read
        with no more bit correction than the first pass allows, by the rescue's own
        parameters or (nothing read) by OpenCV's default detector; a read with
        corrected bits only is checked by :meth:`_plain_reads_at` in :meth:`_rescue`."""
        found = self._detect_in(self.rescue_detector, crop, centre, pad, have, configured)
        if not found:
            if not self.plain_fallback:
                return []
            return [(c, i, True) for c, i in self._detect_in(self.exact_detector, crop, centre, pad,
                                                              have, configured)]
        strict = {j for _, j in self._detect_in(self.strict_detector, crop, centre, pad, have, configured)}
        return [(c, i, i in strict) for c, i in found]
