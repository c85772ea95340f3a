"""Bench: command fan-out to 20 virtual e-pucks over ptys at 10 Hz.

Measures, per tick (all clocks are this process's ``time.monotonic``):
* fan-out latency "written": from the ``send_all`` call until the link
  workers had written the bytes of *every* robot's command (the link stack's
  own figure; the goal applies to it by default);
* fan-out latency "received": until the *last* virtual robot's firmware had
  parsed its command -- this adds the virtual robots' own processing, which
  here shares the process (and its GIL) with the stack (``--goal-on received``
  applies the goal to it instead);
* tick jitter: actual tick start minus scheduled start;
* the duration of the ``send_all`` call itself.

Goals: fan-out p99 <= 5 ms, tick jitter p99 <= 10 ms, no link lost, no command
missing.  Prints medians / p99 and exits 1 when a goal is missed.

    python bench/bench_link_fanout.py            # 20 robots, 10 Hz, 60 s
    python bench/bench_link_fanout.py --quick    # ~5 s
    python bench/bench_link_fanout.py --radio realistic --protocol mixed --seconds 20
"""
from __future__ import annotations

import argparse
import os
import sys
import time

from hil import epuck_codec as C
from hil.epuck_link import LinkGroup, open_link
from sim_fallback.radio import PROFILES, radio_for
from sim_fallback.virtual_epuck import IdealWheels, ServerLoop, VirtualEpuck, serve_pty, serve_tcp

FANOUT_P99_GOAL_MS = 5.0
JITTER_P99_GOAL_MS = 10.0
FIRMWARE = {"epuck1-text": "epuck1", "epuck1-binary": "epuck1", "epuck2": "epuck2",
            "epuck2-wifi": "epuck2-wifi"}


def pct(values, q):
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))] if s else float("nan")


def _make_robots(protos, radio, loop):
    robots = [VirtualEpuck(IdealWheels(), protocol=FIRMWARE[p], name=f"r{i}", radio=radio_for(radio, p, i))
              for i, p in enumerate(protos)]
    servers = [serve_tcp(rb, loop=loop) if p == "epuck2-wifi" else serve_pty(rb, loop=loop)
               for rb, p in zip(robots, protos)]
    return robots, servers, [getattr(s, "url", None) or s.path for s in servers]


def _serve_robots(protos, radio, conn):
    """Child process: serve the robots, hand back their histories at the end."""
    loop = ServerLoop("bench-robots")
    robots, servers, urls = _make_robots(protos, radio, loop)
    conn.send(urls)
    conn.recv()
    hist = [list(rb.history) for rb in robots]
    for s in servers:
        s.close()
    loop.close()
    conn.send(hist)


