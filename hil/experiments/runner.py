"""One run of a sweep (the worker's job), the results folder (one JSONL row per
run, one compressed trace per run) and the sweep that ties them together.

The results folder (``--out``)::

    runs.jsonl                    one row per finished run, appended and fsynced as it finishes
    traces/<condition>/<variant>-run<NNN>.npz   per-tick metrics downsampled to 1 Hz
    comparisons.json              the variants ``compare`` paired against the default
    report.md, *.png              written by :mod:`hil.experiments.report`

A row is keyed by (experiment, condition, run, variant hash); a sweep skips
the keys already in ``runs.jsonl``, so an interrupted sweep resumes where it
stopped.  Rows are written by the driving process only, as results arrive.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from .spec import Experiment, canonical, derive_seed, get_experiment, variant_hash

RUNS_FILE = "runs.jsonl"
TRACE_FIELDS = ("distance_to_goal_m", "object_speed_mps", "robots_in_contact", "robots_pushing",
                "goal_index")


@dataclass(frozen=True)
class Job:
    experiment: str
    condition: str
    run: int
    seed: int
    settings: dict = field(default_factory=dict, hash=False)   # {section: {key: value}}
    variant: str = ""                                           # variant hash

    @property
    def key(self) -> tuple[str, str, int, str]:
        return (self.experiment, self.condition, self.run, self.variant)


def downsample_ticks(ticks, period_s: float = 1.0) -> dict[str, np.ndarray]:
    """Per-tick metrics -> one sample per ``period_s``: the mean of the ticks
    in [k, k + 1) * period_s, stamped k * period_s (``goal_index``: the max)."""
    if not ticks:
        return {"t": np.zeros(0)} | {f: np.zeros(0) for f in TRACE_FIELDS}
    t = np.array([m.t for m in ticks], float)
    b = np.floor(t / period_s + 1e-9).astype(int)
    bins, inv = np.unique(b, return_inverse=True)
    counts = np.bincount(inv).astype(float)
    out = {"t": bins * period_s}
    for f in TRACE_FIELDS:
        v = np.array([getattr(m, f) for m in ticks], float)
        if f == "goal_index":
            agg = np.full(len(bins), -np.inf)
            np.maximum.at(agg, inv, v)
            out[f] = agg.astype(np.int16)
        else:
            out[f] = (np.bincount(inv, weights=v) / counts).astype(np.float32)
    return out


def run_job(job: Job) -> tuple[dict, dict[str, np.ndarray] | None, str | None]:
    """Run one trial (in a worker).  Returns (row, 1 Hz trace, error)."""
    from sim_fallback.plant import PlantSettings

    from ..fallback import run_fallback_trial
    from ..scenarios import get_scenario
    from ..trial import TrialOptions

    base = {"experiment": job.experiment, "condition": job.condition, "run": job.run,
            "seed": job.seed, "variant_hash": job.variant}
    try:
        scn = get_scenario(job.condition)
        s = job.settings
        if s.get("controller"):
            scn = dataclasses.replace(scn, params=scn.params.with_(**s["controller"]))
        settings = PlantSettings(**s.get("plant", {}))
        opts = TrialOptions(seed=job.seed, **s.get("trial", {}))
        result = run_fallback_trial(scn, opts, settings=settings)
    except KeyboardInterrupt:
        raise
    except Exception as e:  # reported by the sweep, never written as a row
        return base, None, f"{type(e).__name__}: {e}"
    summary = result.summary()
    row = dict(base)
    row.update({
        "variant": canonical(job.settings),
        "delivered": bool(summary["delivered"]),
        "transport_time_s": summary["transport_time_s"],
        "time_to_first_contact_s": summary["time_to_first_contact_s"],
        "sim_time_s": summary["sim_time_s"],
        "wall_time_s": round(summary["wall_time_s"], 4),
        "ended_by": summary["ended_by"],
        "final_distance_m": _finite_or_none(summary["final_distance_m"]),
        "robots": summary["robots"],
        "waypoints_reached_s": summary["waypoints_reached_s"],
        "failed_robots": summary["failed_robots"],
        "goal_changed_at_s": summary["goal_changed_at_s"],
        "max_time_s": opts.max_time_s if opts.max_time_s is not None else scn.max_time_s,
        "host": socket.gethostname(),
        "pid": os.getpid(),
    })
    return row, downsample_ticks(result.ticks), None


def _finite_or_none(x):
    x = float(x)
    return x if np.isfinite(x) else None


# ------------------------------------------------------------ results store
class ResultStore:
    """``runs.jsonl`` and the traces in one results folder."""

    def __init__(self, out_dir: Path | str):
        self.dir = Path(out_dir)
        self.runs_path = self.dir / RUNS_FILE

    # rows
    def rows(self) -> list[dict]:
        """Every complete row (a torn last line from a killed sweep is ignored;
        a key recorded twice keeps its first row)."""
        if not self.runs_path.exists():
            return []
        out, seen = [], set()
        for line in self.runs_path.read_text().splitlines():
            line = line.strip()
            if not line:
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            k = row_key(row)
            if k in seen:
                continue
            seen.add(k)
            out.append(row)
        return out

    def done_keys(self) -> set[tuple]:
        return {row_key(r) for r in self.rows()}

    def append(self, row: dict, trace: dict[str, np.ndarray] | None) -> None:
        """Write the trace (atomically), then the row (one fsynced line)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        if trace is not None:
            rel = self.trace_relpath(row)
            path = self.dir / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            buf = io.BytesIO()
            np.savez_compressed(buf, **trace)
            tmp = path.with_suffix(".npz.tmp")
            tmp.write_bytes(buf.getvalue())
            os.replace(tmp, path)
            row = dict(row, trace=str(rel))
        line = json.dumps(row, sort_keys=True, allow_nan=False) + "\n"
        with open(self.runs_path, "a+b") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() > 0:   # after a torn line (killed mid-write), start a fresh one
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":
                    f.write(b"\n")
            f.write(line.encode())
            f.flush()
            os.fsync(f.fileno())

    @staticmethod
    def trace_relpath(row: dict) -> Path:
        return Path("traces") / row["condition"] / f"{row['variant_hash']}-run{int(row['run']):03d}.npz"

    def trace(self, row: dict) -> dict[str, np.ndarray] | None:
        rel = row.get("trace")
        if not rel or not (self.dir / rel).exists():
            return None
        with np.load(self.dir / rel) as z:
            return {k: z[k] for k in z.files}

    # comparisons
    def comparisons(self) -> list[dict]:
        p = self.dir / "comparisons.json"
        return json.loads(p.read_text()) if p.exists() else []

    def add_comparison(self, experiment: str, baseline: dict, variant: dict) -> None:
        entry = {"experiment": experiment, "baseline": variant_hash(baseline),
                 "baseline_settings": baseline, "variant": variant_hash(variant),
                 "variant_settings": variant}
        comps = [c for c in self.comparisons()
                 if (c["experiment"], c["baseline"], c["variant"]) !=
                 (experiment, entry["baseline"], entry["variant"])]
        comps.append(entry)
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self.dir / "comparisons.json.tmp"
        tmp.write_text(json.dumps(comps, indent=2) + "\n")
        os.replace(tmp, self.dir / "comparisons.json")


