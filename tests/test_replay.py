"""Trial poses written as Motive CSV, and replayed through the stack."""
import subprocess
import sys

import numpy as np
import pytest

from hil.fallback import run_fallback_trial
from hil.builder import replay
from hil.replay import ReplayError
from hil.scenarios import get_scenario
from hil.sources.motive_csv import MotiveCsvSource, read_motive_metadata
from shared_data import MOTIVE_TESTDATA
from hil.trial import TrialOptions


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("trial")
    scn = get_scenario("real-robot")
    res = run_fallback_trial(scn, TrialOptions(seed=5, max_time_s=30, poses_csv=d / "poses.csv"))
    return d / "poses.csv", res


def test_trial_poses_written_as_motive_csv(recorded):
    path, res = recorded
    meta = read_motive_metadata(path)
    assert meta.format_version == "1.23"
    assert list(meta.rigid_bodies) == ["r0", "r1", "r2", "r3", "r4", "object"]
    frames = list(MotiveCsvSource(path))
    assert len(frames) == len(res.ticks)
    assert frames[-1].t == pytest.approx(res.sim_time_s)


def test_open_loop_replay_reproduces_chosen_velocities(recorded):
    path, res = recorded
    rep = replay(path, get_scenario("real-robot"), options=TrialOptions(seed=5))
    assert rep.ended_by == "source_ended"
    a = np.array(res.chosen_velocities)
    b = np.array(rep.chosen_velocities)
    assert a.shape == b.shape and np.abs(a).max() > 0.01
    np.testing.assert_allclose(b, a, atol=1e-9)


def test_open_loop_replay_with_another_seed_differs(recorded):
    path, res = recorded
    rep = replay(path, get_scenario("real-robot"), options=TrialOptions(seed=6))
    assert not np.allclose(np.array(rep.chosen_velocities), np.array(res.chosen_velocities))


def test_closed_loop_replay_runs_from_first_frame(recorded, tmp_path):
    path, res = recorded
    opts = TrialOptions(seed=5, max_time_s=20, poses_csv=tmp_path / "closed.csv")
    rep = replay(path, get_scenario("real-robot"), options=opts, closed_loop=True)
    assert rep.ended_by in ("timeout", "delivered") and rep.sim_time_s > 5
    first_recorded = next(iter(MotiveCsvSource(path)))
    first_closed = next(iter(MotiveCsvSource(tmp_path / "closed.csv")))
    for name, b in first_recorded.bodies.items():
        c = first_closed.bodies[name]
        assert abs(c.x - b.x) < 1e-6 and abs(c.y - b.y) < 1e-6, name
    again = replay(path, get_scenario("real-robot"), options=TrialOptions(seed=5, max_time_s=20),
                   closed_loop=True)
    s1, s2 = rep.summary(), again.summary()
    s1.pop("wall_time_s"), s2.pop("wall_time_s")
    assert s1 == s2                      # deterministic for the same recording and seed


def test_replay_of_real_motive_export_needs_a_map(tmp_path):
    real = MOTIVE_TESTDATA / "motive_1_23_movement_data.csv"
    if not real.exists():
        pytest.skip(f"real Motive exports not present ({real.parent}); they are read from shared/, never copied")
    with pytest.raises(ReplayError, match="no body named 'object'"):
        replay(real, get_scenario("real-robot"))


def test_cli_replay_bad_file_is_clear_error(tmp_path):
    p = subprocess.run([sys.executable, "-m", "hil.cli", "replay", str(tmp_path / "nope.csv")],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "no such file" in p.stderr


def test_open_loop_replay_reads_a_fast_take_at_the_tick_rate(recorded, tmp_path):
    """A 100 Hz recording is resampled to the 10 Hz loop, not read frame by frame."""
    from hil.model import Frame
    from hil.sources.motive_csv import MotiveCsvWriter
    path, res = recorded
    slow = list(MotiveCsvSource(path))[:50]          # 5 s at 10 Hz
    fast = tmp_path / "fast.csv"
    names = ["r0", "r1", "r2", "r3", "r4", "object"]
    with MotiveCsvWriter(fast, names, frame_rate_hz=100.0, decimals=9) as w:
        for k in range(len(slow) - 1):
            for j in range(10):                      # 10 copies per tick, 10 ms apart
                f = slow[k]
                w.write_frame(Frame(round(f.t + 0.01 * j, 6), f.bodies))
    rep = replay(fast, get_scenario("real-robot"), options=TrialOptions(seed=5))
    # 49 recorded ticks (4.89 s of frames) -> ticks at 0.0 .. 4.9 s: the last holds frame 48
    assert len(rep.ticks) == len(slow)
    np.testing.assert_allclose(np.array(rep.chosen_velocities)[:len(slow) - 1],
                               np.array(res.chosen_velocities)[:len(slow) - 1], atol=1e-9)
