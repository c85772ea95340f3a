"""Bench: command fan-out to 20 virtual e-pucks at 10 Hz, `realistic` next to `ideal` radio.

The virtual robots run in a child process by default (a real lab has the
robots elsewhere: their firmware and radio simulation must not share the link
stack's interpreter and GIL); ``--robots-in-process`` puts them back in this
process.  Measured in this (the server's) process, per tick, on the shared
``time.monotonic`` clock (CLOCK_MONOTONIC is system-wide):

* handed: the ``send_all`` call -- every command checked and handed to its
  link.  **The issue's goal (p99 <= 5 ms) applies to this figure.**
* written: from the ``send_all`` call until the link I/O had written the bytes
  of *every* robot's command to the OS (reported; ``--goal-on written``
  applies the goal to it instead);
* received: until the *last* virtual robot's firmware parsed its command (adds
  the radio model's latency: for ``realistic`` tens of ms by design);
* tick jitter: actual tick start minus scheduled start (goal p99 <= 10 ms).

Each radio is run ``--repeat`` times; the figures printed are the medians of
the runs' p99s (and medians).  Exits 1 when a goal is missed in any radio, a
written command never reached its robot or a link is lost at the end.
Commands superseded in a link's one-slot mailbox (latest wins, e.g. behind a
radio stall) are counted and printed, not failed.

    python bench/bench_link_fanout.py                  # 20 mixed robots, 3 x 10 s per radio
    python bench/bench_link_fanout.py --quick          # 1 x 4 s per radio
    python bench/bench_link_fanout.py --radio realistic --protocol epuck1-text --seconds 20
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

from hil import epuck_codec as C
from hil.epuck_link import LinkGroup, open_link
from sim_fallback.radio import RADIO_PROFILES, radio_for
from sim_fallback.server_loop import ServerLoop
from sim_fallback.virtual_epuck import IdealWheels, VirtualEpuck, serve_pty, serve_tcp

FANOUT_P99_GOAL_MS = 5.0
JITTER_P99_GOAL_MS = 10.0
FIRMWARE = {"epuck1-text": "epuck1", "epuck1-binary": "epuck1", "epuck2": "epuck2",
            "epuck2-wifi": "epuck2-wifi"}
MS = 1000.0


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


def arrivals(history, first_tick_left: dict[int, int]) -> dict[int, float]:
    """tick -> time the robot received that tick's drive (left speed encodes the tick)."""
    out = {}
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


def run_once(protos, radio, n_ticks, period, in_process, link_opts) -> dict:
    """One run: {figure: list of per-tick seconds} plus counters."""
    n = len(protos)
    child = conn = None
    servers, robots, shared = [], [], None
    if in_process:
        shared = ServerLoop("bench-server")
        robots, servers, urls = _make_robots(protos, radio, shared)
    else:
        import multiprocessing as mp
        ctx = mp.get_context("spawn")
        conn, child_conn = ctx.Pipe()
        child = ctx.Process(target=_serve_robots, args=(protos, radio, child_conn), daemon=True)
        child.start()
        urls = conn.recv()
    group = LinkGroup([open_link(u, p, f"r{i}", **link_opts)
                       for i, (u, p) in enumerate(zip(urls, protos))])
    histories = None
    try:
        if not group.wait_connected(10.0):
            raise RuntimeError(f"links did not connect: {group.states()}")
        send_t, jitter, call = [], [], []
        t_start = time.monotonic() + 0.3
        for k in range(n_ticks):
            due = t_start + k * period
            while True:
                left = due - time.monotonic()
                if left <= 0:
                    break
                time.sleep(left if left > 0.002 else 0.0002)
            t = time.monotonic()
            jitter.append(t - due)
            group.send_all({f"r{i}": (k + 1, -i) for i in range(n)})
            call.append(time.monotonic() - t)
            send_t.append(t)
        time.sleep(0.3)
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
    if histories is None:
        histories = [list(rb.history) for rb in robots]
    tick_left = {k + 1: k for k in range(n_ticks)}       # left speed k+1 at tick k
    per_robot = [arrivals(h, tick_left) for h in histories]
    # a command is "superseded" when a newer one replaced it in the link's
    # one-slot mailbox before it was written (latest wins: a robot behind a
    # stalled radio gets the newest command, not a backlog); "dropped" when it
    # was written but the robot never parsed it.
    received, written, superseded, dropped = [], [], 0, 0
    for k in range(n_ticks):
        t0, t1 = send_t[k], (send_t[k + 1] if k + 1 < n_ticks else send_t[k] + period)
        ws = [[tw for te, tw in w if t0 <= te < t1] for w in writes]
        ts = [a.get(k) for a in per_robot]
        superseded += sum(1 for x in ws if not x)
        dropped += sum(1 for x, t in zip(ws, ts) if x and t is None)
        if all(ws):
            written.append(max(x[0] for x in ws) - t0)
        if None not in ts:
            received.append(max(ts) - send_t[k])
    return dict(handed=call, written=written, received=received, jitter=jitter,
                superseded=superseded, dropped=dropped, lost=lost_at_end,
                timeouts=sum(h["timeouts"] for h in health.values()),
                reconnects=sum(h["reconnects"] for h in health.values()))