def row_key(row: dict) -> tuple[str, str, int, str]:
    return (row["experiment"], row["condition"], int(row["run"]), row["variant_hash"])


# -------------------------------------------------------------------- sweep
def plan_jobs(experiment: Experiment | str, runs: int, settings: dict | None = None,
              conditions: Iterable[str] | None = None) -> list[Job]:
    """Every (condition, run) job of an experiment, run-major so that an
    interrupted sweep has results for every condition."""
    exp = get_experiment(experiment) if isinstance(experiment, str) else experiment
    settings = settings or {}
    conds = list(exp.conditions)
    if conditions:
        wanted = list(conditions)
        bad = [c for c in wanted if c not in conds]
        if bad:
            from .spec import ExperimentError
            raise ExperimentError(f"experiment {exp.name!r} has no condition {bad[0]!r}; "
                                  f"its conditions: {', '.join(conds)}")
        conds = [c for c in conds if c in wanted]
    vh = variant_hash(settings)
    return [Job(exp.name, c, r, derive_seed(exp.name, c, r), settings, vh)
            for r in range(runs) for c in conds]


@dataclass
class SweepOutcome:
    planned: int
    skipped: int
    completed: int
    errors: list[tuple[Job, str]]
    interrupted: bool = False
    wall_time_s: float = 0.0


def run_sweep(jobs: list[Job], out_dir: Path | str, backend=None, progress: bool = True,
              desc: str = "runs") -> SweepOutcome:
    """Run the jobs not yet recorded in ``out_dir`` on ``backend`` (default: a
    local process pool on every core), writing each row as it arrives.
    Ctrl-C (KeyboardInterrupt) stops the workers; the rows written stay."""
    from .backends import LocalBackend

    store = ResultStore(out_dir)
    done = store.done_keys()
    todo = [j for j in jobs if j.key not in done]
    outcome = SweepOutcome(len(jobs), len(jobs) - len(todo), 0, [])
    backend = backend or LocalBackend()
    bar = None
    if progress:
        import sys

        from ..progress import progress_bar
        bar = progress_bar(total=len(jobs), initial=outcome.skipped, desc=desc, unit="run", file=sys.stderr,
                   dynamic_ncols=True)
    delivered = 0
    t0 = time.perf_counter()
    stack = contextlib.ExitStack()
    try:
        if todo:
            results = backend.run(run_job, todo)
            stack.callback(getattr(results, "close", lambda: None))
            for job, (row, trace, err) in results:
                if err is not None:
                    outcome.errors.append((job, err))
                else:
                    store.append(row, trace)
                    outcome.completed += 1
                    delivered += bool(row["delivered"])
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(f"delivered {delivered}/{outcome.completed}"
                                        + (f", errors {len(outcome.errors)}" if outcome.errors else ""))
    except KeyboardInterrupt:
        outcome.interrupted = True
    finally:
        try:
            stack.close()      # stops the backend's workers (also on Ctrl-C)
        except KeyboardInterrupt:
            outcome.interrupted = True
        if bar is not None:
            bar.close()
        outcome.wall_time_s = time.perf_counter() - t0
    return outcome


def iter_rows(out_dir: Path | str, experiment: str | None = None,
              variant: str | None = None) -> Iterator[dict]:
    for r in ResultStore(out_dir).rows():
        if experiment is not None and r["experiment"] != experiment:
            continue
        if variant is not None and r["variant_hash"] != variant:
            continue
        yield r
