"""A hardware trial through `hil serve` on the lab twin (mixed protocols,
`realistic` radio) where one robot's link really drops for 2 s: exactly one
link_lost and one link_restored, for that robot only, a stop is the first
thing it hears after the link is back, every tick is recorded."""
from __future__ import annotations

import socket
import time

import pytest

from hil import epuck_codec as C
from sim_fallback.lab_sim import LabSim, default_world
from test_server_util import Server, free_port, trial_state, wait_ended, wait_for

PROTOCOLS = ("epuck1-text", "epuck1-binary", "epuck2", "epuck2-wifi")


def is_stop(c) -> bool:
    if isinstance(c, C.Stop):
        return True
    if isinstance(c, C.SetSpeed):
        return (c.left, c.right) == (0, 0)
    acts = getattr(c, "actuators", None)
    return acts is not None and (acts.left, acts.right) == (0, 0)


def is_drive(c) -> bool:
    return isinstance(c, (C.SetSpeed, C.Stop)) or getattr(c, "actuators", None) is not None


@pytest.mark.parametrize("dropped", ["e2", "e4"])          # e-puck1 binary on a pty, e-puck2 WiFi
def test_one_link_dropped_for_two_seconds(tmp_path, dropped):
    pose_port = free_port(socket.SOCK_DGRAM)
    world = default_world(4, pose_port)
    for i, r in enumerate(world["robots"]):
        r["protocol"] = PROTOCOLS[i]
    world["radio"] = "realistic"
    world["wifi_port"] = 0
    sim = LabSim(world).start()
    try:
        with Server(tmp_path / "data", sim.lab_config(pose_port=pose_port)) as srv:
            c = srv.client()
            tid = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True}).json()["id"]
            wait_for(lambda: trial_state(c, tid)["ticks"] > 20, 20, what="20 ticks")
            rb = sim.robots[dropped]
            rb.drop_link()
            time.sleep(2.0)
            t_restore = time.monotonic()
            rb.restore_link()
            wait_for(lambda: any(e["text"].startswith("link_restored") for e in
                                 c.get(f"/trials/{tid}/events").json()), 10, what="link_restored")
            time.sleep(1.0)
            assert c.post(f"/trials/{tid}/stop").status_code == 200
            wait_ended(c, tid, 20)
            events = [e for e in c.get(f"/trials/{tid}/events").json()]
            rows = c.get(f"/trials/{tid}/metrics", params={"limit": 100000}).json()
    finally:
        sim.close()
    texts = [e["text"] for e in events]
    lost = [t for t in texts if t.startswith("link_lost")]
    restored = [t for t in texts if t.startswith("link_restored")]
    assert lost == [f"link_lost: {dropped}"] and restored == [f"link_restored: {dropped}"], texts
    held = [t for t in texts if t.startswith("held")]
    assert f"held: {dropped} (link lost)" in held
    t_lost = next(e["t"] for e in events if e["text"].startswith("link_lost"))
    t_back = next(e["t"] for e in events if e["text"].startswith("link_restored"))
    print(f"{dropped}: link_lost at t={t_lost:.2f} s, link_restored at t={t_back:.2f} s "
          f"({t_back - t_lost:.2f} s later; dropped for 2.0 s)")
    assert 1.5 <= t_back - t_lost <= 5.0
    # the first command the robot heard after its link came back is a stop
    after = [cmd for t, cmd in rb.history if t >= t_restore and is_drive(cmd)]
    assert after and is_stop(after[0]), after[:3]
    # every tick recorded: contiguous tick numbers, one row per 0.1 s (deadline clock)
    ticks = [r["tick"] for r in rows]
    assert ticks == list(range(len(ticks))) and len(ticks) > 40
    floor = min(r["t"] - 0.1 * r["tick"] for r in rows[-10:])
    assert floor < 0.05, floor
