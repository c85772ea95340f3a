"""Printable marker sheets at exact physical size: robot markers, arena
(floor) markers and the ChArUco board, with ids and sizes printed on them.

* PNG: one image per page at ``dpi`` (A4 at 300 dpi = 2480 x 3508 px); a
  marker of side L mm spans round(L / 25.4 * dpi) pixels (the bitmap is
  resampled with nearest neighbour to exactly that), DPI stored in the file.
* PDF: matplotlib's PDF backend with the figure size = the page size in
  inches, one axes spanning the page in millimetre coordinates, the bitmaps
  placed with ``imshow(extent=...)`` -- so the PDF page is exactly A4 (or
  the size asked for) and every marker exactly L mm when printed at 100 %
  ("actual size", no "fit to page").  A 100 mm scale bar on every page lets
  the user check the print.

The marker side is the black square (ArUco convention; the white quiet zone
of one cell around it is extra).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from hil.limits import MARKER_DICTIONARY
from .board import DICTIONARIES, BoardSpec
from .errors import CalibrationError

__all__ = ["PAGES_MM", "SheetItem", "marker_items", "board_item", "layout_pages", "write_sheets",
           "robot_marker_sheets", "arena_marker_sheets", "board_sheet"]

PAGES_MM = {"A4": (210.0, 297.0), "A3": (297.0, 420.0), "letter": (215.9, 279.4)}


@dataclass
class SheetItem:
    """A bitmap to print at ``width_mm`` x ``height_mm`` with a label."""

    bitmap: np.ndarray          # uint8, the exact content (black square / board), no quiet zone
    width_mm: float
    height_mm: float
    label: str
    quiet_mm: float = 0.0       # white border kept free around it


def _marker_bitmap(dictionary: str, marker_id: int) -> np.ndarray:
    d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[dictionary])
    if not 0 <= marker_id < d.bytesList.shape[0]:
        raise CalibrationError(f"marker id {marker_id} is not in {dictionary} "
                               f"(0..{d.bytesList.shape[0] - 1})")
    cells = d.markerSize + 2
    return d.generateImageMarker(int(marker_id), cells * 10, borderBits=1)


def marker_items(ids: Sequence[int], side_mm: float, dictionary: str = MARKER_DICTIONARY,
                 kind: str = "robot", names: dict | None = None) -> list[SheetItem]:
    d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[dictionary])
    cell_mm = side_mm / (d.markerSize + 2)
    out = []
    for i in ids:
        who = f" {names[i]}" if names and i in names else ""
        out.append(SheetItem(_marker_bitmap(dictionary, int(i)), side_mm, side_mm,
                             f"{kind}{who} id {i}  {side_mm:g} mm  {dictionary}"
                             + ("  (top edge = forward)" if kind == "robot" else ""), quiet_mm=cell_mm))
    return out


def board_item(spec: BoardSpec) -> SheetItem:
    w, h = spec.size_m
    img = spec.image(px_per_m=20000.0)   # 20 px per mm
    # the board's outer squares need no quiet zone of their own
    return SheetItem(img, w * 1000, h * 1000, spec.describe(), quiet_mm=0.0)


def layout_pages(items: Sequence[SheetItem], page_mm, margin_mm: float = 10.0, gap_mm: float = 4.0,
                 label_mm: float = 6.0):
    """Shelf packing: pages of [(item, x_mm, y_mm)] (top-left of the bitmap)."""
    pw, ph = page_mm
    pages, cur = [], []
    x = y = margin_mm
    row_h = 0.0
    for it in items:
        w = it.width_mm + 2 * it.quiet_mm
        h = it.height_mm + 2 * it.quiet_mm + label_mm
        if w > pw - 2 * margin_mm or h > ph - 2 * margin_mm - 10:
            raise CalibrationError(f"{it.label}: {it.width_mm:g} x {it.height_mm:g} mm does not fit "
                                   f"on a {pw:g} x {ph:g} mm page; choose a larger page")
        if x + w > pw - margin_mm:
            x, y, row_h = margin_mm, y + row_h + gap_mm, 0.0
        if y + h > ph - margin_mm - 10:      # 10 mm kept for the scale bar
            pages.append(cur)
            cur, x, y, row_h = [], margin_mm, margin_mm, 0.0
        cur.append((it, x + it.quiet_mm, y + it.quiet_mm))
        x += w + gap_mm
        row_h = max(row_h, h)
    if cur:
        pages.append(cur)
    return pages


def _render_png(page, page_mm, dpi, title) -> np.ndarray:
    pw, ph = page_mm
    px = lambda mm: int(round(mm / 25.4 * dpi))
    img = np.full((px(ph), px(pw)), 255, np.uint8)
    for it, x, y in page:
        w, h = px(it.width_mm), px(it.height_mm)
        bm = cv2.resize(it.bitmap, (w, h), interpolation=cv2.INTER_NEAREST)
        x0, y0 = px(x), px(y)
        img[y0:y0 + h, x0:x0 + w] = bm
        cv2.putText(img, it.label, (x0, y0 + h + px(it.quiet_mm) + px(3.5)), cv2.FONT_HERSHEY_SIMPLEX,
                    dpi / 300 * 0.8, 0, max(1, dpi // 150), cv2.LINE_AA)
    # scale bar: 100 mm
    yb = px(ph - 10)
    cv2.rectangle(img, (px(12), yb), (px(112), yb + max(2, px(0.8))), 0, -1)
    cv2.putText(img, f"100 mm (print at 100 %)  {title}", (px(12), yb - px(1.5)),
                cv2.FONT_HERSHEY_SIMPLEX, dpi / 300 * 0.8, 0, max(1, dpi // 150), cv2.LINE_AA)
    return img


def _pdf_page(pdf, page, page_mm, title):
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    pw, ph = page_mm
    fig = plt.figure(figsize=(pw / 25.4, ph / 25.4))
    ax = fig.add_axes([0, 0, 1, 1])
    ax.set_xlim(0, pw)
    ax.set_ylim(ph, 0)
    ax.axis("off")
    for it, x, y in page:
        ax.imshow(it.bitmap, cmap="gray", vmin=0, vmax=255, interpolation="nearest",
                  extent=(x, x + it.width_mm, y + it.height_mm, y))
        ax.text(x, y + it.height_mm + it.quiet_mm + 3.5, it.label, fontsize=7, va="baseline")
    ax.add_patch(matplotlib.patches.Rectangle((12, ph - 10), 100, 0.8, color="black", lw=0))
    ax.text(12, ph - 11.5, f"100 mm (print at 100 %)  {title}", fontsize=7)
    ax.set_xlim(0, pw)
    ax.set_ylim(ph, 0)
    pdf.savefig(fig)
    plt.close(fig)


def write_sheets(items: Sequence[SheetItem], out_stem, page: str = "A4", dpi: int = 300,
                 landscape: bool = False, title: str = "", margin_mm: float = 10.0) -> list[Path]:
    """Write ``<stem>.pdf`` (all pages) and ``<stem>_p<k>.png`` per page."""
    from matplotlib.backends.backend_pdf import PdfPages
    if page not in PAGES_MM:
        raise CalibrationError(f"unknown page {page!r}; choose one of {sorted(PAGES_MM)}")
    page_mm = PAGES_MM[page][::-1] if landscape else PAGES_MM[page]
    pages = layout_pages(items, page_mm, margin_mm=margin_mm)     # raises before anything is written
    stem = Path(out_stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    pdf_path = stem.with_suffix(".pdf")
    with PdfPages(pdf_path) as pdf:
        for pg in pages:
            _pdf_page(pdf, pg, page_mm, title)
    out.append(pdf_path)
    for k, pg in enumerate(pages, 1):
        p = stem.parent / f"{stem.name}_p{k}.png"
        cv2.imwrite(str(p), _render_png(pg, page_mm, dpi, title))
        _set_png_dpi(p, dpi)
        out.append(p)
    return out


def _set_png_dpi(path: Path, dpi: int) -> None:
    """Insert a pHYs chunk (pixels per metre) so viewers print at size."""
    import struct
    import zlib
    data = path.read_bytes()
    ppm = int(round(dpi / 0.0254))
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    pos = 8 + 4 + 4 + 13 + 4   # after the IHDR chunk
    path.write_bytes(data[:pos] + chunk + data[pos:])


def robot_marker_sheets(ids, out_stem, side_mm=45.0, dictionary=MARKER_DICTIONARY, names=None, **kw):
    return write_sheets(marker_items(ids, side_mm, dictionary, "robot", names), out_stem,
                        title="robot markers", **kw)


def arena_marker_sheets(floor_markers, out_stem, dictionary=MARKER_DICTIONARY, **kw):
    items = []
    for fm in floor_markers:
        it = marker_items([fm.marker_id], fm.side_m * 1000, dictionary, "arena")[0]
        it.label += f"  at ({fm.x:+.3f}, {fm.y:+.3f}) m, up {math.degrees(fm.yaw):.0f} deg"
        items.append(it)
    return write_sheets(items, out_stem, title="arena floor markers", **kw)


def board_sheet(spec: BoardSpec, out_stem, page="A4", **kw):
    it = board_item(spec)
    pw, ph = PAGES_MM.get(page, PAGES_MM["A4"])
    landscape = it.width_mm > it.height_mm and it.width_mm > pw - 12
    return write_sheets([it], out_stem, page=page, landscape=landscape, title="ChArUco board",
                        margin_mm=kw.pop("margin_mm", 6.0), **kw)
