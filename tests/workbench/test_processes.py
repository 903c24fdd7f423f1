"""Child processes that die with their parent: Linux's parent-death signal, which a SIGKILL of the parent sends too."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading

import pytest
from support.processes import alive, start_time, wait_until_ended

from workbench.processes import child_dies_with_this_process

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")


@linux_only
def test_a_child_started_with_it_is_killed_when_its_parent_is() -> None:
    # The parent starts a child that would sleep for a minute, says its id and sleeps itself.
    parent_code = (
        "import signal, subprocess, sys, time\n"
        "from workbench.processes import child_dies_with_this_process\n"
        "child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'],"
        " preexec_fn=child_dies_with_this_process(signal.SIGKILL))\n"
        "print(child.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        started = start_time(child)
        assert started is not None and alive(child, started)
        parent.kill()  # no orderly shutdown that could stop the child
        parent.wait()
        assert wait_until_ended({child: started}, timeout_s=10) == []
    finally:
        parent.kill()
        parent.wait()


def test_die_with_parent_says_whether_the_parent_is_the_one_given() -> None:
    code = (
        "import os, signal\n"
        "from workbench.processes import die_with_parent\n"
        "print(die_with_parent(signal.SIGTERM, os.getppid()), die_with_parent(signal.SIGTERM, os.getppid() + 1))\n"
    )
    printed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert printed.split() == ["True", "False"]


def test_no_parent_death_signal_is_set_off_the_main_thread() -> None:
    """The signal comes when the thread that started the child ends: a thread other than the main one may end long
    before its process."""
    off_main: list[object] = []
    thread = threading.Thread(target=lambda: off_main.append(child_dies_with_this_process(signal.SIGKILL)))
    thread.start()
    thread.join()
    assert off_main == [None]
    on_main = child_dies_with_this_process(signal.SIGKILL)
    assert callable(on_main) if sys.platform.startswith("linux") else on_main is None
