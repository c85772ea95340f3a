"""Where in the image the calibration has seen board corners: a coarse grid
of counts, its coverage fraction and a text / image rendering for the
capture loop."""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["Coverage"]


class Coverage:
    """Counts of board corners per image cell (``cells`` = (columns, rows))."""

    def __init__(self, image_size, cells=(8, 6)):
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.cells = (int(cells[0]), int(cells[1]))
        self.counts = np.zeros((self.cells[1], self.cells[0]), np.int64)

    def add(self, pts) -> None:
        p = np.asarray(pts, float).reshape(-1, 2)
        w, h = self.image_size
        cx = np.clip((p[:, 0] / w * self.cells[0]).astype(int), 0, self.cells[0] - 1)
        cy = np.clip((p[:, 1] / h * self.cells[1]).astype(int), 0, self.cells[1] - 1)
        np.add.at(self.counts, (cy, cx), 1)

    @property
    def fraction(self) -> float:
        """Fraction of the cells holding at least one corner."""
        return float(np.mean(self.counts > 0))

    def text(self) -> str:
        """One line per cell row: '#' seen >= 5 corners, '+' 1-4, '.' none."""
        rows = []
        for r in self.counts:
            rows.append("".join("#" if c >= 5 else "+" if c > 0 else "." for c in r))
        return "\n".join(rows)

    def overlay(self, image) -> np.ndarray:
        """A BGR copy of ``image`` with the covered cells tinted green and the
        empty ones red (for the live capture window / saved preview)."""
        img = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        out = img.copy()
        w, h = self.image_size
        tint = np.zeros_like(out)
        for r in range(self.cells[1]):
            for c in range(self.cells[0]):
                x0, x1 = int(c * w / self.cells[0]), int((c + 1) * w / self.cells[0])
                y0, y1 = int(r * h / self.cells[1]), int((r + 1) * h / self.cells[1])
                tint[y0:y1, x0:x1] = (0, 160, 0) if self.counts[r, c] > 0 else (0, 0, 160)
                cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), (255, 255, 255), 1)
        return cv2.addWeighted(out, 0.75, tint, 0.25, 0)
