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


# ------------------------------------------------------------------ test tiers
# `python -m pytest -m "not slow"` is the fast tier for everyday work; the plain
# `python -m pytest` runs everything.  The slow tests are listed in one place,
# tests/slow_tests.txt: a test file (every test in it) or a node id prefix per line.
_SLOW_LIST = os.path.join(os.path.dirname(__file__), "slow_tests.txt")


def _slow_entries() -> list[str]:
    with open(_SLOW_LIST, encoding="utf-8") as f:
        lines = (line.split("#", 1)[0].strip() for line in f)
        return [line for line in lines if line]


def pytest_collection_modifyitems(config, items):
    entries = _slow_entries()
    for item in items:
        node = item.nodeid
        if any(node == e or node.startswith(e + "::") or node.startswith(e + "[") for e in entries):
            item.add_marker(pytest.mark.slow)
