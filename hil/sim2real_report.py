"""The sim-to-real report: ``report.md``, ``overlay.png`` and ``sim2real.json``."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from .sim2real import FitResult, SimRun


def _fmt(x, nd=1):
    return "-" if x is None else f"{x:.{nd}f}"


def overlay_plot(path: Path, real: SimRun, sims: Sequence[SimRun], goal, outline_xy,
                 refit: Sequence[SimRun] = ()) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(12, 8.5))
    a = ax[0, 0]
    a.plot(real.obj[:, 0], real.obj[:, 1], color="black", lw=2.2, label="recorded")
    for j, s in enumerate(sims):
        a.plot(s.obj[:, 0], s.obj[:, 1], color="tab:blue", lw=1, alpha=0.8,
               label="fallback (default constants)" if j == 0 else None)
    for j, s in enumerate(refit):
        a.plot(s.obj[:, 0], s.obj[:, 1], color="tab:orange", lw=1, alpha=0.8,
               label="fallback (fitted constants)" if j == 0 else None)
    o = np.vstack([outline_xy, outline_xy[:1]])
    a.plot(o[:, 0], o[:, 1], color="grey", lw=1, label="object at start")
    a.plot(*goal, marker="*", color="red", ms=14, ls="none", label="goal")
    a.set_aspect("equal")
    a.set_title("object path")
    a.set_xlabel("x (m)")
    a.set_ylabel("y (m)")
    a.legend(fontsize=8, loc="best")

    def curves(a, key, title, ylabel):
        a.plot(real.t, getattr(real, key), color="black", lw=2, label="recorded")
        for j, s in enumerate(sims):
            a.plot(s.t, getattr(s, key), color="tab:blue", lw=0.9, alpha=0.8,
                   label="fallback (default)" if j == 0 else None)
        for j, s in enumerate(refit):
            a.plot(s.t, getattr(s, key), color="tab:orange", lw=0.9, alpha=0.8,
                   label="fallback (fitted)" if j == 0 else None)
        a.set_title(title)
        a.set_xlabel("time (s)")
        a.set_ylabel(ylabel)
        a.grid(alpha=0.3)
        a.legend(fontsize=8)

    curves(ax[0, 1], "distance_m", "distance from object to goal", "m")
    # object speed, smoothed over 1 s so the curves can be told apart
    k = np.ones(10) / 10
    a = ax[1, 0]
    a.plot(real.t, np.convolve(real.speed_mps, k, "same"), color="black", lw=2, label="recorded")
    for j, s in enumerate(sims):
        a.plot(s.t, np.convolve(s.speed_mps, k, "same"), color="tab:blue", lw=0.9, alpha=0.8,
               label="fallback (default)" if j == 0 else None)
    for j, s in enumerate(refit):
        a.plot(s.t, np.convolve(s.speed_mps, k, "same"), color="tab:orange", lw=0.9, alpha=0.8,
               label="fallback (fitted)" if j == 0 else None)
    a.set_title("object speed (1 s mean)")
    a.set_xlabel("time (s)")
    a.set_ylabel("m/s")
    a.grid(alpha=0.3)
    a.legend(fontsize=8)
    a = ax[1, 1]
    for j, s in enumerate(sims):
        m = min(len(s.t), len(real.t))
        a.plot(s.t[:m], np.hypot(*(s.obj[:m, :2] - real.obj[:m, :2]).T), color="tab:blue", lw=0.9,
               label="default" if j == 0 else None)
    for j, s in enumerate(refit):
        m = min(len(s.t), len(real.t))
        a.plot(s.t[:m], np.hypot(*(s.obj[:m, :2] - real.obj[:m, :2]).T), color="tab:orange", lw=0.9,
               label="fitted" if j == 0 else None)
    a.set_title("object position: fallback minus recording")
    a.set_xlabel("time (s)")
    a.set_ylabel("m")
    a.grid(alpha=0.3)
    a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _table(real: SimRun, runs: Sequence[SimRun], label: str) -> list[str]:
    out = []
    for s in runs:
        m = min(len(s.t), len(real.t))
        err = np.hypot(*(s.obj[:m, :2] - real.obj[:m, :2]).T)
        t = np.asarray(real.t[:m])

        def at_time(tt):
            i = int(np.searchsorted(t, tt - 1e-6))
            return float(err[i]) if i < m else None
        at = {tt: at_time(tt) for tt in (10, 30, 60)}
        out.append(f"| {label} | {s.seed} | {_fmt(s.first_contact_s)} | {_fmt(s.transport_time_s)} | "
                   f"{_fmt(at[10], 3)} | {_fmt(at[30], 3)} | {_fmt(at[60], 3)} | {float(err.max()):.3f} |")
    return out


def write_sim2real_report(out: Path, rec_path: Path, real: SimRun, sims: Sequence[SimRun], goal, outline_xy,
                 constants: dict, fit: FitResult | None = None, refit: Sequence[SimRun] = (),
                 wheel_factors=None) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    overlay_plot(out / "overlay.png", real, sims, goal, outline_xy, refit)
    lines = [f"# Sim-to-real: {rec_path}", "",
             "The fallback plant started from the recording's first frame with the same controller, "
             "seed and goal (first row), and further seeds; times in seconds, position gaps in metres "
             "(the object's centre, fallback minus recording).", "",
             "![overlay](overlay.png)", "",
             "| run | seed | first contact | transport time | gap at 10 s | at 30 s | at 60 s | max gap |",
             "|---|---:|---:|---:|---:|---:|---:|---:|",
             f"| recorded | {real.seed} | {_fmt(real.first_contact_s)} | {_fmt(real.transport_time_s)} "
             "| 0 | 0 | 0 | 0 |"]
    lines += _table(real, sims, "fallback")
    lines += _table(real, refit, "fitted")
    lines += ["", "Plant constants used for the fallback rows:", ""]
    lines += [f"* `{k}` = {v:.4g}" for k, v in constants.items()]
    if fit is not None:
        lines += ["", "## Fit (one-step prediction on the recorded ticks with contact)", "",
                  f"{fit.ticks} ticks, {fit.evaluations} evaluations; mean one-step error "
                  f"{np.sqrt(fit.loss_start) * 1000:.2f} mm at the start, "
                  f"{np.sqrt(fit.loss) * 1000:.2f} mm at the fit.", "",
                  "| constant | fitted | start |", "|---|---:|---:|"]
        for k, v in fit.constants.items():
            lines.append(f"| `{k}` | {v:.4g}{'' if k in fit.fitted else ' (fixed)'} | "
                         f"{constants.get(k, float('nan')):.4g} |")
        lines += ["", f"Command latency of the one-step model: {fit.latency_s * 1000:.0f} ms "
                  f"({'fitted' if fit.latency_fitted else 'given'}): a tick's wheel command reaches the "
                  "robots this long after the pose it was computed from (pose age, controller, radio)."]
        if fit.sensitivity:
            sens = fit.sensitivity
            lines += ["", "### How sharply the recordings decide each constant", "",
                      "Rise of the mean one-step loss for a 10 % change at the fit (loss at the fit "
                      f"{sens['loss_m2'] * 1e6:.4f} mm^2):", "",
                      "| change | loss rise (mm^2) | relative |", "|---|---:|---:|"]
            for p, r in sens["rise_10pct_each"].items():
                lines.append(f"| `{p}` alone | {r * 1e6:.4f} | {r / sens['loss_m2']:.2%} |")
            for d in sens["directions"]:
                vec = ", ".join(f"{v:+.2f} {p}" for v, p in zip(d["vector"], sens["params"]))
                lines.append(f"| along ({vec}) | {d['rise_10pct'] * 1e6:.4f} | "
                             f"{d['rise_10pct'] / sens['loss_m2']:.2%} |")
            lines += ["", "(directions: the eigenvectors of the loss's curvature in log space; the "
                      "weakest one is the combination the recordings decide least.)"]
        lines += ["", "While robots push quasi-statically only the ratio of traction force to ground "
                  "friction decides whether the object moves; the object's acceleration when two or "
                  "three robots push decides each alone.  Record trials with different numbers of "
                  "robots, or fix one from a measurement (`--fix object_friction=...`)."]
    if wheel_factors is not None:
        lines += ["", "## Wheel factors (least squares on free driving)", "",
                  "| robot | left | right |", "|---|---:|---:|"]
        lines += [f"| r{i} | {l:.3f} | {r:.3f} |" for i, (l, r) in enumerate(np.asarray(wheel_factors))]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    doc = {"recording": str(rec_path),
           "recorded": {"transport_time_s": real.transport_time_s,
                        "time_to_first_contact_s": real.first_contact_s},
           "fallback": [{"seed": s.seed, "transport_time_s": s.transport_time_s,
                         "time_to_first_contact_s": s.first_contact_s} for s in sims],
           "fitted_runs": [{"seed": s.seed, "transport_time_s": s.transport_time_s,
                            "time_to_first_contact_s": s.first_contact_s} for s in refit],
           "constants": constants, "fit": fit.as_dict() if fit else None,
           "wheel_factors": None if wheel_factors is None else np.asarray(wheel_factors).tolist()}
    (out / "sim2real.json").write_text(json.dumps(doc, indent=2) + "\n")
    return doc
