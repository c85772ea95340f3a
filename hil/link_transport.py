"""Byte pipes under a robot link: pyserial ports (device path, pty path,
``socket://host:port``, other pyserial URLs), the in-process loopback to a
virtual robot, and :class:`MockTransport` for tests.

The seam is the link's ``connect``: a zero-argument callable returning a
fresh :class:`Transport`, called again on every reconnection (as httpx's
``Client(transport=...)`` takes any transport, ``MockTransport`` included).
:func:`connector` builds it for a URL.
"""
from __future__ import annotations

import enum
import os
import select
import time
from typing import Callable, Protocol

import serial

from hil.device_policy import check_port_at_open

class LinkError(Exception):
    """A transport failed or the robot did not answer."""


class LinkTimeout(LinkError):
    """No acknowledgement within the link's timeout."""


class TransportKind(str, enum.Enum):
    DEVICE = "device"            # /dev/rfcomm0, COM5, a pty path
    SOCKET = "socket"            # socket://host:port (e-puck2 WiFi)
    PYSERIAL_URL = "pyserial-url"  # rfc2217://, loop://, ... (no descriptor to select on)
    LOOPBACK = "loopback"        # in-process virtual robot

    def __str__(self) -> str:
        return self.value


LOOPBACK_URL = TransportKind.LOOPBACK.value
PYSERIAL_SCHEMES = ("socket", "rfc2217", "loop", "spy", "alt", "hwgrep")


class Transport(Protocol):
    """What a link needs from a byte pipe (pyserial port, in-process loopback)."""

    def write(self, data: bytes) -> None: ...

    def read(self, timeout_s: float) -> bytes: ...   # what arrived within timeout_s (maybe b"")

    def discard_input(self) -> int: ...

    def close(self) -> None: ...


def transport_kind(url: str) -> TransportKind:
    if url == LOOPBACK_URL:
        return TransportKind.LOOPBACK
    if "://" not in url:
        return TransportKind.DEVICE
    socket_url = url.startswith(f"{TransportKind.SOCKET.value}://")
    return TransportKind.SOCKET if socket_url else TransportKind.PYSERIAL_URL


def has_descriptor(url: str) -> bool:
    """Whether the port gives a descriptor the shared I/O hub can select on
    (POSIX device paths and socket://; rfc2217:// and the like block instead)."""
    return os.name == "posix" and transport_kind(url) in (TransportKind.DEVICE, TransportKind.SOCKET)


def check_url(url: str, require_exists: bool = True) -> str:
    """Validate a link URL; return it.  Raises ValueError with the reason."""
    if not isinstance(url, str) or not url.strip():
        raise ValueError(f"link URL must be a non-empty string, got {url!r}")
    if url == LOOPBACK_URL:
        raise ValueError(f"url {LOOPBACK_URL!r} needs a virtual robot: use "
                         "open_loopback_link(robot, protocol, name) or "
                         f"open_link({LOOPBACK_URL!r}, protocol, name, robot=robot)")
    if "://" in url:
        scheme, rest = url.split("://", 1)
        if scheme not in PYSERIAL_SCHEMES:
            raise ValueError(f"unsupported URL scheme {scheme!r} in {url!r}; use a device "
                             f"path, a pty path or one of {[s + '://' for s in PYSERIAL_SCHEMES]}")
        if scheme == TransportKind.SOCKET.value:
            hostport = rest.split("?", 1)[0].rstrip("/")
            host, _, port = hostport.rpartition(":")
            if not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ValueError(f"bad socket URL {url!r}: expected socket://HOST:PORT "
                                 "(e.g. socket://192.168.1.20:1000)")
        return url
    if require_exists and url.startswith("/") and not os.path.exists(url):
        raise ValueError(f"no such device {url!r} (for Bluetooth run `rfcomm bind` first)")
    return url


def connector(url: str, *, baudrate: int = 115200, write_timeout_s: float = 0.1) -> Callable[[], Transport]:
    """The link's ``connect`` for a pyserial URL (checked by :func:`check_url` first)."""
    def connect() -> Transport:
        return SerialTransport(url, baudrate=baudrate, write_timeout_s=write_timeout_s)
    return connect


def close_quietly(tr) -> None:
    try:
        tr.close()
    except Exception:
        pass


