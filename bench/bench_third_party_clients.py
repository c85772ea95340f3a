"""Third-party e-puck clients against the twin's virtual robots: time per step.

GCtronic's ROS-driver clients are GPL-3 (``epuck_driver`` ``src/epuck/ePuck2.py``,
and the classic ``ePuck.py`` -- "pyePuck", Manuel Martin Ortiz, that GCtronic's
e-puck1 driver forked), so we keep no copy: give the files you have::

    python bench/bench_third_party_clients.py --epuck1 PATH/ePuck.py --epuck2 PATH/ePuck2.py \\
        [--unifr] [--radio ideal|realistic] [--steps 40] [--baseline-tree OLD_TREE] [--quick]

Both are Python 2 with PyBluez; this bench loads them under Python 3 with the
few mechanical rewrites Python 2 code needs (``except E, e``, ``raise E, x``,
``print >>``, ``has_key``, tabs) and a ``bluetooth`` module whose RFCOMM socket
is a pty served by a virtual robot (``sim_fallback.virtual_epuck``), the same
firmware model the lab twin runs.  ``--unifr``: the pip-installable
``unifr-api-epuck`` WiFi client (``WifiEpuck``) against a WiFi robot on
127.0.0.x port 1000.

A step is what each client's own driver loops over, at its normal rate:
GCtronic's e-puck1 driver calls ``step()`` at 7 Hz with the launch file's
default sensors, its e-puck2 driver as fast as it can (default sensors plus the
distance sensor); unifr: ``set_speed`` + ``go_on`` + ``get_prox`` per step.
Goal: median <= 60 ms per step with the ideal radio.  Robots run in a child
process (``--baseline-tree``: also once with robots from that tree, the
"before" figure in the same run).  Exit 1 when a client misses the goal.
"""
from __future__ import annotations

import argparse
import os
import re
import select
import statistics
import struct as _struct
import subprocess
import sys
import time
import tty
import types

GOAL_S = 0.060
HERE = os.path.dirname(os.path.abspath(__file__))
TREE = os.path.dirname(HERE)

# the launch files' default sensors (epuck_driver launch/epuck_controller.launch,
# launch/epuck2_controller.launch)
E1_SENSORS = ["accelerometer", "proximity", "motor_position", "light", "floor", "selector",
              "motor_speed", "microphone"]
E2_SENSORS = E1_SENSORS + ["distance_sensor"]


# ------------------------------------------------------------- robot server
def serve(protocol: str, radio: str) -> None:
    """Child process: one virtual robot; prints where it listens, runs until stdin closes."""
    sys.path.insert(0, os.getcwd())
    from sim_fallback.radio import radio_for
    from sim_fallback.virtual_epuck import IdealWheels, VirtualEpuck, serve_pty, serve_tcp
    robot = VirtualEpuck(IdealWheels(), protocol=protocol, name="bench",
                         radio=radio_for(radio, protocol, 1))
    if protocol == "epuck2-wifi":
        srv = serve_tcp(robot, 1000, host="127.0.0.77")
        print(f"{srv.host}", flush=True)
    else:
        srv = serve_pty(robot)
        print(srv.path, flush=True)
    sys.stdin.read()
    srv.close()


class RobotProcess:
    def __init__(self, protocol: str, radio: str, tree: str) -> None:
        env = dict(os.environ, PYTHONPATH=tree)
        self.p = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--serve", protocol,
                                   "--radio", radio], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  env=env, cwd=tree, text=True)
        self.where = self.p.stdout.readline().strip()
        if not self.where:
            raise RuntimeError(f"robot server for {protocol} did not start")

    def close(self) -> None:
        try:
            self.p.stdin.close()
            self.p.wait(5)
        except Exception:
            self.p.kill()


# --------------------------------------------------- Python 2 client loading
class BluetoothError(Exception):
    pass


