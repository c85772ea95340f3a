"""Robot health figures (hil/live_health.py): the panel fields of a link's
health, and the standby monitor that keeps links and the pose source open
while idle and lets go of every port when asked (before a hardware trial)."""
from __future__ import annotations

import socket
import time

import pytest

from hil.held_links import HeldLinks
from hil.lab_config import parse_lab_config
from hil.live_health import HealthCadence, StandbyMonitor, link_entry
from sim_fallback.lab_sim import LabSim
from test_server_util import free_port, lab_world, wait_for


def test_link_entry_fields():
    e = link_entry({"name": "e1", "state": "connected", "latency_ms_median": 4.2, "latency_ms_p99": 9.0,
                    "battery_raw": 2800, "battery_age_s": 0.3, "last_speeds": (120, -40), "estopped": False,
                    "packets_per_s": 9.5, "radio": "bt"})
    assert e["link"] == "ok" and e["latency_ms"] == 4.2 and e["speeds"] == [120, -40]
    assert e["battery_v"] == round(2800 / 819.2, 2) and e["battery_low"]
    assert e["extra"]["packets_per_s"] == 9.5 and e["extra"]["radio"] == "bt"   # fields added elsewhere pass on
    assert link_entry({"state": "lost", "battery_raw": 3400})["link"] == "lost"
    assert not link_entry({"state": "lost", "battery_raw": 3400})["battery_low"]
    assert link_entry({"state": "connecting"})["link"] == "reconnecting"
    assert link_entry(None) == {"link": "none"}


def test_standby_monitor_takes_held_links_only():
    # it never opens a robot's port itself: built without the server's held links it is refused
    with pytest.raises(TypeError, match="held links"):
        StandbyMonitor(lambda: None, None)
    with pytest.raises(TypeError):
        StandbyMonitor(lambda: None)        # noqa  (no default: the held links are required)


def test_standby_monitor_watches_held_links_reports_and_releases():
    pose_port = free_port(socket.SOCK_DGRAM)
    with LabSim(lab_world(3, pose_port)) as sim:
        cfg = parse_lab_config(sim.lab_config(pose_port))
        links = HeldLinks(lambda: cfg)
        mon = StandbyMonitor(lambda: cfg, links)
        try:
            mon.touch()
            assert mon.group is links.group and set(mon.group.links) == {"e1", "e2", "e3"}   # the held links
            h = wait_for(lambda: (lambda h: h if h and all(r["link"] == "ok" and r["battery_v"] for r in h["robots"])
                                  and (h["pose_source"]["rate_hz"] or 0) > 20 else None)(
                (mon.touch(), time.sleep(0.1), mon.health())[2]), 10, what="standby health")
            assert [r["name"] for r in h["robots"]] == ["e1", "e2", "e3"]
            assert all(r["pose_age_s"] is not None and r["pose_age_s"] < 0.5 for r in h["robots"])
            sim.robots["e2"].drop_link()
            wait_for(lambda: mon.health()["robots"][1]["link"] == "lost", 1.0, what="e2 lost within 1 s")
            sim.robots["e2"].restore_link()
            wait_for(lambda: mon.health()["robots"][1]["link"] == "ok", 5.0, what="e2 back")
            # the monitor only stops robots: nothing ever drove
            assert all(s == (0, 0) for s in sim.commanded().values())
            mon.release()                       # a hardware trial is about to open the ports
            assert mon.health() is None and mon.group is None and mon.latest is None
            mon.touch()                         # paused: stays closed until resume
            assert mon.health() is None
            # the pose port is free again: a trial's source can bind it
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", pose_port))
            s.settimeout(1.0)
            assert s.recv(65507)                # and gets the twin's datagrams (nobody else reads them)
            s.close()
            mon.resume()
            mon.touch()
            assert mon.health() is not None
            held = links.group
        finally:
            mon.close()
        assert mon.health() is None
        try:    # closing the monitor leaves the server's held links open (the server closes them)
            assert links.group is held and all(l.state != "closed" for l in held.links.values())
        finally:
            links.close()


def test_health_cadence_follows_the_hardware_trials_ticks():
    """During a hardware trial the next health message comes right after a tick
    (never on a timer of its own that could fall on the loop's wake-up); a
    timer only when no hardware trial runs or its ticks stop."""
    c = HealthCadence(0.0)
    assert c.sent(0.0, hardware_running=False) == HealthCadence.EVERY_S == 0.25     # idle: the timer
    assert c.sent(10.0, hardware_running=True) == HealthCadence.STALL_S == 0.5     # a trial: ticks, else this
    hw = {"type": "tick", "trial": 3, "mode": "hardware"}
    assert not c.after(hw, 10.1)                 # too soon after the last one
    assert c.after(hw, 10.25) and c.after(hw, 10.3)
    assert not c.after({"type": "tick", "trial": 4, "mode": "fallback"}, 11.0)   # only the hardware loop's
    assert not c.after({"type": "state", "trial": 3, "state": "running"}, 11.0)
    c.sent(10.3, hardware_running=True)
    assert not c.after(hw, 10.4) and c.after(hw, 10.55)
