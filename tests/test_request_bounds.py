"""Every numeric field of POST /trials, /trials/{id}/goal and /trials/{id}/fail
is finite and bounded: NaN, +-Infinity, JSON 1e999, +-1e308, 10**30 (and
``true`` for integers) give 422, against a real uvicorn server in hardware
mode on the lab simulator (virtual e-pucks on ptys), and no robot receives a
single command.  Also: a refused POST /trials leaves no row; an upload name
with a trailing newline is refused."""
from __future__ import annotations

import json
import socket
import time

import pytest

from sim_fallback.lab_sim import LabSim
from test_server_util import Server, free_port, lab_world, trial_state, wait_ended, wait_for

BAD_FLOATS = ["NaN", "Infinity", "-Infinity", "1e999", "-1e999", "1e308", "-1e308", str(10 ** 30)]
BAD_INTS = BAD_FLOATS + ["true", "1.5", "-1", str(2 ** 63)]
CONTROLLER_FLOATS = ["sensing_radius_m", "horizon_s", "safezone_m", "vmax_mps", "mass", "proposal_std_mps",
                     "keep_from", "temperature", "rho", "grad_saturation", "lost_energy", "push_goal_margin_m"]
BASE = {"mode": "hardware", "goal": [0.65, 0.0], "start": True, "record_rrd": False}

# (path into the request, placeholder value kind)
FIELDS = ([(("goal", 0), "f"), (("goal", 1), "f"), (("waypoints", 0, 0), "f"), (("waypoints", 0, 1), "f"),
           (("max_time_s",), "f"), (("realtime_factor",), "f"), (("seed",), "i"), (("robots",), "i"),
           (("replay_of",), "i"), (("controller", "n_proposals"), "i")]
          + [(("controller", k), "f") for k in CONTROLLER_FLOATS]
          + [(("object", "size", 0), "f"), (("object", "mass_kg"), "f"), (("object", "friction"), "f"),
             (("object", "pose", 0), "f"), (("object", "pose", 1), "f"), (("object", "pose", 2), "f"),
             (("object", "vertices", 1, 0), "f"), (("object", "vertices", 1, 1), "f")])
TOKEN = "__BAD__"


def body_with(path, raw: str) -> bytes:
    req = json.loads(json.dumps(BASE))
    if path[0] == "waypoints":
        req["waypoints"] = [[0.65, 0.0]]
    if path[0] == "object":
        req["object"] = ({"shape": "polygon", "vertices": [[0, 0], [0.2, 0], [0, 0.2]]}
                         if path[1] == "vertices" else {"shape": "rectangle", "size": [0.2, 0.1]})
    node = req
    for k in path[:-1]:
        node = node.setdefault(k, {}) if isinstance(k, str) else node[k]
    node[path[-1]] = TOKEN
    return json.dumps(req).replace(f'"{TOKEN}"', raw).encode()


@pytest.fixture(scope="module")
def lab_server(tmp_path_factory):
    port = free_port(socket.SOCK_DGRAM)
    sim = LabSim(lab_world(3, port)).start()
    try:
        with Server(tmp_path_factory.mktemp("bounds") / "data", sim.lab_config(pose_port=port)) as srv:
            yield sim, srv
    finally:
        sim.close()


def log_sizes(sim) -> dict:
    return {k: len(v) for k, v in sim.speed_log.items()}


def no_command_sent(sim, since: dict) -> bool:
    """No wheel command reached any robot since ``since`` (and none ever drove)."""
    return log_sizes(sim) == since and not any(l or r for log in sim.speed_log.values() for _, l, r in log)


