"""hil experiment: seeds, --set parsing, statistics, backends give the same
results, an interrupted sweep resumes, the report and the comparison."""
from __future__ import annotations

import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from hil.cli import main as hil_main
from hil.experiments import backends, report, runner, spec
from hil.experiments.stats import mean_ci, mean_ci_along, paired_difference, wilson_interval
from hil.trial import TickMetrics

# Tiny sweep used throughout: the real-robot scenario, 20 simulated seconds.
EXP = "real-robot"
RUNS = 4
TINY = ["max_time_s=20"]
VOLATILE = {"wall_time_s", "pid", "host"}


def stable(rows):
    return sorted((json.dumps({k: v for k, v in r.items() if k not in VOLATILE}, sort_keys=True)
                   for r in rows))


def tiny_jobs(runs=RUNS, extra=()):
    return runner.plan_jobs(EXP, runs, spec.parse_settings(TINY + list(extra)))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The tiny sweep, uninterrupted, in this process (workers = 1)."""
    out = tmp_path_factory.mktemp("reference")
    o = runner.run_sweep(tiny_jobs(), out, backends.LocalBackend(1), progress=False)
    assert o.completed == RUNS and not o.errors
    return out, runner.ResultStore(out).rows()


# ------------------------------------------------------------------ seeds
def test_seed_derivation_is_stable_and_distinct():
    assert spec.derive_seed("real-robot", "real-robot", 0) == 1488025731
    assert spec.derive_seed("real-robot", "real-robot", 1) == 2392136780
    seeds = {spec.derive_seed(e.name, c, r) for e in spec.experiments().values()
             for c in e.conditions for r in range(30)}
    n = sum(len(e.conditions) for e in spec.experiments().values()) * 30
    assert len(seeds) == n and all(0 <= s < 2 ** 32 for s in seeds)


def test_seeds_do_not_depend_on_the_variant():
    a = runner.plan_jobs("scalability", 3)
    b = runner.plan_jobs("scalability", 3, spec.parse_settings(["saturation=euclidean"]))
    assert [j.seed for j in a] == [j.seed for j in b]
    assert {j.variant for j in a} != {j.variant for j in b}
    assert len({(j.condition, j.run) for j in a}) == 12


def test_experiments_and_conditions():
    exps = spec.experiments()
    assert list(exps) == ["scalability", "adaptability", "robustness", "waypoints", "real-robot"]
    assert len(exps["robustness"].conditions) == 12
    assert exps["adaptability"].conditions == ("adaptability-ideal", "adaptability-failures",
                                               "adaptability-goal-change")
    with pytest.raises(spec.ExperimentError, match="no condition"):
        runner.plan_jobs("scalability", 1, conditions=["real-robot"])


def test_cli_list(capsys):
    assert hil_main(["experiment", "--list"]) == 0
    out = capsys.readouterr().out
    assert "scalability" in out and "    robustness-triangle-2size-2mass" in out


# ---------------------------------------------------------------- --set
def test_parse_settings_types_and_sections():
    s = spec.parse_settings(["saturation=euclidean", "horizon_s=0.4", "n_proposals=30",
                             "traction_force_n=1.2", "neighbour_velocities=estimated",
                             "max_time_s=600", "trial.stop_on_delivery=false", "plant.solver_iterations=5"])
    assert s == {"controller": {"saturation": "euclidean", "horizon_s": 0.4, "n_proposals": 30},
                 "plant": {"traction_force_n": 1.2, "solver_iterations": 5},
                 "trial": {"neighbour_velocities": "estimated", "max_time_s": 600.0,
                           "stop_on_delivery": False}}
    assert isinstance(s["controller"]["horizon_s"], float)
    assert spec.parse_settings(["max_time_s=none"]) == {"trial": {"max_time_s": None}}
    # the hash is the variant's, whatever the order of the settings
    assert spec.variant_hash(spec.parse_settings(["horizon_s=0.4", "saturation=euclidean"])) == \
        spec.variant_hash(spec.parse_settings(["saturation=euclidean", "horizon_s=0.4"]))
    assert spec.variant_hash({}) != spec.variant_hash(spec.parse_settings(["horizon_s=0.5"]))


@pytest.mark.parametrize("item, message", [
    ("bogus=1", "unknown key 'bogus'"),
    ("horizon_s=fast", "--set horizon_s: expected a number"),
    ("horizon_s=nan", "--set horizon_s: expected a finite number"),
    ("n_proposals=2.5", "--set n_proposals: expected an integer"),
    ("saturation=l2", "--set saturation: must be one of linf, euclidean"),
    ("neighbour_velocities=psychic", "--set neighbour_velocities: must be one of"),
    ("horizon_s=-1", "--set horizon_s: must be in (0, 10], got -1.0"),
    ("stop_on_delivery=maybe", "--set stop_on_delivery: expected true or false"),
    ("trial.seed=3", "unknown key 'seed' in trial"),
    ("physics.dt=1", "unknown section 'physics'"),
    ("horizon_s", "expected key=value"),
])
def test_parse_settings_errors_name_the_key(item, message):
    with pytest.raises(spec.ExperimentError, match=__import__("re").escape(message)):
        spec.parse_settings([item])


def test_cli_set_error_exits_2(capsys, tmp_path):
    rc = hil_main(["experiment", EXP, "--out", str(tmp_path), "--set", "traction_force_n=strong"])
    assert rc == 2
    assert "traction_force_n" in capsys.readouterr().err
    assert not (tmp_path / "runs.jsonl").exists()


# ----------------------------------------------------------------- stats
def test_mean_ci_matches_scipy():
    x = [829.0, 760.5, 901.2, 845.0, 790.3, 880.1, 812.7]
    ci = mean_ci(x)
    lo, hi = stats.t.interval(0.95, len(x) - 1, loc=np.mean(x), scale=stats.sem(x))
    assert ci.n == 7 and ci.mean == pytest.approx(np.mean(x))
    assert ci.low == pytest.approx(lo) and ci.high == pytest.approx(hi)
    # known numbers: mean 3, sd 1 (n = 3): half-width t(0.975, 2) / sqrt(3) = 2.4841
    assert mean_ci([2.0, 3.0, 4.0]).half_width == pytest.approx(2.48413771, rel=1e-7)
    assert mean_ci([None, 5.0]).n == 1 and math.isnan(mean_ci([5.0]).half_width)
    assert mean_ci([]).n == 0
    m, h = mean_ci_along(np.array([[1.0, 2.0], [3.0, 2.0], [5.0, 2.0]]))
    assert m.tolist() == [3.0, 2.0]
    assert h[0] == pytest.approx(stats.t.ppf(0.975, 2) * 2 / math.sqrt(3)) and h[1] == 0


def test_paired_difference_matches_scipy():
    a = [448.0, 460.0, 439.0, 470.0, 455.0, None]
    b = [430.0, 452.0, 441.0, 449.0, 440.0, 400.0]
    d = paired_difference(a, b)
    diff = np.array(b[:5]) - np.array(a[:5])
    lo, hi = stats.t.interval(0.95, 4, loc=diff.mean(), scale=stats.sem(diff))
    assert d.n == 5 and d.mean == pytest.approx(diff.mean())
    assert d.mean - d.half_width == pytest.approx(lo) and d.mean + d.half_width == pytest.approx(hi)
    assert d.p_value == pytest.approx(stats.ttest_rel(b[:5], a[:5]).pvalue)


def test_wilson_interval():
    lo, hi = wilson_interval(30, 30)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.8865, abs=1e-4)
    lo, hi = wilson_interval(0, 3)
    assert lo == 0.0 and hi == pytest.approx(0.5615, abs=1e-4)


def test_downsample_ticks_to_1hz():
    ticks = [TickMetrics(round(0.1 * i, 1), 1.0 - 0.01 * i, 0.02, i % 2, 1, i // 15) for i in range(25)]
    tr = runner.downsample_ticks(ticks)
    assert tr["t"].tolist() == [0.0, 1.0, 2.0]
    assert tr["distance_to_goal_m"][0] == pytest.approx(1.0 - 0.01 * 4.5)
    assert tr["goal_index"].tolist() == [0, 1, 1]
    assert tr["robots_in_contact"][2] == pytest.approx(np.mean([i % 2 for i in range(20, 25)]))


# ------------------------------------------------------------- results
def test_store_survives_a_torn_line(tmp_path):
    st = runner.ResultStore(tmp_path)
    row = {"experiment": "x", "condition": "c", "run": 0, "variant_hash": "h", "delivered": True}
    st.append(row, None)
    with open(st.runs_path, "a") as f:
        f.write('{"experiment": "x", "condition": "c", "ru')   # killed mid-write
    assert len(st.rows()) == 1
    st.append(dict(row, run=1), None)
    st.append(dict(row, run=1, delivered=False), None)            # duplicate key: first wins
    rows = st.rows()
    assert [r["run"] for r in rows] == [0, 1] and rows[1]["delivered"] is True


# ------------------------------------------------------------- backends
def test_workers_1_and_2_give_the_same_results(reference, tmp_path):
    ref_dir, ref_rows = reference
    o = runner.run_sweep(tiny_jobs(), tmp_path, backends.LocalBackend(2), progress=False)
    assert o.completed == RUNS
    rows = runner.ResultStore(tmp_path).rows()
    assert stable(rows) == stable(ref_rows)
    assert len({r["pid"] for r in rows}) >= 1
    for r in ref_rows:   # the traces too
        a, b = runner.ResultStore(ref_dir).trace(r), runner.ResultStore(tmp_path).trace(r)
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    # a second sweep has nothing left to run
    o = runner.run_sweep(tiny_jobs(), tmp_path, backends.LocalBackend(2), progress=False)
    assert (o.skipped, o.completed) == (RUNS, 0)


def test_other_settings_are_not_skipped(reference, tmp_path):
    ref_dir, _ = reference
    jobs = runner.plan_jobs(EXP, 1, spec.parse_settings(["max_time_s=5"]))
    o = runner.run_sweep(jobs, ref_dir, backends.SerialBackend(), progress=False)
    assert (o.skipped, o.completed) == (0, 1)


@pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                    reason="ray is not installed (pip install 'grf-hil[ray]'); the Ray backend is optional")
def test_ray_backend_gives_the_same_results(reference, tmp_path):
    _, ref_rows = reference
    b = backends.RayBackend("local", num_cpus=2)
    o = runner.run_sweep(tiny_jobs(), tmp_path, b, progress=False)
    assert o.completed == RUNS and not o.errors
    assert stable(runner.ResultStore(tmp_path).rows()) == stable(ref_rows)
    assert os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") == "0"   # loopback-only instance


# ------------------------------------------------------------- interrupt
def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _start_sweep(out: Path, runs: int) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "hil.cli", "experiment", EXP, "--runs", str(runs), "--workers", "2",
           "--out", str(out), "--quiet", "--no-report", "--set", *TINY]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _wait_for_rows(out: Path, proc: subprocess.Popen, n: int = 1, timeout_s: float = 40.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        p = out / "runs.jsonl"
        if p.exists() and p.read_text().count("\n") >= n:
            return
        if proc.poll() is not None:
            pytest.fail(f"sweep ended early: {proc.stderr.read()}")
        time.sleep(0.02)
    pytest.fail("no row written in time")


@pytest.mark.parametrize("how", ["sigint", "sigkill"])
def test_interrupted_sweep_resumes_to_the_same_table(reference, tmp_path, how):
    _, ref_rows = reference
    proc = _start_sweep(tmp_path, RUNS)
    try:
        _wait_for_rows(tmp_path, proc)
        workers = _children(proc.pid)
        if how == "sigint":   # Ctrl-C at a terminal: the whole process group
            os.killpg(proc.pid, signal.SIGINT)
            _, err = proc.communicate(timeout=20)
            if proc.returncode == 0:
                pytest.skip("the sweep finished before the interrupt arrived")
            assert proc.returncode == 130, err
            assert "interrupted" in err and "Traceback" not in err
        else:
            proc.send_signal(signal.SIGKILL)
            proc.communicate(timeout=20)
        deadline = time.monotonic() + 10
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(w) for w in workers), "worker processes left running"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    kept = runner.ResultStore(tmp_path).rows()
    assert 1 <= len(kept) <= RUNS
    assert stable(kept) == sorted(set(stable(kept)) & set(stable(ref_rows)))
    # resume (the CLI, in-process): only the missing runs are run
    assert hil_main(["experiment", EXP, "--runs", str(RUNS), "--workers", "1", "--out", str(tmp_path),
                     "--quiet", "--no-report", "--set", *TINY]) == 0
    rows = runner.ResultStore(tmp_path).rows()
    assert len(rows) == RUNS and stable(rows) == stable(ref_rows)
    vh = spec.variant_hash(spec.parse_settings(TINY))
    ref = [r for r in ref_rows if r["variant_hash"] == vh]
    assert report.stats_table(report.condition_stats(rows, EXP), timing=False) == \
        report.stats_table(report.condition_stats(ref, EXP), timing=False)


# ----------------------------------------------------------------- report
def _synthetic(tmp_path, times, vh="000000000000", variant="{}", delivered=None):
    st = runner.ResultStore(tmp_path)
    for i, tt in enumerate(times):
        n = int(tt) + 1
        trace = {"t": np.arange(n, dtype=float),
                 "distance_to_goal_m": np.linspace(1.1, 0.09, n).astype(np.float32),
                 "object_speed_mps": np.full(n, 0.01, np.float32),
                 "robots_in_contact": np.ones(n, np.float32), "robots_pushing": np.ones(n, np.float32),
                 "goal_index": np.zeros(n, np.int16)}
        ok = True if delivered is None else delivered[i]
        st.append({"experiment": EXP, "condition": EXP, "run": i, "seed": i, "variant_hash": vh,
                   "variant": variant, "delivered": ok, "transport_time_s": tt if ok else None,
                   "time_to_first_contact_s": 5.0, "sim_time_s": tt, "wall_time_s": 1.0,
                   "ended_by": "delivered", "max_time_s": 900.0}, trace)
    return st


def test_report_table_plot_and_comparison(tmp_path):
    base = [440.0, 452.0, 447.0, 455.0]
    _synthetic(tmp_path, base, vh=spec.variant_hash({}))
    var = {"controller": {"saturation": "euclidean"}}
    _synthetic(tmp_path, [430.0, 446.0, 441.0, 300.0], vh=spec.variant_hash(var),
               variant=spec.canonical(var), delivered=[True, True, True, False])
    runner.ResultStore(tmp_path).add_comparison(EXP, {}, var)
    assert hil_main(["experiment", "report", str(tmp_path)]) == 0
    md = (tmp_path / "report.md").read_text()
    ci = mean_ci(base)
    assert f"| {EXP} | 4 | 4 | 100 % " in md
    assert f"{ci.mean:.0f} ± {ci.half_width:.0f}" in md and "448 ± 8" in md
    assert "## real-robot — saturation=euclidean" in md and "| 4 | 3 | 75 % " in md
    d = paired_difference(base[:3], [430.0, 446.0, 441.0])
    assert f"{d.mean:+.1f} ± {d.half_width:.1f}" in md
    assert "| 100 % | 75 % | 3 |" in md
    png = tmp_path / f"{EXP}.png"
    assert png.exists() and png.read_bytes()[:4] == b"\x89PNG"
    assert f"![{EXP}, default]({EXP}.png)" in md


def test_stacked_traces_hold_distance_and_zero_speed_after_the_end():
    a = {"t": np.array([0.0, 1.0, 2.0]), "distance_to_goal_m": np.array([1.0, 0.5, 0.1]),
         "object_speed_mps": np.array([0.0, 0.1, 0.1])}
    b = {"t": np.arange(5.0), "distance_to_goal_m": np.ones(5), "object_speed_mps": np.ones(5)}
    grid, dist, speed = report.stacked_traces([a, b])
    assert grid.tolist() == [0, 1, 2, 3, 4]
    assert dist[0].tolist() == [1.0, 0.5, 0.1, 0.1, 0.1]
    assert speed[0].tolist() == [0.0, 0.1, 0.1, 0.0, 0.0]


def test_cli_compare_runs_both_on_the_same_seeds(tmp_path, capsys):
    rc = hil_main(["experiment", "compare", EXP, "--runs", "2", "--workers", "1", "--out", str(tmp_path),
                   "--quiet", "--set", "max_time_s=8", "--variant", "saturation=euclidean"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "saturation=euclidean" in out and "| real-robot | 2 |" in out
    rows = runner.ResultStore(tmp_path).rows()
    assert len(rows) == 4
    by_variant = {}
    for r in rows:
        by_variant.setdefault(r["variant_hash"], []).append(r["seed"])
    assert len(by_variant) == 2
    s1, s2 = by_variant.values()
    assert sorted(s1) == sorted(s2)
    assert "## Paired comparisons" in (tmp_path / "report.md").read_text()
    capsys.readouterr()
    assert hil_main(["experiment", "compare", EXP, "--out", str(tmp_path),
                     "--variant", "saturation=linf"]) == 2      # the default's own value
    assert "changes nothing" in capsys.readouterr().err
    assert len(runner.ResultStore(tmp_path).rows()) == 4
