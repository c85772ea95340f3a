"""One owner per lab device: an exclusive lock for every device a lab file
names, held by the one process that uses it (``hil serve``, ``hil calibrate
robots|camera|arena``).

A *device* is what two processes must never both drive or read: each robot's
port, the pose input (the udp-json port, the NatNet server and, in
multicast, its data port), the camera.  :func:`lab_devices` names them with a
normalised key, so two spellings of one device are one lock:

* a tty: ``tty:`` + its resolved path (``/dev/serial/by-id/...`` and the
  ``/dev/ttyUSB0`` it points to are one device);
* a network robot (``socket://``, ``rfc2217://``): ``tcp:HOST:PORT``;
* the udp-json input: ``udp:PORT`` (whatever address it binds);
* NatNet: ``natnet:SERVER:COMMAND_PORT``, plus ``udp:DATA_PORT`` in multicast;
* a camera: ``video:/dev/videoN`` (index or path) or ``stream:URL``; a video
  file is not a device (no lock).

Each lock is an ``flock`` on a file ``hil-<key>.lock`` in the machine-wide
lock folder every user shares: ``/run/lock`` (``/var/lock``), which is
root-owned and sticky, so no user can delete another's lock file; else
``/tmp/hil-locks`` (created mode 1777).  ``HIL_LOCK_DIR`` overrides it.
Lock files are opened with ``O_NOFOLLOW`` and checked to be regular files
(a planted symlink is refused, never followed); the holder writes its PID
into its own file, and the PID a refusal names is read from the kernel's
``/proc/locks`` first, so a file someone else created or emptied still
names the right process.  A tty is also ``flock``-ed itself, through a
descriptor the lock keeps open (so a program that flocks the tty, such as
pyserial with ``exclusive=True``, is refused too, and the lock survives the
deletion of its file); the tty is only opened once its lock file is held,
so a refused process never opens the device.  The links of the holding
process must therefore not pass ``exclusive=True`` themselves.

:class:`DeviceLocks` takes a lab's devices together, in sorted key order,
all or nothing, before anything opens them: a second user gets
:class:`DeviceBusy` (one line naming the device and the holder's PID) and
has touched nothing.  Locks die with the process (a crash leaves no stale
lock)."""
from __future__ import annotations

import errno
import fcntl
import hashlib
import ipaddress
import os
import re
import stat
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

__all__ = ["Device", "DeviceBusy", "DeviceLockError", "DeviceLocks", "lab_devices", "camera_device",
           "lock_dir", "flock_holder_pid", "read_pid", "lock_lab_devices"]

SHARED_DIRS = ("/run/lock", "/var/lock")
FALLBACK_DIR = "/tmp/hil-locks"
PREFIX = "hil-"


@dataclass(frozen=True, order=True)
class Device:
    key: str            # normalised: one device, one key
    label: str          # for people: "robot e1 port /dev/rfcomm0"


class DeviceLockError(Exception):
    """A device's lock cannot be taken (lock folder or lock file unusable)."""


class DeviceBusy(DeviceLockError):
    """Another process holds the device."""

    def __init__(self, device: Device, pid: int | None):
        self.device, self.pid = device, pid
        super().__init__(f"{device.label} is in use by {_describe(pid)}")


# ------------------------------------------------------------------ keys
def _host(h: str | None) -> str:
    h = (h or "").strip("[]").lower()
    if h in ("localhost", "ip6-localhost", ""):
        return "127.0.0.1"
    try:
        return str(ipaddress.ip_address(h))
    except ValueError:
        return h


def port_key(port: str) -> str | None:
    """The key of a robot port; None for an in-process link (``loopback``)."""
    if port == "loopback":
        return None
    if "://" in port:
        try:
            u = urlsplit(port)
            if u.scheme.lower() in ("socket", "rfc2217") and u.port is not None:
                return f"tcp:{_host(u.hostname)}:{u.port}"
        except ValueError:
            pass
        return "url:" + port
    return "tty:" + os.path.realpath(port)


def camera_device(device: str | None) -> str | None:
    """The key of a camera (``pose_source.device``, ``--live SOURCE``); None for a file."""
    if not device:
        return None
    if device.isdigit():
        return "video:" + os.path.realpath(f"/dev/video{int(device)}")
    if "://" in device:
        try:
            u = urlsplit(device)
            where = f"{_host(u.hostname)}:{u.port}" if u.port is not None else _host(u.hostname)
            return f"stream:{u.scheme.lower()}://{where}{u.path or '/'}"
        except ValueError:
            return "stream:" + device
    real = os.path.realpath(device)
    if real.startswith("/dev/"):
        return "video:" + real
    return None                      # a video file: many readers are fine