def arrivals(robot, first_tick_left: dict[int, int]) -> dict[int, float]:
    """tick -> time the robot received that tick's drive (left speed encodes the tick)."""
    out = {}
    history = robot if isinstance(robot, list) else list(robot.history)
    for t, c in history:
        if isinstance(c, C.SetSpeed):
            sp = c.left
        elif isinstance(c, (C.SetActuators, C.WifiRequest)):
            sp = c.actuators.left
        else:
            continue
        k = first_tick_left.get(sp)
        if k is not None and k not in out:
            out[k] = t
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=20)
    ap.add_argument("--hz", type=float, default=10.0)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true", help="run ~5 s instead of 60 s")
    ap.add_argument("--protocol", default="epuck1-text", choices=sorted(FIRMWARE) + ["mixed"],
                    help="mixed: robots cycle through the four protocols")
    ap.add_argument("--radio", default="ideal", choices=PROFILES,
                    help="the virtual robots' radio model (sim_fallback/radio.py)")
    ap.add_argument("--goal-on", choices=("written", "received"), default="written",
                    help="which fan-out figure the 5 ms goal applies to")
    ap.add_argument("--server-per-robot", action="store_true",
                    help="one server thread per virtual robot (default: one shared)")
    ap.add_argument("--robots-process", action="store_true",
                    help="serve the virtual robots from a child process (as real robots are "
                         "elsewhere: their radio simulation then does not share the stack's GIL)")
    ap.add_argument("--nice", type=int, default=0, help="scheduling priority (e.g. -10 on a shared machine)")
    args = ap.parse_args(argv)
    if args.nice:
        os.setpriority(os.PRIO_PROCESS, 0, args.nice)
    seconds = 5.0 if args.quick else args.seconds
    period = 1.0 / args.hz
    n_ticks = int(round(seconds * args.hz))
    if n_ticks > 900:
        raise SystemExit("at most 900 ticks (speeds encode the tick number)")

    load0 = f"{os.getloadavg()[0]:.2f}"
    protos = ([sorted(FIRMWARE)[i % 4] for i in range(args.robots)] if args.protocol == "mixed"
              else [args.protocol] * args.robots)
    child = None
    if args.robots_process:
        import multiprocessing as mp
        ctx = mp.get_context("spawn")
        conn, child_conn = ctx.Pipe()
        child = ctx.Process(target=_serve_robots, args=(protos, args.radio, child_conn), daemon=True)
        child.start()
        urls = conn.recv()
        robots, servers, shared = [], [], None
    else:
        shared = None if args.server_per_robot else ServerLoop("bench-server")
        robots, servers, urls = _make_robots(protos, args.radio, shared)
    group = LinkGroup([open_link(u, p, f"r{i}") for i, (u, p) in enumerate(zip(urls, protos))])
    ok = True
    try:
        if not group.wait_connected(5.0):
            print("links did not connect:", group.states())
            return 1
        tick_left = {k + 1: k for k in range(n_ticks)}       # left speed k+1 at tick k
        send_t, jitter, call = [], [], []
        t_start = time.monotonic() + 0.2
        for k in range(n_ticks):
            due = t_start + k * period
            while True:
                left = due - time.monotonic()
                if left <= 0:
                    break
                time.sleep(left if left > 0.002 else 0.0002)
            t = time.monotonic()
            jitter.append(t - due)
            group.send_all({f"r{i}": (k + 1, -i) for i in range(args.robots)})
            call.append(time.monotonic() - t)
            send_t.append(t)
        time.sleep(0.2)
        lost_at_end = group.lost()
        health = group.health()
        writes = [link.recent_writes() for link in group]
    finally:
        group.close()
        for s in servers:
            s.close()
        if shared:
            shared.close()
        if child is not None:
            conn.send("close")
            histories = conn.recv()
            child.join(5)

    fanout, missing = [], 0
    if child is not None:
        per_robot = [arrivals(h, tick_left) for h in histories]
    else:
        per_robot = [arrivals(rb, tick_left) for rb in robots]
    for k in range(n_ticks):
        ts = [a.get(k) for a in per_robot]
        if None in ts:
            missing += ts.count(None)
            continue
        fanout.append(max(ts) - send_t[k])
    written = []
    for k in range(n_ticks):
        t0, t1 = send_t[k], send_t[k] + period
        ws = [[tw for te, tw in w if t0 <= te < t1] for w in writes]
        if all(ws):
            written.append(max(x[0] for x in ws) - t0)
        else:
            missing += 1
    handoff_p99 = max((h["handoff_ms_p99"] or 0.0) for h in health.values())
    rtt_p99 = max((h["latency_ms_p99"] or 0.0) for h in health.values())
    timeouts = sum(h["timeouts"] for h in health.values())

    ms = 1000.0
    print(f"load average before/after: {load0} / {os.getloadavg()[0]:.2f} (2-core machine: "
          "other processes' load shows up in the tails)")
    print(f"robots={args.robots} protocol={args.protocol} radio={args.radio} rate={args.hz:g} Hz "
          f"ticks={n_ticks} server={'child process' if child is not None else 'per-robot' if args.server_per_robot else 'shared'}")
    goal = f"   goal p99 <= {FANOUT_P99_GOAL_MS} ms"
    for label, vals, key in (("all bytes written", written, "written"),
                             ("last robot received", fanout, "received")):
        print(f"fan-out (send call -> {label}): median {pct(vals, .5) * ms:.2f} ms, "
              f"p99 {pct(vals, .99) * ms:.2f} ms, max {max(vals, default=float('nan')) * ms:.2f} ms"
              + (goal if key == args.goal_on else ""))
    print(f"tick jitter: median {pct(jitter, .5) * ms:.3f} ms, p99 {pct(jitter, .99) * ms:.3f} ms"
          f"   goal p99 <= {JITTER_P99_GOAL_MS} ms")
    print(f"send_all call: median {pct(call, .5) * ms:.3f} ms, p99 {pct(call, .99) * ms:.3f} ms")
    print(f"per-link handoff (send call -> bytes written) worst p99 {handoff_p99:.2f} ms; "
          f"round trip worst p99 {rtt_p99:.2f} ms; timeouts {timeouts}; "
          f"missing commands {missing}; lost at end {lost_at_end}")
    if not pct(written if args.goal_on == "written" else fanout, .99) * ms <= FANOUT_P99_GOAL_MS:
        print(f"GOAL MISSED: fan-out ({args.goal_on}) p99")
        ok = False
    if not pct(jitter, .99) * ms <= JITTER_P99_GOAL_MS:
        print("GOAL MISSED: tick jitter p99")
        ok = False
    if missing or lost_at_end:
        print("GOAL MISSED: commands missing or links lost")
        ok = False
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
