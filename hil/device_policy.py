"""What a lab file may name: robot ports, hosts and files (DESIGN decision 11).

The lab file is trusted input, and checked.  This module holds the policy; the
lab model's validation (:mod:`hil.lab_config`) applies it, and it is applied
again right before a link opens its port (:func:`check_port_at_open`) and
before a key, intrinsics or floor file is read (:func:`check_file`).

Robot ports (``robots[].port``):

* a device path matching ``/dev/tty*``, ``/dev/rfcomm*``,
  ``/dev/serial/by-id/*`` or ``/dev/pts/*`` (pty slaves: the lab twin's robots,
  socat bridges), or a pattern the lab file adds (``allow.port_patterns``,
  absolute globs under ``/dev/``; ``*`` never crosses a ``/``); no ``..``;
  before opening, symlinks are resolved and the target must be a character
  device of a tty driver (``/proc/devices``: ``ttyS``, ``pts``, ``rfcomm``,
  ``ttyUSB``, ``ttyACM``, ...; never the controlling terminal, a console, a
  file, a block device or a FIFO);
* ``socket://HOST:PORT`` or ``rfc2217://HOST:PORT`` (no options) with HOST on
  the host allow-list;
* :data:`LOOPBACK_PORT`, the in-process loopback of tests and the fallback;
* ``COM<n>`` on Windows.

Everything else is refused, in particular pyserial's other URL handlers
(``spy://`` writes a file, ``hwgrep://`` opens whatever port matches,
``loop://``, ``alt://``).

Hosts (robot URLs, ``pose_source.host`` / ``server_address`` /
``local_interface``, a camera URL): on the allow-list, loopback
(127.0.0.0/8, ::1, ``localhost``) by default, plus ``allow.hosts`` (addresses,
CIDR networks or host names); the unspecified address (``0.0.0.0``) is never a
host.

Files (``pose_source.key_file``, ``camera.intrinsics``, ``camera.floor``):
inside the lab file's folder or the data folder, after resolving symlinks.  A
path outside them is refused with the same message whether it exists or not.

The open-time checks know the lab's own allow-list through :func:`allow`,
which the lab model's validation calls for each configuration that passes (the
lists only add what a validated lab named).
"""
from __future__ import annotations

import ipaddress
import os
import re
import stat
import threading
from pathlib import Path, PurePosixPath
from typing import Iterable

__all__ = ["LOOPBACK_PORT", "DEFAULT_PORT_PATTERNS", "PolicyError", "check_port", "check_host",
           "check_bind_host", "check_port_pattern", "check_host_entry", "check_port_at_open",
           "check_file", "allow", "is_tty_device"]

LOOPBACK_PORT = "loopback"        # hil.epuck_link.open_loopback_link's url
DEFAULT_PORT_PATTERNS = ("/dev/tty*", "/dev/rfcomm*", "/dev/serial/by-id/*", "/dev/pts/*")
URL_SCHEMES = ("socket", "rfc2217")
_URL = re.compile(r"^(?P<scheme>[A-Za-z0-9+.-]+)://(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>[0-9]{1,5})/?$")
_WINDOWS_COM = re.compile(r"^COM[0-9]{1,3}$", re.IGNORECASE)


class PolicyError(ValueError):
    """What the lab file names is not allowed; the message says what is."""


# ------------------------------------------------------------------ hosts
def _host_entry(entry: str):
    try:
        return ipaddress.ip_network(entry, strict=False)
    except ValueError:
        return entry.lower()


def check_host_entry(entry: str) -> str:
    """One ``allow.hosts`` entry: an address, a CIDR network or a host name."""
    e = entry.strip()
    v = _host_entry(e)
    if isinstance(v, str):
        if not re.fullmatch(r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,62})(?:\.[A-Za-z0-9-]{1,63})*", e):
            raise PolicyError(f"{entry!r} is not an address, a network (10.0.0.0/24) or a host name")
    elif v.prefixlen == 0 or v.network_address.is_unspecified:
        raise PolicyError(f"{entry!r} allows every host; name the lab's addresses or network")
    return e


def _host_allowed(host: str, extra: Iterable[str]) -> bool:
    h = host.strip("[]")
    try:
        addr = ipaddress.ip_address(h)
    except ValueError:
        addr = None
    if addr is not None:
        if addr.is_unspecified:
            return False
        if addr.is_loopback:
            return True
        return any(isinstance(n, (ipaddress.IPv4Network, ipaddress.IPv6Network)) and addr.version == n.version
                   and addr in n for n in map(_host_entry, extra))
    if h.lower() in ("localhost", "ip6-localhost"):
        return True
    return h.lower() in {e for e in map(_host_entry, extra) if isinstance(e, str)}


def check_host(host: str, extra: Iterable[str] = (), what: str = "host") -> str:
    """``host`` if it is on the allow-list (loopback, plus ``extra``), else PolicyError."""
    if not isinstance(host, str) or not _host_allowed(host, extra):
        raise PolicyError(f"{what} {host!r} is not on the lab's host allow-list (loopback by default; "
                          "add the address or network to allow.hosts)")
    return host


def check_bind_host(host: str, extra: Iterable[str] = (), what: str = "host") -> str:
    """A local address to bind to: never the unspecified address (all interfaces)."""
    try:
        unspecified = ipaddress.ip_address(host.strip("[]")).is_unspecified
    except ValueError:
        unspecified = False
    if unspecified:
        raise PolicyError(f"{what} {host!r} listens on every interface; give this machine's "
                          "address on the network the stream comes from")
    return check_host(host, extra, what)


