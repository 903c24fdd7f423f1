"""Which processes run, read from /proc: the tests that check that a run's processes end with it."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path


def _stat(pid: int | str) -> list[str] | None:
    """Fields 3 on of proc(5)'s /proc/PID/stat (after the ")" that ends the command's name), None once it ended."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def start_time(pid: int) -> str | None:
    """When process `pid` started (proc(5)'s field 22), which tells it from a later process that gets its id."""
    fields = _stat(pid)
    return fields[19] if fields is not None else None


def descendants(pid: int) -> dict[int, str]:
    """The processes below `pid` (its children, theirs, ...), each with its `start_time`."""
    parents: dict[int, tuple[int, str]] = {}
    for entry in Path("/proc").glob("[0-9]*"):
        fields = _stat(entry.name)
        if fields is not None:
            parents[int(entry.name)] = (int(fields[1]), fields[19])  # the parent's id is field 4
    found, below = {}, [pid]
    while below:
        parent = below.pop()
        for child, (ppid, start) in parents.items():
            if ppid == parent:
                found[child] = start
                below.append(child)
    return found


def alive(pid: int, start: str) -> bool:
    """Whether process `pid`, started at `start`, still runs; a zombie has ended: only its exit status waits for a
    parent to read it."""
    fields = _stat(pid)
    return fields is not None and fields[19] == start and fields[0] != "Z"


def wait_until_ended(processes: dict[int, str], timeout_s: float) -> list[int]:
    """Wait until none of `processes` ({pid: start time}) runs, at most `timeout_s`; those still running."""
    deadline = time.monotonic() + timeout_s
    while (running := [pid for pid, start in processes.items() if alive(pid, start)]) and time.monotonic() < deadline:
        time.sleep(0.1)
    return running


def can_leave_sched_idle() -> bool:
    """Whether this user may move a thread from SCHED_IDLE back to normal (observer_process.run_normally): root may,
    most other users may not."""
    allowed: list[bool] = []

    def probe() -> None:  # on a thread of its own, which ends idle where it may not leave SCHED_IDLE
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            allowed.append(True)
        except PermissionError:
            allowed.append(False)

    if not hasattr(os, "SCHED_IDLE"):
        return False
    thread = threading.Thread(target=probe)
    thread.start()
    thread.join()
    return allowed[0]
