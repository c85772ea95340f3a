"""Bench (issue 21 item 6): an e-stop racing a hardware trial's start.

Each race: ``POST /trials {"mode": "hardware", "start": true}``, then, 0-20 ms
after its answer (seeded delays), ``POST /estop``.  A race is *missed* when
the trial does not end ``estopped`` (it drove, or ended otherwise).  Goal: 0 missed over >= 200 races.  Exit status 1 on a miss; the load
average is printed.

    python bench/bench_estop_race.py [--races 200] [--quick]
"""
from __future__ import annotations

import argparse
import os
import random
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
from lab_server import LabServer, load_average  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--races", type=int, default=200)
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="20 races")
    a = ap.parse_args(argv)
    if a.quick:
        a.races = 20
    rnd = random.Random(21)
    missed, hit_in_answer, t_start = [], 0, time.monotonic()
    print(f"load before: {load_average()}")
    with LabServer(a.robots, prefix="bench-estop-race-") as lab:
        c = lab.c
        for i in range(a.races):
            r = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True, "record_rrd": False})
            if r.status_code != 201:
                missed.append((i, f"start answered {r.status_code}: {r.text[:120]}"))
                time.sleep(0.5)
                continue
            tid = r.json()["id"]
            time.sleep(rnd.uniform(0.0, 0.020))
            e = c.post("/estop").json()
            hit_in_answer += tid in e["trials"]
            while (st := c.get(f"/trials/{tid}").json())["state"] in ("created", "starting", "running"):
                time.sleep(0.05)
            if st["state"] != "estopped":
                missed.append((i, f"trial {tid} ended {st['state']} ({st['ended_by']}, {st['error']})"))
            if (i + 1) % 20 == 0:
                print(f"  {i + 1} races, {len(missed)} missed, load {load_average()}", flush=True)
    for m in missed[:10]:
        print("  missed:", m)
    print(f"e-stop racing a start: {a.races} races, missed {len(missed)} (goal 0); e-stop answer named the trial "
          f"in {hit_in_answer}; {time.monotonic() - t_start:.0f} s; load {load_average()}")
    print("PASS" if not missed else "MISS")
    return 0 if not missed else 1


if __name__ == "__main__":
    sys.exit(main())