# ------------------------------------------------------------------ ports
def check_port_pattern(pattern: str) -> str:
    """One ``allow.port_patterns`` entry: an absolute glob under /dev/."""
    p = pattern.strip()
    if not p.startswith("/dev/") or ".." in PurePosixPath(p).parts or "//" in p:
        raise PolicyError(f"port pattern {pattern!r} must be an absolute glob under /dev/ (e.g. /dev/ttyBT*)")
    return p


def _pattern_match(path: str, patterns: Iterable[str]) -> bool:
    pp = PurePosixPath(path)
    return any(pp.match(p) for p in patterns)


def check_port(port: str, patterns: Iterable[str] = (), hosts: Iterable[str] = (), what: str = "port") -> str:
    """``port`` if the policy allows it (see module doc), else PolicyError.  No file system access."""
    if not isinstance(port, str) or not port:
        raise PolicyError(f"{what} must be a non-empty string")
    if port == LOOPBACK_PORT:
        return port
    if "://" in port:
        m = _URL.match(port)
        scheme = port.split("://", 1)[0].lower()
        if scheme not in URL_SCHEMES:
            raise PolicyError(f"{what} {port!r}: only device paths, socket://HOST:PORT and "
                              "rfc2217://HOST:PORT are allowed (no other pyserial URL handler)")
        if m is None or not 0 < int(m["port"]) < 65536:
            raise PolicyError(f"{what} {port!r}: expected {scheme}://HOST:PORT with no options")
        check_host(m["host"], hosts, f"{what} {port!r}: host")
        return port
    if os.name == "nt" and _WINDOWS_COM.match(port):
        return port
    parts = PurePosixPath(port).parts
    if not port.startswith("/") or ".." in parts or "." in port.split("/") or "//" in port:
        raise PolicyError(f"{what} {port!r}: a device path is absolute, with no '..'")
    if not _pattern_match(port, tuple(DEFAULT_PORT_PATTERNS) + tuple(patterns)):
        raise PolicyError(f"{what} {port!r} is not a serial device path ({', '.join(DEFAULT_PORT_PATTERNS)}; "
                          "add a pattern to allow.port_patterns)")
    return port


def _tty_majors() -> dict[int, set[str]]:
    majors: dict[int, set[str]] = {}
    try:
        text = Path("/proc/devices").read_text()
    except OSError:
        return majors
    section = text.split("Block devices:", 1)[0]
    for line in section.splitlines():
        f = line.split()
        if len(f) == 2 and f[0].isdigit():
            majors.setdefault(int(f[0]), set()).add(f[1])
    return majors


_TTY_NAMES = ("pts", "rfcomm", "usb-serial")


def is_tty_device(st: os.stat_result) -> bool:
    """A character device of a serial/pty tty driver (not a console or /dev/tty)."""
    if not stat.S_ISCHR(st.st_mode):
        return False
    major, minor = os.major(st.st_rdev), os.minor(st.st_rdev)
    names = _tty_majors().get(major, set())
    if major == 4:                       # tty0-63 are the virtual consoles, ttyS from 64
        return minor >= 64
    return any(n in _TTY_NAMES or (n.startswith("tty") and n != "tty") for n in names)


def check_port_at_open(port: str) -> str:
    """Right before a link opens ``port``: the policy again, and for a device path
    its resolved target must be a tty character device.  Returns what to open
    (the resolved device path for a device path)."""
    with _allowed_lock:
        patterns, hosts = tuple(_allowed["patterns"]), tuple(_allowed["hosts"])
    check_port(port, patterns, hosts)
    if port == LOOPBACK_PORT or "://" in port or os.name == "nt":
        return port
    refused = PolicyError(f"port {port!r}: no serial (tty) device there")
    try:
        target = os.path.realpath(port, strict=True)
        st = os.stat(target)
    except (OSError, RuntimeError):
        raise refused from None
    if not is_tty_device(st):
        raise refused
    return target


# ------------------------------------------------------------------ files
def check_file(path: str | os.PathLike, folders: Iterable[str | os.PathLike], what: str = "file") -> Path:
    """The resolved ``path`` if it lies inside one of ``folders`` (symlinks resolved;
    a relative path is taken from the first folder, the lab file's).
    Outside: PolicyError, one message whether the path exists or not."""
    roots = [Path(f).resolve() for f in folders if f is not None]
    outside = PolicyError(f"{what}: must be a file inside the lab file's folder or the data folder")
    try:
        p = Path(os.fspath(path))
        p = (roots[0] / p if roots and not p.is_absolute() else p).resolve()
    except (OSError, RuntimeError, ValueError, TypeError):
        raise outside from None
    if not any(p == r or r in p.parents for r in roots):
        raise outside
    return p


# ------------------------------------------------------------------ the lab's lists, for open time
_allowed: dict[str, set[str]] = {"patterns": set(), "hosts": set()}
_allowed_lock = threading.Lock()


def allow(patterns: Iterable[str] = (), hosts: Iterable[str] = ()) -> None:
    """Add a validated lab's ``allow`` lists to what the open-time checks accept."""
    with _allowed_lock:
        _allowed["patterns"].update(patterns)
        _allowed["hosts"].update(hosts)