def test_non_finite_or_huge_values_in_every_numeric_field_are_422_and_move_nothing(lab_server):
    sim, srv = lab_server
    c = srv.client()
    n0 = len(c.get("/trials").json())
    sent0 = log_sizes(sim)
    wrong = []
    for path, kind in FIELDS:
        for raw in (BAD_INTS if kind == "i" else BAD_FLOATS):
            r = c.post("/trials", content=body_with(path, raw), headers={"content-type": "application/json"})
            if r.status_code != 422:
                wrong.append((path, raw, r.status_code, r.text[:200]))
    assert not wrong, wrong
    # the controller values of the issue: keep_from beyond the chain, a huge proposal count
    for ctl in ({"keep_from": 5}, {"keep_from": 1.0}, {"n_proposals": 20000}, {"n_proposals": 10 ** 7},
                {"vmax_mps": 1e308}, {"n_proposals": True}):
        r = c.post("/trials", json={**BASE, "controller": ctl})
        assert r.status_code == 422 and "controller" in r.json()["detail"], (ctl, r.text)
    # a NaN polygon vertex, a degenerate polygon, a pacing that never wakes, seed true
    for extra in ({"object": {"shape": "polygon", "vertices": [[0, 0], [1, 0], [2, 0]]}},
                  {"realtime_factor": 1e-6}, {"seed": True}, {"robots": True}, {"start": 1},
                  {"recording": "x.csv\n", "mode": "replay"}):
        r = c.post("/trials", json={**BASE, **extra})
        assert r.status_code == 422, (extra, r.text)
    assert len(c.get("/trials").json()) == n0, "a refused request left a trial row"
    time.sleep(0.3)
    assert no_command_sent(sim, sent0), {k: list(v)[:3] for k, v in sim.speed_log.items()}


def test_goal_and_fail_endpoints_refuse_non_finite_values(lab_server):
    sim, srv = lab_server
    c = srv.client()
    sent0 = log_sizes(sim)
    tid = c.post("/trials", json={**BASE, "start": False}).json()["id"]      # created, no link opened
    try:
        wrong = []
        for raw in BAD_FLOATS:
            for body in (f'{{"goal": [{raw}, 0.0]}}', f'{{"goal": [0.0, {raw}]}}'):
                r = c.post(f"/trials/{tid}/goal", content=body, headers={"content-type": "application/json"})
                if r.status_code != 422:
                    wrong.append((body, r.status_code))
        for raw in BAD_INTS:
            r = c.post(f"/trials/{tid}/fail", content=f'{{"robot": {raw}}}',
                       headers={"content-type": "application/json"})
            if r.status_code != 422:
                wrong.append((raw, r.status_code))
        assert not wrong, wrong
        assert no_command_sent(sim, sent0)
    finally:
        c.post(f"/trials/{tid}/stop")


def test_refused_start_leaves_no_created_row(lab_server):
    sim, srv = lab_server
    c = srv.client()
    r = c.post("/trials", json=BASE)
    assert r.status_code == 201, r.text
    tid = r.json()["id"]
    try:
        wait_for(lambda: trial_state(c, tid)["state"] == "running", 15, what="running")
        before = c.get("/trials").json()
        for _ in range(3):
            r2 = c.post("/trials", json=BASE)
            assert r2.status_code == 409, r2.text
        after = c.get("/trials").json()
        assert [t["id"] for t in after] == [t["id"] for t in before], after
        assert not [t for t in after if t["state"] == "created"]
    finally:
        c.post(f"/trials/{tid}/stop")
        wait_ended(c, tid, 15)


def test_upload_name_with_a_trailing_newline_is_refused(lab_server, tmp_path):
    _, srv = lab_server
    c = srv.client()
    from hil.model import BodyPose, Frame
    from hil.sources.motive_csv import MotiveCsvWriter
    p = tmp_path / "take.csv"
    w = MotiveCsvWriter(p, ["a", "object"], frame_rate_hz=10)
    for k in range(3):
        w.write_frame(Frame(k * 0.1, {"a": BodyPose(-0.8, 0.2, 0), "object": BodyPose(-0.45, 0, 0)}, k))
    w.close()
    for name in ("x.csv\n", "x.csv\r\n", "x.csv\nfoo", "\nx.csv"):
        r = c.post("/recordings", params={"name": name}, content=p.read_bytes())
        assert r.status_code == 422, (name, r.text)
    assert c.get("/recordings").json() == []
    assert not list((srv.data / "uploads").glob("*")) if (srv.data / "uploads").exists() else True
    r = c.post("/recordings", params={"name": "x.csv"}, content=p.read_bytes())
    assert r.status_code == 201 and c.get("/recordings").json() == ["x.csv"]
