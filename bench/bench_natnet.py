"""NatNet source against the lab twin's NatNet server (loopback only).

Runs the twin's server (in its own process, as Motive is) at --rate-hz (120) with --bodies rigid bodies (6: five
robots and the object) for --seconds (60), our NatNetSource reading it in
unicast (or --multicast), a consumer reading every frame as the trial runner
would; prints frames sent / received, keep-alive packets per second (client
and server side), the frame rate, Motive-side latency (mid-exposure ->
transmit stamps) and the transport latency (transmit stamp -> frame decoded
in our process; same host, same clock).

Goals (exit status 1 when missed): received == sent (unicast; multicast:
no gap in frame numbers), keep-alives <= 2 per second, p99 transport
latency < 10 ms, frame rate within 1 % of --rate-hz.

    PYTHONPATH=. python bench/bench_natnet.py --seconds 60
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
import threading
import time

import numpy as np

from hil.sources.natnet_live import NatNetSource
from sim_fallback.natnet_server import NatNetServer, RigidBodySample


def _provider(bodies: int, t0: float):
    def provide():
        t = time.monotonic() - t0
        return [RigidBodySample(i + 1, (0.5 * math.cos(t + i), 0.05, 0.5 * math.sin(t + i)),
                                (0.0, math.sin(t / 2), 0.0, math.cos(t / 2)), 0.0002, True)
                for i in range(bodies)]
    return provide


def _serve(rate_hz, bodies, multicast, version, q, stop, done):
    """The twin's server in its own process, as Motive is."""
    names = {i + 1: (f"epuck{i + 1}" if i < bodies - 1 else "object") for i in range(bodies)}
    srv = NatNetServer(_provider(bodies, time.monotonic()), names, rate_hz=rate_hz,
                       multicast=multicast, version=version).start()
    q.put((srv.command_port, srv.data_port))
    stop.wait()
    srv._stop.set()
    time.sleep(0.1)
    q.put(srv.stats())
    done.wait(10)
    srv.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate-hz", type=float, default=120.0)
    ap.add_argument("--bodies", type=int, default=6)
    ap.add_argument("--multicast", action="store_true")
    ap.add_argument("--version", default="3.1")
    a = ap.parse_args(argv)
    version = tuple(int(x) for x in a.version.split("."))
    ctx = mp.get_context("spawn")
    q, stop, done = ctx.Queue(), ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_serve, args=(a.rate_hz, a.bodies, a.multicast, version, q, stop, done),
                       daemon=True)
    proc.start()
    cmd_port, data_port = q.get(timeout=30)
    src = NatNetSource(server_address="127.0.0.1", local_interface="127.0.0.1", multicast=a.multicast,
                       command_port=cmd_port, data_port=data_port, connect_timeout_s=5.0,
                       max_queue=100_000)
    consumed = []

    def consume():
        while True:
            f = src.read(1.0)
            if f is None:
                return
            consumed.append(f.index)
    th = threading.Thread(target=consume, daemon=True)
    th.start()
    kc0, tstart = src.keepalives_sent, time.monotonic()
    time.sleep(a.seconds)
    live = src.stats()            # while the stream runs (the rate is over the last second)
    stop.set()
    srv_stats = q.get(timeout=30)
    elapsed = time.monotonic() - tstart
    ka_cli = (src.keepalives_sent - kc0) / elapsed
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and not a.multicast and src.frames_received < srv_stats["frames_sent"]:
        time.sleep(0.05)
    time.sleep(0.3)
    stats = src.stats()
    src.close()
    th.join(3)
    done.set()
    proc.join(10)
    stamps = np.array(src.recent_stamps(), dtype=np.float64)
    # the first second is left out of the latency: frames sent while natnet's
    # connect() waits for SERVERINFO sit in the socket until our reader starts
    warm = stamps[:, 0] >= stamps[0, 0] + 1e9 if len(stamps) else slice(None)
    transit = (stamps[warm, 0] - stamps[warm, 2]) / 1e9 if len(stamps) else np.array([np.nan])
    gaps = int(np.sum(np.diff(consumed) != 1)) if len(consumed) > 1 else 0
    sent = srv_stats["frames_sent"]
    out = {
        "seconds": round(elapsed, 2), "rate_hz": a.rate_hz, "bodies": a.bodies,
        "mode": "multicast" if a.multicast else "unicast", "natnet": a.version,
        "frames_sent": sent, "frames_received": src.frames_received,
        "frames_consumed": len(consumed), "frame_number_gaps": gaps,
        "frames_before_names": src.frames_before_names,
        "frames_dropped": src.frames_dropped, "decode_errors": src.decode_errors,
        "keepalives_per_s_client": round(ka_cli, 3),
        "keepalives_received_server": srv_stats["keepalives_received"],
        "frame_rate_hz_source": live["frame_rate_hz"] and round(live["frame_rate_hz"], 2),
        "receive_buffer_bytes": src.receive_buffer_bytes,
        "achieved_rate_hz": round(sent / srv_stats["elapsed_s"], 2),
        "latency_motive_s_median": stats["latency_s"],
        "transport_latency_s_median": float(np.median(transit)),
        "transport_latency_s_p99": float(np.percentile(transit, 99)),
        "transport_latency_s_max": float(np.max(transit)),
    }
    print(json.dumps(out, indent=1))
    # frames before the model definitions are received but held back (names unknown)
    ok = (gaps == 0 if a.multicast else
          src.frames_received == sent == len(consumed) + src.frames_before_names)
    ok = ok and ka_cli <= 2.0 and out["transport_latency_s_p99"] < 0.010
    ok = ok and abs(out["achieved_rate_hz"] - a.rate_hz) <= 0.01 * a.rate_hz
    print("OK" if ok else "GOAL MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