def lab_devices(cfg, robots=None, pose_source: bool = True, camera: bool = True) -> list[Device]:
    """The devices of lab configuration ``cfg``: its robots (or those named in
    ``robots``) and, with ``pose_source``, its pose input (the camera of a
    camera source only with ``camera``).  Sorted by key, duplicates removed."""
    out: dict[str, Device] = {}
    for r in cfg.robots:
        if robots is not None and r.name not in robots:
            continue
        k = port_key(r.port)
        if k is not None:
            out.setdefault(k, Device(k, f"robot {r.name} port {r.port}"))
    ps = cfg.pose_source
    if pose_source:
        if ps.kind == "udp-json":
            k = f"udp:{ps.port}"
            out.setdefault(k, Device(k, f"pose source udp-json port {ps.port}"))
        elif ps.kind == "natnet":
            server = _host(ps.server_address or ps.host)
            k = f"natnet:{server}:{ps.command_port}"
            out.setdefault(k, Device(k, f"NatNet server {server}:{ps.command_port}"))
            if ps.multicast:
                k = f"udp:{ps.data_port}"
                out.setdefault(k, Device(k, f"NatNet data port {ps.data_port}"))
        elif ps.kind == "camera" and camera:
            k = camera_device(ps.device)
            if k is not None:
                out.setdefault(k, Device(k, f"camera {ps.device}"))
    return sorted(out.values())


# ---------------------------------------------------------- lock folder
def _shared_ok(st: os.stat_result) -> bool:
    """A folder lock files may live in: a real folder that only root or we
    own, or a sticky one (nobody deletes another user's file)."""
    if not stat.S_ISDIR(st.st_mode):
        return False
    return st.st_uid in (0, os.geteuid()) or bool(st.st_mode & stat.S_ISVTX)


def lock_dir() -> Path:
    """The machine-wide lock folder (see module doc); DeviceLockError when none is usable."""
    env = os.environ.get("HIL_LOCK_DIR")
    candidates = [env] if env else list(SHARED_DIRS)
    for d in candidates:
        real = os.path.realpath(d)
        try:
            st = os.stat(real)
        except OSError:
            if env:
                return _make_dir(Path(env))
            continue
        if _shared_ok(st) and os.access(real, os.W_OK | os.X_OK):
            return Path(real)
        if env:
            raise DeviceLockError(f"HIL_LOCK_DIR {env}: not a folder this user can keep lock files in "
                                  "(must be writable, and sticky or owned by root or this user)")
    return _make_dir(Path(FALLBACK_DIR))


def _make_dir(d: Path) -> Path:
    try:
        os.mkdir(d, 0o1777)
        os.chmod(d, 0o1777)          # the umask took bits off
    except FileExistsError:
        pass
    except OSError as e:
        raise DeviceLockError(f"lock folder {d}: cannot create it: {e.strerror or e}") from None
    st = os.lstat(d)
    if stat.S_ISLNK(st.st_mode) or not _shared_ok(st) or not os.access(d, os.W_OK | os.X_OK):
        raise DeviceLockError(f"lock folder {d} is not usable (a symlink, not sticky, or owned by "
                              f"uid {st.st_uid}): remove it, or set HIL_LOCK_DIR")
    return d


def lock_file_name(key: str) -> str:
    slug = re.sub(r"[^A-Za-z0-9._-]+", "_", key).strip("_")[-64:]
    return f"{PREFIX}{slug}-{hashlib.sha256(key.encode()).hexdigest()[:12]}.lock"


# -------------------------------------------------------------- holders
def flock_holder_pid(st: os.stat_result) -> int | None:
    """The PID holding an exclusive ``flock`` on the file ``st`` describes
    (from ``/proc/locks``), or None."""
    want = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    try:
        with open("/proc/locks", encoding="ascii", errors="replace") as f:
            for line in f:
                parts = line.split()
                if "->" in parts or len(parts) < 6:
                    continue               # a waiter, not a holder
                if parts[1] == "FLOCK" and parts[3] == "WRITE" and parts[5] == want:
                    return int(parts[4]) if parts[4].isdigit() and int(parts[4]) > 0 else None
    except OSError:
        pass
    return None


def read_pid(fd: int) -> int | None:
    """The PID a lock file holds (its holder wrote it), or None."""
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
        return int(text) if text.isdigit() else None
    except OSError:
        return None


def _describe(pid: int | None) -> str:
    if not pid:
        return "another process"
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            argv = [a.decode("utf-8", "replace") for a in f.read().split(b"\0") if a]
    except OSError:
        argv = []
    if "hil.cli" in argv:                             # python -m hil.cli serve ... -> "hil serve"
        argv = ["hil", *argv[argv.index("hil.cli") + 1:]]
    elif argv:
        argv = [os.path.basename(argv[0]), *argv[1:]]
    words = []
    for a in argv:                                    # the command, not its options
        if a.startswith("-"):
            break
        words.append(a)
    what = " ".join(words[:4])[:60]
    return f"process {pid}" + (f" ({what})" if what else "")


# ---------------------------------------------------------------- locks
class _Held:
    def __init__(self, device: Device, path: Path, fd: int, own: bool, tty_fd: int | None):
        self.device, self.path, self.fd, self.own, self.tty_fd = device, path, fd, own, tty_fd

    def close(self) -> None:
        if self.tty_fd is not None:
            os.close(self.tty_fd)
        if self.own:
            try:                       # still locked while it goes: a waiter re-checks the path
                if os.stat(self.path, follow_symlinks=False).st_ino == os.fstat(self.fd).st_ino:
                    os.unlink(self.path)
            except OSError:
                pass
        os.close(self.fd)              # closing the descriptor drops the flock