class SerialTransport:
    """A pyserial port (``serial.serial_for_url``) as a link transport.

    pyserial opens and configures the port (device path, pty, ``socket://``,
    ...).  Where the port has a non-blocking file descriptor (POSIX ports and
    ``socket://``) the byte I/O then goes to that descriptor with ``select`` /
    ``os.read`` / ``os.write``: the shared I/O hub needs partial non-blocking
    writes, and pyserial 3.5's ``write`` with ``write_timeout=0`` spins on
    EAGAIN instead of returning what it wrote (``serialposix.py`` and
    ``protocol_socket.py`` both catch EAGAIN and loop); it is also fewer system
    calls per exchange.  Elsewhere (Windows COM ports, rfc2217://) pyserial's
    ``write`` and ``in_waiting``/``read`` are used."""

    def __init__(self, url: str, *, baudrate: int = 115200, write_timeout_s: float = 0.1,
                 **serial_kwargs) -> None:
        self.url = url
        self.write_timeout_s = write_timeout_s
        try:
            self._port = serial.serial_for_url(check_port_at_open(url), baudrate=baudrate, timeout=0,
                                               write_timeout=write_timeout_s, **serial_kwargs)
        except (serial.SerialException, ValueError, OSError) as e:
            raise LinkError(f"cannot open {url!r}: {e}") from e
        self._fd = None
        # io="hub" links: writes never wait; what the OS does not take now is
        # kept here and flushed by the hub when the port is writable
        self.buffer_writes = False
        self._out = bytearray()
        self._out_t = 0.0
        try:
            fd = self._port.fileno()
            if isinstance(fd, int) and not os.get_blocking(fd):
                self._fd = fd
                self._is_tty = os.isatty(fd)   # raw tty: read() -> b"" means "no data"
        except Exception:
            self._fd = None

    def _err(self, what: str, e: Exception) -> LinkError:
        return LinkError(f"{what} {self.url!r} failed: {e}")

    def write(self, data: bytes) -> None:
        if self._fd is None:
            try:
                self._port.write(data)
            except (serial.SerialException, OSError, ValueError) as e:
                raise self._err("write to", e) from e
            return
        if self.buffer_writes:
            self._write_buffered(data)
            return
        view = memoryview(data)
        deadline = time.monotonic() + self.write_timeout_s
        try:
            while view:
                try:
                    n = os.write(self._fd, view)
                    view = view[n:]
                    continue
                except BlockingIOError:
                    pass
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LinkTimeout(f"write to {self.url!r} timed out")
                select.select([], [self._fd], [], left)
        except OSError as e:
            raise self._err("write to", e) from e

    def _write_buffered(self, data: bytes) -> None:
        if self._out:
            self._out += data
            self.flush()
            return
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            n = 0
        except OSError as e:
            raise self._err("write to", e) from e
        if n < len(data):
            self._out += data[n:]
            self._out_t = time.monotonic()

    def fileno(self) -> int | None:
        """The non-blocking descriptor (None: pyserial does the I/O)."""
        return self._fd

    def out_deadline(self) -> float | None:
        """Buffered writes: when the oldest unwritten byte times out (None: nothing buffered)."""
        return self._out_t + self.write_timeout_s if self._out else None

    def flush(self) -> None:
        """Buffered writes: hand the OS what it takes; LinkTimeout when bytes
        have waited longer than the write timeout."""
        if not self._out:
            return
        try:
            n = os.write(self._fd, self._out)
        except BlockingIOError:
            n = 0
        except OSError as e:
            raise self._err("write to", e) from e
        del self._out[:n]
        if self._out and time.monotonic() - self._out_t > self.write_timeout_s:
            raise LinkTimeout(f"write to {self.url!r} timed out")

    def read(self, timeout_s: float) -> bytes:
        try:
            if self._fd is not None:
                r, _, _ = select.select([self._fd], [], [], max(0.0, timeout_s))
                if not r:
                    return b""
                try:
                    data = os.read(self._fd, 65536)
                except BlockingIOError:
                    return b""
                if not data:
                    raise LinkError(f"{self.url!r} disconnected")
                return data
            deadline = time.monotonic() + max(0.0, timeout_s)
            while True:
                n = self._port.in_waiting
                if n:
                    return self._port.read(n)
                if time.monotonic() >= deadline:
                    return b""
                time.sleep(0.0005)
        except LinkError:
            raise
        except (serial.SerialException, OSError, ValueError, TypeError) as e:
            raise self._err("read from", e) from e

    def read_wake(self, timeout_s: float, wake_fd: int) -> bytes:
        """Like :meth:`read`, but return early (maybe with b"") when ``wake_fd``
        becomes readable (a new command for the worker)."""
        if self._fd is None:
            return self.read(min(timeout_s, 0.002))
        try:
            r, _, _ = select.select([self._fd, wake_fd], [], [], max(0.0, timeout_s))
        except OSError as e:
            raise self._err("read from", e) from e
        if wake_fd in r:
            drain_pipe(wake_fd)
        if self._fd in r:
            return self.read(0.0)
        return b""

    def discard_input(self) -> int:
        """Drop whatever has arrived (stale replies, banners); bytes dropped."""
        try:
            if self._fd is not None:
                n = 0
                while True:
                    try:
                        data = os.read(self._fd, 65536)
                    except BlockingIOError:
                        return n
                    if not data:
                        if self._is_tty:
                            return n
                        raise LinkError(f"{self.url!r} disconnected")
                    n += len(data)
            n = self._port.in_waiting
            self._port.reset_input_buffer()
            return n
        except LinkError:
            raise
        except (serial.SerialException, OSError, ValueError, TypeError) as e:
            raise self._err("flush of", e) from e

    def close(self) -> None:
        close_quietly(self._port)


def drain_pipe(fd: int) -> None:
    """Empty a non-blocking wake-up pipe."""
    try:
        while os.read(fd, 4096):
            pass
    except (BlockingIOError, OSError):
        pass


class MockTransport:
    """A transport whose robot is a Python function, for tests (as httpx's
    ``MockTransport(handler)``): every ``write`` is passed to
    ``handler(data) -> bytes | None`` and what it returns is what the next
    ``read`` gets.  ``written`` keeps every write; ``closed`` says whether the
    link closed it.  ``EpuckLink(name, protocol, lambda: MockTransport(h))``."""

    def __init__(self, handler: Callable[[bytes], bytes | None]) -> None:
        self.handler = handler
        self.written: list[bytes] = []
        self.closed = False
        self._rx = bytearray()

    def write(self, data: bytes) -> None:
        if self.closed:
            raise LinkError("mock transport closed")
        self.written.append(bytes(data))
        self._rx += self.handler(bytes(data)) or b""

    def read(self, timeout_s: float) -> bytes:
        if self.closed:
            raise LinkError("mock transport closed")
        if not self._rx:
            time.sleep(min(timeout_s, 0.001))
            return b""
        data, self._rx = bytes(self._rx), bytearray()
        return data

    def discard_input(self) -> int:
        n, self._rx = len(self._rx), bytearray()
        return n

    def close(self) -> None:
        self.closed = True
