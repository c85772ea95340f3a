"""The robot side of the fallback loop alone (issue 25): CPU microseconds per
binary drive command through the loopback port into the virtual e-puck1 and
back (``discard_input``, ``write`` of ``-D l r -E 0``, ``read``: the bytes a
trial's link carries, the firmware model driving a plant's wheel port), and
per 0.1 s tick the plant's ``step`` and ``frame`` at 5 and 20 robots (fresh
plants, the same commands: the same physics work on every run).  Best of
repeated runs (the least disturbed on a shared machine), the garbage
collector on as in a trial; prints the figures and the load, no goal (the
loop's goals live in bench_trial.py).

    python bench/bench_twin_path.py [--quick]
"""
from __future__ import annotations

import argparse
import gc
import os
import time

from hil import epuck_codec as C
from hil.fallback_plant import build_plant
from hil.scenarios import get_scenario
from sim_fallback.virtual_epuck import VirtualEpuck

SCENARIOS = {5: "real-robot", 20: "scalability-20"}


def _plant(n: int):
    pl = build_plant(get_scenario(SCENARIOS[n]), 0)
    for i in range(n):
        pl.set_wheel_speeds(i, 300 + 10 * i, 250 - 7 * i)
    return pl


def robot_side_us(commands: int, reps: int) -> float:
    """CPU us per drive command: discard_input, write, read(0) on the loopback port."""
    plant = _plant(5)
    robot = VirtualEpuck(plant.wheel_port(0), protocol="epuck1", name="r0", motor_quantisation=False,
                         wifi_stream=False)
    port = robot.open_loopback()
    reqs = [C.encode_binary_chain([C.SetSpeed(k % 900 - 450, k % 500 - 250), C.GetSpeed()]) for k in range(500)]
    want = 4                                     # -E: two 16-bit words
    best = float("inf")
    try:
        for _ in range(reps):
            c = time.process_time()
            for k in range(commands):
                port.discard_input()
                port.write(reqs[k % 500])
                if len(port.read(0)) != want:
                    raise SystemExit("the virtual robot did not answer its -E")
            best = min(best, (time.process_time() - c) / commands * 1e6)
    finally:
        port.close()
    return best


def plant_us(n: int, ticks: int, reps: int) -> tuple[float, float]:
    """CPU us per tick of plant.step(0.1) and plant.frame(), fresh plants."""
    best_step = best_frame = float("inf")
    for _ in range(reps):
        pl = _plant(n)
        pl.step(0.1)
        c = time.process_time()
        for _ in range(ticks):
            pl.step(0.1)
        best_step = min(best_step, (time.process_time() - c) / ticks * 1e6)
        c = time.process_time()
        for _ in range(ticks):
            pl.frame()
        best_frame = min(best_frame, (time.process_time() - c) / ticks * 1e6)
    return best_step, best_frame


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run)")
    a = ap.parse_args()
    commands, reps, ticks = (2000, 3, 30) if a.quick else (10000, 9, 200)
    gc.collect()
    print(f"load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    print(f"robot side: {robot_side_us(commands, reps):.2f} us CPU per drive command "
          f"(discard + write -D l r -E 0 + read, best of {reps} x {commands})")
    for n in SCENARIOS:
        step, frame = plant_us(n, ticks, reps)
        print(f"plant, {n} robots: step {step:.1f} us, frame {frame:.1f} us CPU per 0.1 s tick "
              f"(best of {reps} x {ticks} ticks)")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
