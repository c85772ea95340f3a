"""Tables, plots and ``report.md`` from a results folder."""
from __future__ import annotations

import json
import math
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .runner import ResultStore
from .spec import PAPER_CI_HALF_WIDTH_S, experiments, variant_hash, variant_label
from .stats import MeanCI, PairedDiff, mean_ci, mean_ci_along, paired_difference, wilson_interval

DEFAULT_HASH = variant_hash({})


@dataclass(frozen=True)
class ConditionStats:
    condition: str
    runs: int
    delivered: int
    success_low: float
    success_high: float
    transport: MeanCI
    first_contact: MeanCI
    sim_per_wall: float
    paper_mean_s: float | None
    paper_half_width_s: float | None

    @property
    def success_rate(self) -> float:
        return self.delivered / self.runs if self.runs else math.nan


def _paper(condition: str) -> tuple[float | None, float | None]:
    from ..scenarios import ScenarioError, get_scenario
    try:
        mean = get_scenario(condition).paper_transport_time_s
    except ScenarioError:
        mean = None
    return (float(mean) if mean is not None else None, PAPER_CI_HALF_WIDTH_S.get(condition))


def _ordered_conditions(experiment: str, rows: list[dict]) -> list[str]:
    known = list(experiments()[experiment].conditions) if experiment in experiments() else []
    present = {r["condition"] for r in rows}
    return [c for c in known if c in present] + sorted(present - set(known))


def condition_stats(rows: list[dict], experiment: str) -> list[ConditionStats]:
    """One entry per condition of the rows (all of one experiment and variant)."""
    by_cond = defaultdict(list)
    for r in rows:
        by_cond[r["condition"]].append(r)
    out = []
    for c in _ordered_conditions(experiment, rows):
        rs = by_cond[c]
        n = len(rs)
        k = sum(bool(r["delivered"]) for r in rs)
        lo, hi = wilson_interval(k, n)
        sim = sum(r["sim_time_s"] for r in rs)
        wall = sum(r["wall_time_s"] for r in rs)
        pm, ph = _paper(c)
        out.append(ConditionStats(
            c, n, k, lo, hi,
            mean_ci([r["transport_time_s"] for r in rs if r["delivered"]]),
            mean_ci([r["time_to_first_contact_s"] for r in rs]),
            sim / wall if wall > 0 else math.nan, pm, ph))
    return out


def _fmt_ci(ci: MeanCI, digits: int = 0) -> str:
    if ci.n == 0:
        return "–"
    if not math.isfinite(ci.half_width):
        return f"{ci.mean:.{digits}f} (n = 1)"
    return f"{ci.mean:.{digits}f} ± {ci.half_width:.{digits}f}"


