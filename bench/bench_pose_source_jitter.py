"""Bench: hardware-trial tick jitter with the NatNet pose source against udp-json, in one run.

Two labs side by side, each the lab twin (virtual e-pucks on ptys) and ``hil
serve`` on 127.0.0.1 (``lab_server.LabServer``): one streams poses as
udp-json, the other as NatNet (the twin's NatNet 3.1 server, 120 Hz, unicast).
Hardware trials of ``--seconds`` alternate udp-json / natnet for ``--rounds``
rounds, so a drift of the shared machine's load hits both alike.  Each trial's
tick jitter (lateness of each 10 Hz tick start, from its summary) is printed;
then per source the median over trials of p50 / p99 / max.

Target (issue 25): NatNet p99 <= 10 ms at low load, in the same run as
udp-json.  Exit status 1 when the NatNet median p99 misses it.

    PYTHONPATH=. python bench/bench_pose_source_jitter.py [--rounds 3] [--seconds 20] [--quick]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

from lab_server import LabServer, load_average

SOURCES = ("udp-json", "natnet")


def one_trial(lab: LabServer, seconds: float) -> dict:
    st = lab.start_hardware([0.65, 0.0])
    time.sleep(seconds)
    end = lab.stop(st["id"])
    jit = (end.get("summary") or {}).get("tick_jitter") or {}
    if jit.get("p99_ms") is None:
        raise RuntimeError(f"trial {st['id']} ({lab.pose_source}) has no tick jitter: {end['state']} "
                           f"{end.get('error')} {end.get('summary')}")
    return {"ticks": jit["n"], "p50_ms": round(jit["p50_ms"], 2), "p99_ms": round(jit["p99_ms"], 2),
            "max_ms": round(jit["max_ms"], 2), "pose_source": (end.get("pose_source") or {})}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--robots", type=int, default=5)
    ap.add_argument("--target-ms", type=float, default=10.0)
    ap.add_argument("--quick", action="store_true", help="2 rounds of 8 s")
    a = ap.parse_args()
    if a.quick:
        a.rounds, a.seconds = 2, 8.0
    if not (1 <= a.rounds <= 20 and 1 <= a.seconds <= 300):
        ap.error("rounds must be in [1, 20] and seconds in [1, 300]")
    labs = {k: LabServer(a.robots, prefix=f"bench-jitter-{k}-", pose_source=k) for k in SOURCES}
    results: dict[str, list] = {k: [] for k in SOURCES}
    try:
        for lab in labs.values():
            lab.__enter__()
        for rnd in range(a.rounds):
            for k in (SOURCES if rnd % 2 == 0 else SOURCES[::-1]):
                r = one_trial(labs[k], a.seconds)
                r["load"] = load_average()
                results[k].append(r)
                ps = r.pop("pose_source")
                extra = {x: ps.get(x) for x in ("frames_received", "frames_before_names", "packets_refused")
                         if x in ps}
                print(json.dumps({"round": rnd, "source": k, **r, **extra}), flush=True)
    finally:
        for lab in labs.values():
            lab.__exit__()
    summary = {}
    for k, rs in results.items():
        summary[k] = {f"median_{m}": round(statistics.median(r[m] for r in rs), 2)
                      for m in ("p50_ms", "p99_ms", "max_ms")}
        summary[k]["trials"] = len(rs)
    print(json.dumps({"summary": summary, "load_average": load_average()}))
    p99 = summary["natnet"]["median_p99_ms"]
    ok = p99 <= a.target_ms
    print(f"tick jitter p99 (median of trials): natnet {p99} ms, udp-json {summary['udp-json']['median_p99_ms']} ms "
          f"(target natnet <= {a.target_ms} ms; load {load_average()}): {'OK' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
