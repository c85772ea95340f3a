"""PNG plots of calibration residuals (matplotlib, Agg backend)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_camera_residuals", "plot_floor_residuals"]


def _plt():
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt


def plot_camera_residuals(result, path) -> Path:
    """Left: reprojection residual vectors (x20) at the corners' image
    positions; right: per-view RMS."""
    plt = _plt()
    path = Path(path)
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.8), gridspec_kw={"width_ratios": [1.6, 1]})
    w, h = result.intrinsics.size
    allres = np.concatenate(result.residuals_px) if result.residuals_px else np.zeros((1, 2))
    p95 = float(np.percentile(np.linalg.norm(allres, axis=1), 95)) or 1.0
    k = float(max(20, round(0.02 * w / p95, -1)))      # 95 % of the arrows shorter than 2 % of the width
    for pts, res in zip(result.image_pts, result.residuals_px):
        a.quiver(pts[:, 0], pts[:, 1], res[:, 0], res[:, 1], angles="xy", scale_units="xy",
                 scale=1 / k, width=0.002, color="tab:blue")
    a.set_xlim(0, w)
    a.set_ylim(h, 0)
    a.set_aspect("equal")
    a.set_title(f"reprojection residuals x{k:.0f} (RMS {result.rms_px:.3f} px)")
    a.set_xlabel("u [px]")
    a.set_ylabel("v [px]")
    k = np.arange(len(result.per_view_rms_px))
    b.bar(k, result.per_view_rms_px, color="tab:orange")
    b.set_xticks(k)
    b.set_xticklabels(result.view_names, rotation=90, fontsize=6)
    b.set_ylabel("RMS [px]")
    b.set_title("per view")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_floor_residuals(result, path) -> Path:
    """Marker positions on the floor with their residual vectors, and the
    per-marker residual (mm) against the warning threshold."""
    plt = _plt()
    path = Path(path)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.8))
    ids = sorted(result.per_marker_mm)
    pos = np.array([result.marker_xy[i] for i in ids])
    if result.corner_res_mm:
        cxy = np.concatenate([result.corner_xy[i] for i in ids])
        cres = np.concatenate([result.corner_res_mm[i] for i in ids])
    else:
        cxy, cres = pos, np.array([result.per_marker_vec_mm[i] for i in ids])
    a.plot(pos[:, 0], pos[:, 1], "s", color="0.7", ms=4)
    # corner residual vectors, 1 mm drawn as 50 mm
    a.quiver(cxy[:, 0], cxy[:, 1], cres[:, 0], cres[:, 1], angles="xy", scale_units="xy",
             scale=1000.0 / 50.0, color="tab:blue", width=0.004)
    for i, (x, y) in zip(ids, pos):
        a.annotate(str(i), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
    a.set_aspect("equal")
    a.set_title("corner residuals (1 mm drawn as 50 mm)")
    a.set_xlabel("x [m]")
    a.set_ylabel("y [m]")
    b.bar([str(i) for i in ids], [result.per_marker_mm[i] for i in ids], color="tab:green")
    b.axhline(result.threshold_mm, color="tab:red", ls="--", label=f"warn {result.threshold_mm:g} mm")
    b.set_xlabel("marker id")
    b.set_ylabel("RMS residual [mm]")
    b.legend()
    b.set_title(f"per marker (median {result.median_mm:.2f} mm)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