def _fmt_pct(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{100 * x:.0f} %"


def stats_table(st: list[ConditionStats], timing: bool = True) -> str:
    """Markdown table; ``timing=False`` leaves out the (wall-clock) speed column."""
    lines = ["| condition | runs | delivered | success rate (95 % CI) | transport time (s), mean ± 95 % CI "
             "| paper (s) | first contact (s) |" + (" sim-s per wall-s |" if timing else ""),
             "|---|---:|---:|---|---|---|---|" + ("---:|" if timing else "")]
    for s in st:
        if s.paper_mean_s is None:
            paper = "–"
        elif s.paper_half_width_s is None:
            paper = f"{s.paper_mean_s:.0f}"
        else:
            paper = f"{s.paper_mean_s:.0f} ± {s.paper_half_width_s:.0f}"
        lines.append(f"| {s.condition} | {s.runs} | {s.delivered} | {_fmt_pct(s.success_rate)} "
                     f"({_fmt_pct(s.success_low)}–{_fmt_pct(s.success_high)}) | {_fmt_ci(s.transport)} "
                     f"| {paper} | {_fmt_ci(s.first_contact, 1)} |"
                     + (f" {s.sim_per_wall:.0f} |" if timing else ""))
    return "\n".join(lines)


# ------------------------------------------------------------------ paired
@dataclass(frozen=True)
class ConditionComparison:
    condition: str
    pairs: int                 # runs recorded for both
    baseline_delivered: int
    variant_delivered: int
    diff: PairedDiff           # over the pairs delivered in both


def compare_rows(baseline: list[dict], variant: list[dict], experiment: str) -> list[ConditionComparison]:
    """Pair runs by (condition, run index): the same seeds."""
    b = {(r["condition"], int(r["run"])): r for r in baseline}
    v = {(r["condition"], int(r["run"])): r for r in variant}
    keys = sorted(set(b) & set(v))
    out = []
    for c in _ordered_conditions(experiment, [b[k] for k in keys]):
        ks = [k for k in keys if k[0] == c]
        tb = [b[k]["transport_time_s"] if b[k]["delivered"] else None for k in ks]
        tv = [v[k]["transport_time_s"] if v[k]["delivered"] else None for k in ks]
        out.append(ConditionComparison(c, len(ks), sum(x is not None for x in tb),
                                       sum(x is not None for x in tv), paired_difference(tb, tv)))
    return out


def comparison_table(comps: list[ConditionComparison]) -> str:
    lines = ["| condition | paired runs | success default | success variant | both delivered "
             "| Δ transport time (variant − default, s), mean ± 95 % CI | p (paired t) |",
             "|---|---:|---:|---:|---:|---|---:|"]
    for c in comps:
        d = c.diff
        if d.n == 0:
            diff = "–"
        elif not math.isfinite(d.half_width):
            diff = f"{d.mean:+.1f} (n = 1)"
        else:
            diff = f"{d.mean:+.1f} ± {d.half_width:.1f}"
        p = "–" if not math.isfinite(d.p_value) else f"{d.p_value:.3g}"
        lines.append(f"| {c.condition} | {c.pairs} | {_fmt_pct(c.baseline_delivered / c.pairs)} "
                     f"| {_fmt_pct(c.variant_delivered / c.pairs)} | {d.n} | {diff} | {p} |")
    return "\n".join(lines)


# ------------------------------------------------------------------- plots
def stacked_traces(traces: list[dict[str, np.ndarray]], period_s: float = 1.0):
    """(time grid, distance (runs, T), speed (runs, T)).  A run that ended
    early (delivered) keeps its last distance and has speed 0 afterwards."""
    traces = [tr for tr in traces if tr is not None and len(tr["t"])]
    if not traces:
        return np.zeros(0), np.zeros((0, 0)), np.zeros((0, 0))
    t_end = max(float(tr["t"][-1]) for tr in traces)
    grid = np.arange(0.0, t_end + period_s / 2, period_s)
    dist = np.empty((len(traces), len(grid)))
    speed = np.zeros((len(traces), len(grid)))
    for i, tr in enumerate(traces):
        idx = np.clip(np.round(tr["t"] / period_s).astype(int), 0, len(grid) - 1)
        d = np.full(len(grid), np.nan)
        d[idx] = tr["distance_to_goal_m"]
        # hold the last known distance forward (and the first one backward)
        valid = np.isfinite(d)
        pos = np.where(valid, np.arange(len(d)), 0)
        np.maximum.accumulate(pos, out=pos)
        d = d[pos]
        first = np.flatnonzero(valid)[0]
        d[:first] = d[first]
        dist[i] = d
        speed[i, idx] = tr["object_speed_mps"]
    return grid, dist, speed


def plot_experiment(groups: dict[str, list[dict]], path: Path, title: str) -> Path | None:
    """Small multiples, one panel per condition: the object's distance to goal
    (mean and 95 % band over runs, left axis) and its speed (right axis); the
    other conditions' mean distances in light grey behind, so any panel
    compares with the rest.  Readable with a dozen conditions: every curve has
    its own panel and no legend covers data."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    stacked = {c: stacked_traces(tr) for c, tr in groups.items()}
    stacked = {c: v for c, v in stacked.items() if len(v[0])}
    if not stacked:
        return None
    n = len(stacked)
    ncols = min(4, n)
    nrows = math.ceil(n / ncols)
    fig = Figure(figsize=(3.1 * ncols + 0.6, 2.5 * nrows + 0.7), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, sharex=True, sharey=True, squeeze=False)
    means = {c: mean_ci_along(d)[0] for c, (g, d, v) in stacked.items()}
    grids = {c: g for c, (g, d, v) in stacked.items()}
    d_top = max(float(np.nanmax(d)) for _, d, _ in stacked.values()) * 1.05 or 1.0
    v_top = max(float(np.nanmax(v)) for _, _, v in stacked.values()) * 100.0 * 1.1 or 1.0
    D_COL, V_COL = "#1f4e9c", "#d9730d"
    twins = []
    for k, (cond, (grid, dist, speed)) in enumerate(stacked.items()):
        ax = axes[k // ncols][k % ncols]
        for other, m in means.items():
            if other != cond:
                ax.plot(grids[other], m, color="0.82", lw=0.8, zorder=1)
        m, h = mean_ci_along(dist)
        ok = np.isfinite(h)
        if ok.any():
            ax.fill_between(grid, np.where(ok, m - h, m), np.where(ok, m + h, m), color=D_COL, alpha=0.2, lw=0,
                            zorder=2)
        ax.plot(grid, m, color=D_COL, lw=1.6, zorder=3)
        tw = ax.twinx()
        twins.append(tw)
        vm, _ = mean_ci_along(speed * 100.0)
        tw.plot(grid, vm, color=V_COL, lw=0.9, alpha=0.9)
        tw.set_ylim(0, v_top)
        tw.tick_params(axis="y", labelsize=7, colors=V_COL)
        if k % ncols != ncols - 1 and k != n - 1:
            tw.set_yticklabels([])
        ax.set_title(f"{cond}  (n = {len(dist)})", fontsize=8.5)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        ax.set_ylim(0, d_top)
    for k in range(n, nrows * ncols):            # empty cells of the last row
        axes[k // ncols][k % ncols].set_visible(False)
    for r in range(nrows):
        axes[r][0].set_ylabel("distance to goal (m)", fontsize=8, color=D_COL)
    for c in range(ncols):
        axes[nrows - 1][c].set_xlabel("time (s)", fontsize=8)
    if twins:
        twins[min(ncols, n) - 1].set_ylabel("object speed (cm/s)", fontsize=8, color=V_COL)
    fig.suptitle(f"{title}: distance to goal (blue, mean and 95 % CI over runs), object speed (orange, mean); "
                 "grey: the other conditions", fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


# ------------------------------------------------------------------ report
def _plot_name(exp: str, vh: str) -> str:
    return f"{exp}.png" if vh == DEFAULT_HASH else f"{exp}-{vh}.png"


def _groups(rows: list[dict]) -> dict[tuple[str, str], list[dict]]:
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["experiment"], r["variant_hash"])].append(r)
    return groups


def _missing_traces(store: ResultStore, rows: list[dict]) -> int:
    """Rows whose recorded trace file is not there (e.g. a folder committed without traces/)."""
    return sum(1 for r in rows if r.get("trace") and not (store.dir / r["trace"]).is_file())


def unredrawable_plots(out_dir: Path | str) -> list[tuple[Path, int]]:
    """Existing plots of a results folder that cannot be redrawn as they are:
    (plot, number of runs whose trace is missing)."""
    store = ResultStore(out_dir)
    out = []
    for (exp, vh), rs in _groups(store.rows()).items():
        png = store.dir / _plot_name(exp, vh)
        n = _missing_traces(store, rs)
        if n and png.exists():
            out.append((png, n))
    return out


def write_report(out_dir: Path | str, plots: bool = True, kept: list[Path] | None = None) -> Path:
    """(Re)generate ``report.md`` (and the PNGs) from the results folder.

    A plot whose runs' traces are missing is never redrawn (it would lose
    data): the existing PNG is kept and linked, and appended to ``kept``.
    With ``plots=False`` existing PNGs are linked, none is drawn."""
    store = ResultStore(out_dir)
    rows = store.rows()
    groups = _groups(rows)
    settings_of: dict[str, dict] = {}
    for r in rows:
        settings_of.setdefault(r["variant_hash"], json.loads(r.get("variant") or "{}"))
    order = list(experiments())
    keys = sorted(groups, key=lambda k: (order.index(k[0]) if k[0] in order else len(order), k[0],
                                         k[1] != DEFAULT_HASH, k[1]))
    md = ["# Experiment results", "",
          f"{len(rows)} runs in `{store.runs_path.name}`; generated "
          f"{time.strftime('%Y-%m-%d %H:%M:%S')}.  Transport time: delivered runs only, "
          "mean ± 95 % CI (Student t); success rate with its Wilson 95 % interval; paper numbers from "
          "`grf_controller_spec.md` (\"Paper results\", 30 runs each, the e-puck run 10).", ""]
    tables: dict[tuple[str, str], list[ConditionStats]] = {}
    for exp, vh in keys:
        rs = groups[(exp, vh)]
        label = variant_label(settings_of[vh])
        st = condition_stats(rs, exp)
        tables[(exp, vh)] = st
        desc = experiments()[exp].description if exp in experiments() else ""
        md += [f"## {exp} — {label}", ""]
        if desc:
            md += [desc + (f" (variant `{vh}`)" if vh != DEFAULT_HASH else "") + ".", ""]
        max_times = sorted({r.get("max_time_s") for r in rs if r.get("max_time_s") is not None})
        if max_times:
            md += ["Time limit per run: " + ", ".join(f"{m:.0f} s" for m in max_times) + ".", ""]
        md += [stats_table(st), ""]
        name = _plot_name(exp, vh)
        if (not plots or _missing_traces(store, rs)) and (store.dir / name).exists():
            if plots and kept is not None:
                kept.append(store.dir / name)
            md += [f"![{exp}, {label}]({name})", ""]
        elif plots:
            by_cond = defaultdict(list)
            for r in sorted(rs, key=lambda r: int(r["run"])):
                by_cond[r["condition"]].append(store.trace(r))
            by_cond = {c: by_cond[c] for c in _ordered_conditions(exp, rs)}
            p = plot_experiment(by_cond, store.dir / name, f"{exp} ({label})")
            if p is not None:
                md += [f"![{exp}, {label}]({name})", ""]
    comps = store.comparisons()
    if comps:
        md += ["## Paired comparisons", "",
               "Default and variant on the same seeds; Δ over the runs delivered in both.", ""]
        for c in comps:
            exp = c["experiment"]
            base = groups.get((exp, c["baseline"]), [])
            var = groups.get((exp, c["variant"]), [])
            md += [f"### {exp}: {variant_label(c['variant_settings'])} vs "
                   f"{variant_label(c['baseline_settings'])}", ""]
            if not base or not var:
                md += ["(no paired runs recorded yet)", ""]
                continue
            md += [comparison_table(compare_rows(base, var, exp)), ""]
    path = store.dir / "report.md"
    store.dir.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(md).rstrip() + "\n")
    return path
