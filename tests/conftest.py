"""Fixtures shared by the link and virtual-robot tests."""
import os
import threading
import time

import pytest


def fd_count() -> int:
    return len(os.listdir("/proc/self/fd"))


@pytest.fixture
def no_leaks():
    """The test leaves no thread and no file descriptor behind (3 s to wind down)."""
    threads, fds = threading.active_count(), fd_count()
    yield
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and (threading.active_count() > threads or fd_count() > fds):
        time.sleep(0.01)
    assert threading.active_count() <= threads, threading.enumerate()
    assert fd_count() <= fds
