"""The link path alone: CPU microseconds per robot drive command over the
in-process loopback link (inline lockstep, binary e-puck1 protocol: the bytes a
trial's link carries), 5 robots, best of 9 repetitions (the least disturbed by
other processes on a shared machine).  Prints the figure and the load; no goal
(the loop's goals live in bench_trial.py).

    python bench/bench_link_path.py
"""
import os
import time
from hil.epuck_link import open_loopback_link, LinkGroup
from sim_fallback.virtual_epuck import VirtualEpuck
class W:
    def set_wheel_speeds(self, l, r): pass
    def wheel_steps(self): return (0, 0)
def run(proto="epuck1-binary", n=5, it=600):
    robots = [VirtualEpuck(W(), protocol="epuck1", name=f"r{i}", motor_quantisation=False, wifi_stream=False) for i in range(n)]
    links = [open_loopback_link(r, proto, f"r{i}", inline=True, timeout_s=1.0) for i, r in enumerate(robots)]
    g = LinkGroup(links); assert g.wait_connected(5.0)
    res = []
    for rep in range(9):
        c = time.process_time()
        for k in range(it):
            g.send_all({f"r{i}": (float((k * 7 + i) % 900 - 450) + 0.3, float(k % 500)) for i in range(n)}, wait=True)
        res.append((time.process_time() - c) / (it * n) * 1e6)
    for l in links: l.close()
    return min(res)
if __name__ == "__main__":
    print(f"load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"link path: {run():.1f} us CPU per robot command (best of 9 x 600 ticks x 5 robots)")
