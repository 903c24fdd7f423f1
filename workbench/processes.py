"""Child processes that end with the process that started them, however it ends: a SIGKILL, or an orderly shutdown
that hangs, never reaches the code that would stop them. Linux's parent-death signal (`prctl(PR_SET_PDEATHSIG)`);
elsewhere nothing is set."""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
from collections.abc import Callable

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _libc_prctl() -> Callable[..., int] | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # a C library without prctl
        return None


# Looked up once, here: `die_with_parent` also runs between a fork and its exec, where loading a library could
# deadlock on a lock that another thread held at the fork.
_prctl = _libc_prctl()


def die_with_parent(signum: int, parent_pid: int) -> bool:
    """Have Linux send this process `signum` when its parent ends; False when the parent, `parent_pid`, has ended
    already (it may have before the signal was set), and the caller should exit.

    Linux sends it when the parent's *thread* that started this process ends, even while the parent goes on: the
    parent should start it from a thread that lasts as long as itself, its main thread."""
    if _prctl is not None:
        zero = ctypes.c_ulong(0)
        if _prctl(_PR_SET_PDEATHSIG, ctypes.c_ulong(signum), zero, zero, zero) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    return os.getppid() == parent_pid


def child_dies_with_this_process(signum: int) -> Callable[[], None] | None:
    """A `subprocess.Popen` `preexec_fn` that has the child sent `signum` when this process ends. None where there is
    no such signal (not Linux), and off the main thread, whose end (not this process's) would send it."""
    if _prctl is None or threading.current_thread() is not threading.main_thread():
        return None
    parent_pid = os.getpid()

    def set_in_child() -> None:
        if not die_with_parent(signum, parent_pid):
            os._exit(1)

    return set_in_child


class HandlesStopSignals:
    """A context in which `_handle(signum, frame)` receives SIGINT and SIGTERM, the handlers before it restored at
    its end. Only on the main thread, where Python delivers signals; elsewhere it installs nothing."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)
    _previous: dict[int, object]

    def _handle(self, signum: int, frame: object) -> None:
        raise NotImplementedError

    def __enter__(self):
        self._previous = {}
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc: object) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
