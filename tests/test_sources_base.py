"""PoseSource, BodyMap and PoseTracker."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from hil.model import BodyPose, Frame
from hil.sources.base import BodyMap, BodyMapError, ListSource, PoseTracker, PoseSource


def test_list_source_is_a_context_manager():
    frames = [Frame(0.1 * i, {"a": BodyPose(i, 0, 0)}, i) for i in range(3)]
    with ListSource(frames) as src:
        assert isinstance(src, PoseSource)
        assert [f.index for f in src] == [0, 1, 2]
    assert src.closed
    with pytest.raises(ValueError):
        iter(src)


def test_body_map_from_yaml_and_apply(tmp_path):
    p = tmp_path / "map.yaml"
    p.write_text("bodies:\n  device02: epuck1\n  device05: object\n  7: epuck2\n")
    bm = BodyMap.from_yaml(p)
    assert bm.role_of("device02") == "epuck1" and bm.role_of(7) == "epuck2"
    assert bm.robots == ["epuck1", "epuck2"] and "device05" in bm
    f = Frame(1.0, {"device02": BodyPose(1, 2, 0), "device05": BodyPose(0, 0, 1),
                    "7": BodyPose(3, 3, 3, False), "stray": BodyPose(9, 9, 9)}, 5)
    g = bm.apply(f)
    assert set(g.bodies) == {"epuck1", "object", "epuck2"}
    assert g.bodies["epuck2"].valid is False and g.t == 1.0 and g.index == 5
    assert BodyMap.from_yaml("device02: epuck1\n").as_dict() == {"device02": "epuck1"}
    assert BodyMap.from_dict({"a": "object"}).robots == []


@pytest.mark.parametrize("bad", [{"a": "r1", "b": "r1"}, {"a": ""}, {"a": 3}, {"bodies": [1, 2]}])
def test_body_map_rejects_bad_maps(bad):
    with pytest.raises(BodyMapError):
        BodyMap.from_dict(bad)


def test_body_map_bad_yaml_names_the_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("a: r1\nb: r1\n")
    with pytest.raises(BodyMapError, match="bad.yaml"):
        BodyMap.from_yaml(p)


def _frames(poses, dt=0.01, t0=0.0):
    return [Frame(t0 + i * dt, {"r": p}) for i, p in enumerate(poses)]


def test_tracker_velocity_constant_motion():
    tr = PoseTracker(stale_after_s=0.5, smoothing_s=0.0)
    for f in _frames([BodyPose(0.1 * i, -0.05 * i, 0.02 * i) for i in range(10)]):
        tr.update(f)
    v = tr.velocity("r")
    assert (v.vx, v.vy, v.yaw_rate) == pytest.approx((10.0, -5.0, 2.0))


def test_tracker_yaw_rate_across_the_wrap():
    tr = PoseTracker(smoothing_s=0.0)
    tr.update(Frame(0.0, {"r": BodyPose(0, 0, math.pi - 0.01)}))
    tr.update(Frame(0.1, {"r": BodyPose(0, 0, -math.pi + 0.01)}))
    assert tr.velocity("r").yaw_rate == pytest.approx(0.2)


def test_tracker_skips_invalid_and_nan_samples():
    tr = PoseTracker(smoothing_s=0.0)
    seq = [BodyPose(0.0, 0, 0), BodyPose(math.nan, math.nan, math.nan, False),
           BodyPose(5.0, 5, 5, False), BodyPose(math.nan, 0, 0, True), BodyPose(0.03, 0, 0)]
    tr.feed(_frames(seq))
    assert tr.velocity("r").vx == pytest.approx(0.75)  # 0.03 m over 0.04 s
    assert tr.pose("r") == BodyPose(0.03, 0, 0)


def test_tracker_restarts_after_a_long_gap_and_ignores_time_reversal():
    tr = PoseTracker(stale_after_s=0.2, smoothing_s=0.0)
    tr.update(Frame(0.0, {"r": BodyPose(0, 0, 0)}))
    tr.update(Frame(0.1, {"r": BodyPose(0.1, 0, 0)}))
    assert tr.velocity("r").vx == pytest.approx(1.0)
    tr.update(Frame(0.05, {"r": BodyPose(9, 9, 9)}))  # out of order: ignored
    assert tr.pose("r") == BodyPose(0.1, 0, 0)
    tr.update(Frame(1.0, {"r": BodyPose(5, 0, 0)}))   # 0.9 s gap > max_gap_s
    assert tr.velocity("r") is None
    tr.update(Frame(1.01, {"r": BodyPose(5.01, 0, 0)}))
    assert tr.velocity("r").vx == pytest.approx(1.0)


def test_tracker_smoothing_converges_and_rejects_outliers():
    rng = np.random.default_rng(0)
    tr = PoseTracker(smoothing_s=0.05, max_speed_mps=5.0)
    for i in range(200):
        x = 0.5 * i * 0.01 + rng.normal(0, 1e-4)
        if i == 100:
            x += 3.0  # a one-frame tracking glitch
        tr.update(Frame(i * 0.01, {"r": BodyPose(x, 0, 0)}))
    assert tr.velocity("r").vx == pytest.approx(0.5, abs=0.05)


def test_tracker_staleness_from_frame_times_only():
    tr = PoseTracker(stale_after_s=0.3, expected=["ghost"])
    tr.update(Frame(0.0, {"a": BodyPose(0, 0, 0), "b": BodyPose(0, 0, 0, False)}))
    assert tr.stale() == {"b", "ghost"}  # b never valid, ghost never seen
    tr.update(Frame(0.2, {"a": BodyPose(math.nan, 0, 0, False), "b": BodyPose(1, 1, 1)}))
    assert tr.stale() == {"ghost"}
    assert tr.stale(now=0.31) == {"a", "ghost"}
    assert tr.stale(now=0.5) == {"a", "ghost"}  # b last valid at 0.2: 0.3 old, not more
    assert tr.stale(now=0.51) == {"a", "b", "ghost"}
    assert tr.is_stale("a", 0.31) and not tr.is_stale("b", 0.31)


@given(st.lists(st.tuples(st.floats(0.001, 0.1), st.floats(-1, 1), st.floats(-1, 1),
                          st.floats(-3, 3), st.booleans()), min_size=2, max_size=40))
def test_tracker_never_produces_non_finite_velocity(samples):
    tr = PoseTracker(smoothing_s=0.02)
    t = 0.0
    for dt, vx, vy, w, valid in samples:
        t += dt
        tr.update(Frame(t, {"r": BodyPose(vx * t, vy * t, w * t, valid)}))
    v = tr.velocity("r")
    if v is not None:
        assert all(math.isfinite(c) for c in (v.vx, v.vy, v.yaw_rate))