class _RfcommOverPty:
    """PyBluez's BluetoothSocket, on a pty path given as the "address"."""

    def __init__(self, proto=None) -> None:
        self.fd, self.timeout = None, None

    def connect(self, addr) -> None:
        self.fd = os.open(addr[0], os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.fd)

    def settimeout(self, t) -> None:
        self.timeout = t

    def send(self, data) -> int:
        if isinstance(data, str):
            data = data.encode("latin-1")
        return os.write(self.fd, data)

    def recv(self, n: int = 4096) -> str:
        r, _, _ = select.select([self.fd], [], [], self.timeout)
        if not r:
            raise BluetoothError("timed out")
        return os.read(self.fd, n).decode("latin-1")

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _shim_modules() -> dict:
    bt = types.ModuleType("bluetooth")
    bt.RFCOMM = 3
    bt.BluetoothSocket = _RfcommOverPty
    bt.btcommon = types.SimpleNamespace(BluetoothError=BluetoothError)
    image = types.ModuleType("Image")
    image.frombuffer = lambda *a, **k: types.SimpleNamespace(rotate=lambda d: None, save=lambda n: True)
    return {"bluetooth": bt, "Image": image}


class _Struct:
    """struct for Python 2 code: str (bytes in Python 2) unpacks as latin-1 bytes."""
    pack = staticmethod(_struct.pack)
    error = _struct.error

    @staticmethod
    def unpack(fmt, data):
        return _struct.unpack(fmt, data.encode("latin-1") if isinstance(data, str) else data)


def py2_to_py3(src: str) -> str:
    src = src.expandtabs(8)
    src = re.sub(r"except ([\w.]+), (\w+):", r"except \1 as \2:", src)
    src = re.sub(r"raise (\w+), (.+)$", r"raise \1(\2)", src, flags=re.M)
    src = re.sub(r"print >> ?sys\.stderr, (.+)$", r"print(\1, file=sys.stderr)", src, flags=re.M)
    src = re.sub(r"([\w.]+)\.has_key\(([^()]*)\)", r"(\2 in \1)", src)
    return src


def load_client(path: str, name: str):
    with open(path, encoding="utf-8", errors="replace") as f:
        src = py2_to_py3(f.read())
    saved = {k: sys.modules.get(k) for k in ("bluetooth", "Image")}
    sys.modules.update(_shim_modules())
    try:
        mod = types.ModuleType(name)
        exec(compile(src, path, "exec"), mod.__dict__)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    mod.struct = _Struct
    return mod


# ------------------------------------------------------------------ clients
def run_sercom_client(path: str, cls: str, protocol: str, sensors, rate_hz, steps, radio, tree):
    """Connect (reset included), enable the driver's sensors, greet, then step."""
    mod = load_client(path, cls)
    robot = RobotProcess(protocol, radio, tree)
    times, error = [], None
    try:
        c = getattr(mod, cls)(robot.where, False)
        t0 = time.monotonic()
        c.connect()
        t_connect = time.monotonic() - t0
        c.enable(*sensors)
        c.set_body_led(1), c.set_front_led(1)
        c.step()
        for k in range(steps):
            c.set_motors_speed(200 + 20 * (k % 5), -200)
            t = time.monotonic()
            c.step()
            dt = time.monotonic() - t
            times.append(dt)
            if rate_hz:
                time.sleep(max(0.0, 1.0 / rate_hz - dt))
        c.close()
    except Exception as e:            # a client that dies on the firmware's answers
        error = f"{type(e).__name__}: {e}"
        t_connect = float("nan") if not times else t_connect
    finally:
        robot.close()
    return times, error, t_connect


class _Anything(type):
    """Stands for any attribute, call or base class of a module we stub."""

    def __getattr__(cls, name):
        return _Stub


class _Stub(metaclass=_Anything):
    def __init__(self, *a, **k):
        pass

    def __call__(self, *a, **k):
        return _Stub()

    def __getattr__(self, name):
        return _Stub


class _StubFinder:
    """Import hook: ``torch`` / ``torchvision`` (unifr-api-epuck's object
    detection, never used by its WiFi calls) as stubs when not installed."""

    names = ("torch", "torchvision")

    def find_spec(self, name, path=None, target=None):
        import importlib.util
        if name.split(".")[0] not in self.names:
            return None
        return importlib.util.spec_from_loader(name, self, is_package=True)

    def create_module(self, spec):
        mod = types.ModuleType(spec.name)
        mod.__path__ = []
        mod.__getattr__ = lambda attr: _Stub
        return mod

    def exec_module(self, module):
        pass