def _open_lock_file(device: Device, path: Path) -> tuple[int, bool]:
    """A descriptor on the lock file (created if missing) and whether we own it."""
    flags = os.O_NOFOLLOW | os.O_CLOEXEC
    for _ in range(20):
        try:
            try:
                fd = os.open(path, os.O_RDWR | flags)
            except PermissionError:
                fd = os.open(path, os.O_RDONLY | flags)       # flock needs no write access
        except FileNotFoundError:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | flags, 0o644)
                os.fchmod(fd, 0o644)
            except FileExistsError:
                continue
            except OSError as e:
                raise DeviceLockError(f"{device.label}: cannot create its lock file {path}: "
                                      f"{e.strerror or e}") from None
        except OSError as e:
            why = "it is a symlink" if e.errno == errno.ELOOP else (e.strerror or str(e))
            raise DeviceLockError(f"{device.label}: cannot open its lock file {path}: {why}") from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            os.close(fd)
            raise DeviceLockError(f"{device.label}: its lock file {path} is not a regular file")
        return fd, st.st_uid == os.geteuid() and st.st_nlink == 1
    raise DeviceLockError(f"{device.label}: its lock file {path} keeps changing")


def _lock_one(device: Device, folder: Path) -> _Held:
    path = folder / lock_file_name(device.key)
    for _ in range(20):
        fd, own = _open_lock_file(device, path)
        st = os.fstat(fd)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = flock_holder_pid(st) or read_pid(fd)
            os.close(fd)
            raise DeviceBusy(device, pid) from None
        try:                                 # the holder before us removed (or replaced) the file
            now = os.stat(path, follow_symlinks=False)
            same = (now.st_dev, now.st_ino) == (st.st_dev, st.st_ino)
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            continue
        if own:
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            except OSError:
                pass                          # the PID is also in /proc/locks
        return _Held(device, path, fd, own, None)
    raise DeviceLockError(f"{device.label}: its lock file {path} keeps changing")


def _lock_tty(device: Device) -> int | None:
    """flock the tty itself (see module doc); None when it is not there (yet)."""
    if not device.key.startswith("tty:"):
        return None
    path = device.key[4:]
    try:
        if not stat.S_ISCHR(os.stat(path).st_mode):
            return None
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return None                   # absent or not answering: the link reports it when it opens
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = flock_holder_pid(os.fstat(fd))
        os.close(fd)
        raise DeviceBusy(device, pid) from None
    except OSError:
        os.close(fd)
        return None
    return fd


class DeviceLocks:
    """The devices this process holds.  ``acquire(devices)`` takes them all
    or none; ``retarget(devices)`` moves to another set (new ones first, all or
    nothing, then the dropped ones are let go); ``release()`` lets all go."""

    def __init__(self, folder: str | Path | None = None):
        self._folder = Path(folder) if folder is not None else None
        self._held: dict[str, _Held] = {}

    @property
    def folder(self) -> Path:
        if self._folder is None:
            self._folder = lock_dir()
        return self._folder

    @property
    def held(self) -> list[str]:
        return sorted(self._held)

    def acquire(self, devices) -> "DeviceLocks":
        """Take every device not held yet, in key order; on any refusal the
        ones taken by this call are let go again and the error raised."""
        taken = []
        try:
            for d in sorted(set(devices)):          # every lock file first: a refusal opens no device
                if d.key in self._held:
                    continue
                self._held[d.key] = _lock_one(d, self.folder)
                taken.append(d.key)
            for k in taken:                          # then the ttys themselves
                self._held[k].tty_fd = _lock_tty(self._held[k].device)
        except BaseException:
            for k in taken:
                self._held.pop(k).close()
            raise
        return self

    def retarget(self, devices) -> None:
        devices = list(devices)
        self.acquire(devices)
        keep = {d.key for d in devices}
        for k in [k for k in self._held if k not in keep]:
            self._held.pop(k).close()

    @contextmanager
    def moving_to(self, devices):
        """``with locks.moving_to(devices): write the new configuration``: the
        new devices are taken first (DeviceBusy: nothing changed); when the
        body fails the previous set is kept, else the dropped ones are let go."""
        devices = list(devices)
        before = [h.device for h in self._held.values()]
        self.acquire(devices)
        try:
            yield
        except BaseException:
            self.retarget(before)
            raise
        self.retarget(devices)

    def release(self) -> None:
        for k in sorted(self._held, reverse=True):
            self._held.pop(k).close()

    def __enter__(self) -> "DeviceLocks":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def lock_lab_devices(cfg, **which) -> DeviceLocks:
    """Take the devices of ``cfg`` (:func:`lab_devices` arguments) for this process."""
    return DeviceLocks().acquire(lab_devices(cfg, **which))
