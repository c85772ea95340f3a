"""The experiment plot stays readable with a dozen conditions: one panel per
condition (small multiples), each titled with its condition and run count, no
legend over the curves."""
from __future__ import annotations

import numpy as np

from hil.experiments.report import plot_experiment


def _trace(rng, d0, rate, t_end):
    t = np.arange(0.0, t_end, 1.0)
    d = np.maximum(0.05, d0 - rate * t + rng.normal(0, 0.01, len(t)))
    return {"t": t, "distance_to_goal_m": d, "object_speed_mps": np.full(len(t), rate) + rng.normal(0, 1e-4, len(t))}


def test_twelve_conditions_one_panel_each(tmp_path, monkeypatch):
    rng = np.random.default_rng(7)
    groups = {f"shape {k} x{1 + k % 3}": [_trace(rng, 1.7, 0.004 + 0.0007 * k, 300 + 20 * r) for r in range(4)]
              for k in range(12)}
    groups["no runs"] = []
    saved = {}
    from matplotlib.figure import Figure
    orig = Figure.savefig

    def spy(self, *a, **kw):
        saved["fig"] = self
        return orig(self, *a, **kw)
    monkeypatch.setattr(Figure, "savefig", spy)
    out = plot_experiment(groups, tmp_path / "robustness.png", "robustness")
    assert out is not None and out.stat().st_size > 20_000
    fig = saved["fig"]
    panels = [ax for ax in fig.axes if ax.get_visible() and ax.get_title()]
    assert sorted(ax.get_title() for ax in panels) == sorted(f"{c}  (n = 4)" for c in groups if groups[c])
    assert all(ax.get_legend() is None for ax in fig.axes)
    # each panel draws its own condition in colour over the 11 others in grey
    blue = [ln for ln in panels[0].get_lines() if ln.get_color() == "#1f4e9c"]
    grey = [ln for ln in panels[0].get_lines() if ln.get_color() == "0.82"]
    assert len(blue) == 1 and len(grey) == 11
    w, h = fig.get_size_inches()
    assert w <= 14 and h <= 12                                     # a page, not a poster


def test_one_condition_and_empty(tmp_path):
    rng = np.random.default_rng(1)
    assert plot_experiment({"a": []}, tmp_path / "x.png", "x") is None
    assert plot_experiment({"a": [_trace(rng, 1.0, 0.01, 50)]}, tmp_path / "y.png", "y").is_file()