def _import_unifr():
    import importlib.util
    if importlib.util.find_spec("torch") is None:
        sys.meta_path.insert(0, _StubFinder())
    from unifr_api_epuck.epuck.epuck_wifi import WifiEpuck
    return WifiEpuck


def run_unifr(steps, radio, tree):
    WifiEpuck = _import_unifr()
    robot = RobotProcess("epuck2-wifi", radio, tree)
    times, error = [], None
    try:
        t0 = time.monotonic()
        r = WifiEpuck(robot.where)
        t_connect = time.monotonic() - t0
        r.init_sensors()
        for k in range(steps):
            t = time.monotonic()
            r.set_speed(200 + 20 * (k % 5), -200)
            r.go_on()
            r.get_prox()
            times.append(time.monotonic() - t)
    except (Exception, SystemExit) as e:
        error = f"{type(e).__name__}: {e}"
        t_connect = float("nan")
    finally:
        robot.close()
    return times, error, t_connect


def report(label, times, error, t_connect) -> float | None:
    if not times:
        print(f"  {label:<44} no step completed ({error})")
        return None
    med = statistics.median(times)
    print(f"  {label:<44} median {med * 1e3:7.1f} ms/step  p90 {sorted(times)[int(0.9 * len(times))] * 1e3:7.1f}"
          f"  connect {t_connect:5.2f} s  ({len(times)} steps{'; ' + error if error else ''})")
    return med


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--serve", help=argparse.SUPPRESS)
    ap.add_argument("--epuck1", help="path to ePuck.py (pyePuck / GCtronic e-puck1 client)")
    ap.add_argument("--epuck2", help="path to GCtronic's ePuck2.py")
    ap.add_argument("--unifr", action="store_true", help="also unifr-api-epuck's WifiEpuck (pip install)")
    ap.add_argument("--radio", default="ideal", choices=("ideal", "realistic"))
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--baseline-tree", help="also run with the robots of this tree (before figures)")
    ap.add_argument("--quick", action="store_true", help="10 steps")
    a = ap.parse_args(argv)
    if a.serve:
        serve(a.serve, a.radio)
        return 0
    if not (a.epuck1 or a.epuck2 or a.unifr):
        print("bench_third_party_clients: give --epuck1 PATH, --epuck2 PATH and/or --unifr", file=sys.stderr)
        return 2
    for p in (a.epuck1, a.epuck2):
        if p and not os.path.isfile(p):
            print(f"bench_third_party_clients: no such file: {p}", file=sys.stderr)
            return 2
    steps = 10 if a.quick else a.steps
    trees = ([("before", os.path.abspath(a.baseline_tree))] if a.baseline_tree else []) + [("this tree", TREE)]
    print(f"third-party clients, {a.radio} radio, {steps} steps, load {os.getloadavg()[0]:.2f}")
    missed = []
    for tag, tree in trees:
        print(f"robots from {tag} ({tree}):")
        runs = []
        if a.epuck1:
            runs += [("e-puck1 ePuck.py, launch sensors, 7 Hz", a.epuck1, "ePuck", "epuck1", E1_SENSORS, 7.0),
                     ("e-puck1 ePuck.py, without floor, 7 Hz", a.epuck1, "ePuck", "epuck1",
                      [s for s in E1_SENSORS if s != "floor"], 7.0)]
        if a.epuck2:
            runs += [("e-puck2 ePuck2.py, launch sensors", a.epuck2, "ePuck2", "epuck2", E2_SENSORS, None),
                     ("e-puck2 ePuck2.py, without floor", a.epuck2, "ePuck2", "epuck2",
                      [s for s in E2_SENSORS if s != "floor"], None)]
        for label, path, cls, proto, sensors, rate in runs:
            med = report(label, *run_sercom_client(path, cls, proto, sensors, rate, steps, a.radio, tree))
            if tag == "this tree" and "launch" in label and (med is None or med > GOAL_S):
                missed.append(label)
        if a.unifr:
            med = report("e-puck2 unifr-api-epuck WifiEpuck", *run_unifr(steps, a.radio, tree))
            if tag == "this tree" and (med is None or med > GOAL_S):
                missed.append("unifr")
    if a.radio == "ideal" and missed:
        print(f"goal {GOAL_S * 1e3:.0f} ms/step missed by: {', '.join(missed)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