FIGURES = (("handed", "send_all call (every command handed to its link)"),
           ("written", "send_all -> every command's bytes written to the OS"),
           ("received", "send_all -> last robot's firmware parsed it"),
           ("jitter", "tick jitter (start - scheduled)"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=20)
    ap.add_argument("--hz", type=float, default=10.0)
    ap.add_argument("--seconds", type=float, default=10.0, help="per run")
    ap.add_argument("--repeat", type=int, default=3, help="runs per radio (medians of their p99s)")
    ap.add_argument("--quick", action="store_true", help="one 4 s run per radio")
    ap.add_argument("--protocol", default="mixed", choices=sorted(FIRMWARE) + ["mixed"],
                    help="mixed (default): robots cycle through the four protocols")
    ap.add_argument("--radio", default="both", choices=RADIO_PROFILES + ("both",),
                    help="the virtual robots' radio model (sim_fallback/radio.py); both: realistic and ideal")
    ap.add_argument("--goal-on", choices=("handed", "written"), default="handed",
                    help="which fan-out figure the 5 ms goal applies to (default: handed, the issue's)")
    ap.add_argument("--robots-in-process", action="store_true",
                    help="serve the virtual robots from this process (they then share its GIL)")
    ap.add_argument("--io", choices=("hub", "thread"), default=None,
                    help="link I/O: one shared selector thread (hub, the default on POSIX) or a thread per link")
    ap.add_argument("--nice", type=int, default=0, help="scheduling priority (e.g. -10 on a shared machine)")
    args = ap.parse_args(argv)
    if args.robots < 1 or args.hz <= 0 or args.seconds <= 0 or args.repeat < 1:
        print("bench_link_fanout: --robots, --hz, --seconds and --repeat must be positive", file=sys.stderr)
        return 2
    if args.nice:
        os.setpriority(os.PRIO_PROCESS, 0, args.nice)
    seconds, repeat = (4.0, 1) if args.quick else (args.seconds, args.repeat)
    period = 1.0 / args.hz
    n_ticks = int(round(seconds * args.hz))
    if n_ticks > 900:
        print("bench_link_fanout: at most 900 ticks per run (speeds encode the tick number)", file=sys.stderr)
        return 2
    protos = ([sorted(FIRMWARE)[i % 4] for i in range(args.robots)] if args.protocol == "mixed"
              else [args.protocol] * args.robots)
    radios = ("realistic", "ideal") if args.radio == "both" else (args.radio,)
    link_opts = {} if args.io is None else {"io": args.io}
    load0 = os.getloadavg()[0]
    results = {}
    for radio in radios:
        runs = []
        for _ in range(repeat):
            runs.append(run_once(protos, radio, n_ticks, period, args.robots_in_process, link_opts))
        results[radio] = runs
    load1 = os.getloadavg()[0]

    def med(radio, key, q):
        return statistics.median(pct(r[key], q) for r in results[radio]) * MS

    print(f"robots={args.robots} protocol={args.protocol} rate={args.hz:g} Hz ticks/run={n_ticks} "
          f"runs/radio={repeat} robots in {'this' if args.robots_in_process else 'a child'} process "
          f"io={args.io or 'default'}")
    print(f"load average (1 min) before/after: {load0:.2f} / {load1:.2f} on {os.cpu_count()} cores "
          "(other processes' load shows up in the tails)")
    print("medians over the runs of each run's median / p99 (ms):")
    print(f"{'':58s}" + "".join(f"{r:>22s}" for r in radios))
    for key, label in FIGURES:
        cells = "".join(f"{med(r, key, .5):9.3f} / {med(r, key, .99):9.3f}  " for r in radios)
        goal = ""
        if key == args.goal_on:
            goal = f"  goal p99 <= {FANOUT_P99_GOAL_MS:g}"
        elif key == "jitter":
            goal = f"  goal p99 <= {JITTER_P99_GOAL_MS:g}"
        print(f"{label:58s}{cells}{goal}")
    for r in radios:
        rs = results[r]
        print(f"{r}: per-run p99 {args.goal_on} " + ", ".join(f"{pct(x[args.goal_on], .99) * MS:.2f}" for x in rs)
              + "; jitter " + ", ".join(f"{pct(x['jitter'], .99) * MS:.2f}" for x in rs)
              + f"; timeouts {sum(x['timeouts'] for x in rs)}, reconnects {sum(x['reconnects'] for x in rs)}, "
              f"superseded commands {sum(x['superseded'] for x in rs)} (latest wins), "
              f"dropped {sum(x['dropped'] for x in rs)}, lost at end {[x['lost'] for x in rs]}")
    ok = True
    for r in radios:
        if not med(r, args.goal_on, .99) <= FANOUT_P99_GOAL_MS:
            print(f"GOAL MISSED ({r}): fan-out ({args.goal_on}) p99 {med(r, args.goal_on, .99):.2f} ms")
            ok = False
        if not med(r, "jitter", .99) <= JITTER_P99_GOAL_MS:
            print(f"GOAL MISSED ({r}): tick jitter p99 {med(r, 'jitter', .99):.2f} ms")
            ok = False
        if any(x["dropped"] or x["lost"] for x in results[r]):
            print(f"GOAL MISSED ({r}): commands written but never received, or links lost")
            ok = False
    if ok:
        print("all goals met")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
