"""Fixtures shared by every test suite.

Keep this file small: a fixture belongs here only when unit, contract and integration tests all
use it. Suite-specific helpers live in that suite's own conftest.py or test module.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Iterator
from types import TracebackType

import pytest


def _rospy_file(name: str) -> bool:
    name = name.replace("\\", "/")
    return "/rospy/" in name or "/rosgraph/" in name


def _in_rospy(tb: TracebackType | None) -> bool:
    """True when the report comes from rospy: its traceback, or the stack that ran the GC."""
    while tb is not None:
        if _rospy_file(tb.tb_frame.f_code.co_filename):
            return True
        tb = tb.tb_next
    frame = sys._getframe(1)
    while frame is not None:
        if _rospy_file(frame.f_code.co_filename):
            return True
        frame = frame.f_back  # type: ignore[assignment]
    return False


@pytest.fixture(autouse=True, scope="session")
def _rospy_background_noise() -> Iterator[None]:
    """Drop leak reports raised inside rospy's own background threads, and only those.

    rospy is one node per process with daemon threads (subscriber reconnect loops, XML-RPC)
    that outlive the ROS tests that started them and leak sockets in rospy's code; under
    filterwarnings=error pytest would pin each such ResourceWarning on whatever unrelated test
    runs at that moment. A report whose traceback is in swarmd's or the tests' code is kept.
    """
    prev_unraisable = sys.unraisablehook
    prev_thread = threading.excepthook

    def unraisable(args: sys.UnraisableHookArgs) -> None:
        if _in_rospy(args.exc_traceback):
            return
        prev_unraisable(args)

    def thread_hook(args: threading.ExceptHookArgs) -> None:
        if _in_rospy(args.exc_traceback):
            return
        prev_thread(args)

    sys.unraisablehook = unraisable
    threading.excepthook = thread_hook
    try:
        yield
    finally:
        sys.unraisablehook = prev_unraisable
        threading.excepthook = prev_thread
