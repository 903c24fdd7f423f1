"""ObserverProcess: calls run in a child process with their arrays intact; errors, exits and closing are reported."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from support.processes import can_leave_sched_idle, start_time, wait_until_ended

from workbench.sinks import observer_process
from workbench.sinks.observer_process import ObserverProcess, ObserverProcessError, _Region, _serve


class Keeper:
    """Stands in for the Rerun sink: holds what it was given and writes a file when closed."""

    def __init__(self, closed_file: Path, fail_to_start: bool = False, start_delay_s: float = 0.0) -> None:
        if fail_to_start:
            raise ValueError("no viewer on that port")
        time.sleep(start_delay_s)
        self.closed_file = closed_file
        self.greeting = f"pid {os.getpid()}"
        self.total = 0.0

    def add(self, values: np.ndarray, scale: float, offset: float = 0.0) -> float:
        values *= scale  # in place: the arrays arrive writable
        self.total += float(values.sum()) + offset
        return self.total

    def echo(self, obj: object) -> object:
        return obj

    def fail(self) -> None:
        raise KeyError("frame 3 has no camera 'left'")

    def hang(self) -> None:
        time.sleep(600)

    def die(self) -> None:
        os._exit(3)

    def spin(self, seconds: float) -> None:
        end = time.process_time() + seconds
        while time.process_time() < end:
            pass

    def policies(self) -> tuple[int, int]:
        """The scheduling policy of this thread and of a thread it starts."""
        seen: list[int] = []
        worker = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))
        worker.start()
        worker.join()
        return os.sched_getscheduler(0), seen[0]

    def close(self) -> None:
        self.closed_file.write_text(f"{self.total}")


@pytest.fixture
def keeper(tmp_path: Path):
    proc = ObserverProcess(Keeper, tmp_path / "closed.txt", name="keeper", share=("greeting", "missing"))
    yield proc
    proc.close()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux's")
def test_an_idle_child_and_its_threads_run_under_sched_idle(tmp_path: Path) -> None:
    idle = ObserverProcess(Keeper, tmp_path / "closed.txt", idle=True)
    normal = ObserverProcess(Keeper, tmp_path / "closed_too.txt")
    try:
        assert idle.call("policies") == (os.SCHED_IDLE, os.SCHED_IDLE)
        assert normal.call("policies") == (os.sched_getscheduler(0),) * 2
    finally:
        idle.close()
        normal.close()


@pytest.mark.skipif(not can_leave_sched_idle(), reason="only a privileged user may leave SCHED_IDLE")
def test_an_idle_child_runs_normally_once_asked_to_stop_idling(tmp_path: Path) -> None:
    idle = ObserverProcess(Keeper, tmp_path / "closed.txt", idle=True)
    try:
        idle.stop_idling()
        assert idle.call("policies") == (os.SCHED_OTHER, os.SCHED_OTHER)
    finally:
        idle.close()


def test_calls_run_in_the_child_with_arrays_intact(keeper) -> None:
    assert keeper.attributes["greeting"] != f"pid {os.getpid()}"
    assert keeper.attributes["missing"] is None
    big = np.arange(3_000_000, dtype=np.float32)  # 12 MB: out-of-band buffers, not pickled in band
    assert keeper.call("add", big, 2.0) == pytest.approx(2.0 * float(big.sum()))
    assert big[1] == 1.0, "the caller's array is not changed"
    nested = {"a": (np.eye(3), [np.zeros((0, 3), np.float32), "text"]), "b": np.arange(5)[::2]}
    echoed = keeper.call("echo", nested)
    assert np.array_equal(echoed["a"][0], np.eye(3)) and echoed["a"][1][0].shape == (0, 3)
    assert echoed["a"][1][1] == "text" and np.array_equal(echoed["b"], [0, 2, 4])


def test_an_error_is_raised_for_its_call_and_the_child_goes_on(keeper) -> None:
    with pytest.raises(ObserverProcessError, match=r"keeper.fail: KeyError: .*no camera 'left'"):
        keeper.call("fail")
    assert keeper.call("add", np.ones(4), 1.0) == 4.0
    send = keeper.method("add")
    assert send(np.ones(2), 1.0) == 6.0
    assert send(np.ones(2), scale=2.0, offset=0.5) == 10.5, "keywords cross to the child"
    with pytest.raises(ObserverProcessError, match=r"keeper.add: TypeError: .*unexpected keyword argument 'shift'"):
        keeper.call("add", np.ones(1), 1.0, shift=1.0)


def test_close_closes_the_object_and_waits_for_the_child(tmp_path: Path) -> None:
    proc = ObserverProcess(Keeper, tmp_path / "closed.txt")
    proc.call("add", np.ones(3), 1.0)
    proc.close()
    assert (tmp_path / "closed.txt").read_text() == "3.0"
    assert not proc._process.is_alive()
    proc.close()
    with pytest.raises(ObserverProcessError, match="closed"):
        proc.call("add", np.ones(1), 1.0)


def test_the_object_is_closed_when_the_parent_goes_away(tmp_path: Path) -> None:
    proc = ObserverProcess(Keeper, tmp_path / "closed.txt")
    proc.call("add", np.ones(2), 1.0)
    proc._conn.close()  # what the child sees when the parent dies
    proc._process.join(30)
    assert (tmp_path / "closed.txt").read_text() == "2.0"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_the_object_is_closed_when_the_parent_is_killed_while_another_process_holds_its_pipe_open(
    tmp_path: Path,
) -> None:
    """No end of the pipe for the child to see: the parent-death signal tells it."""
    parent_code = (
        "import subprocess, sys, time\n"
        "from pathlib import Path\n"
        "import numpy as np\n"
        "from workbench.sinks.observer_process import ObserverProcess\n"
        "from tests.workbench.sinks.test_observer_process import Keeper\n"
        "proc = ObserverProcess(Keeper, Path(sys.argv[1]))\n"
        "proc.call('add', np.ones(2), 1.0)\n"
        "sleep = [sys.executable, '-c', 'import time; time.sleep(60)']\n"
        "holder = subprocess.Popen(sleep, pass_fds=[proc._conn.fileno()])\n"
        "print(proc._process.pid, holder.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    closed = tmp_path / "closed.txt"
    root = Path(__file__).parents[3]
    env = os.environ | {"PYTHONPATH": os.pathsep.join([str(root), str(root / "tests")])}  # the tests' import path
    parent = subprocess.Popen([sys.executable, "-c", parent_code, str(closed)], stdout=subprocess.PIPE, env=env)
    holder = None
    try:
        child, holder = (int(pid) for pid in parent.stdout.readline().split())
        started = start_time(child)
        assert started is not None
        parent.kill()
        parent.wait()
        assert wait_until_ended({child: started}, timeout_s=30) == []
        assert closed.read_text() == "2.0"
    finally:
        parent.kill()
        parent.wait()
        if holder is not None:
            os.kill(holder, signal.SIGKILL)


def test_a_sigterm_while_the_parent_lives_is_ignored(keeper, tmp_path: Path) -> None:
    """The parent decides when the child closes, as for Ctrl-C (e.g. a SIGTERM to the whole process group)."""
    os.kill(keeper._process.pid, signal.SIGTERM)
    time.sleep(0.5)
    assert keeper.call("add", np.ones(2), 1.0) == 2.0
    assert not (tmp_path / "closed.txt").exists()


def test_a_child_that_exits_fails_this_call_and_every_later_one(tmp_path: Path) -> None:
    proc = ObserverProcess(Keeper, tmp_path / "closed.txt", name="keeper")
    with pytest.raises(ObserverProcessError, match=r"keeper: the child process exited \(code 3\)"):
        proc.call("die")
    with pytest.raises(ObserverProcessError, match="exited"):
        proc.call("add", np.ones(1), 1.0)
    proc.close()


@pytest.fixture
def ram_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The shared files' folder, this test's own: the processes of the tests that pytest-xdist runs beside this one
    make and remove theirs in /dev/shm meanwhile."""
    folder = tmp_path / "ram"
    folder.mkdir()
    monkeypatch.setattr(observer_process, "_ram_dir", lambda: str(folder))
    return folder


def shared_files(folder: Path) -> set[str]:
    return {p.name for p in folder.glob("observer-*")}


def test_an_object_that_cannot_be_built_is_an_error_here(tmp_path: Path, ram_dir: Path) -> None:
    with pytest.raises(ObserverProcessError, match="keeper: could not start: ValueError: no viewer on that port"):
        ObserverProcess(Keeper, tmp_path / "closed.txt", fail_to_start=True, name="keeper")
    assert not shared_files(ram_dir)


def test_a_call_larger_than_the_shared_region_grows_it_and_no_file_is_left(tmp_path: Path, ram_dir: Path) -> None:
    proc = ObserverProcess(Keeper, tmp_path / "closed.txt")
    assert proc.call("add", np.ones(3), 1.0) == 3.0
    large = np.ones(12_000_000, np.float32)  # 48 MB: more than the first region
    assert proc.call("add", large, 1.0) == 3.0 + 12_000_000
    assert proc.call("add", np.full(2, 0.5), 1.0) == pytest.approx(3.0 + 12_000_001)
    assert Path(proc._region.path).parent == ram_dir and proc._region.generation == 2  # grown once, in this folder
    assert not shared_files(ram_dir), "each file's name is removed once the child has mapped it"
    proc.close()
    killed = ObserverProcess(Keeper, tmp_path / "closed2.txt")
    assert not shared_files(ram_dir), "the first file's name too, before any call"
    killed._process.kill()
    killed._process.join(10)
    assert not shared_files(ram_dir)
    with pytest.raises(ObserverProcessError, match="exited"):  # its recording could not be finished: say so
        killed.close()


def test_a_child_that_cannot_be_started_leaves_no_file(tmp_path: Path, ram_dir: Path, monkeypatch) -> None:
    def refuse(self) -> None:
        raise RuntimeError("the current process has not finished its bootstrapping phase")

    monkeypatch.setattr(mp.get_context("spawn").Process, "start", refuse)
    with pytest.raises(RuntimeError, match="bootstrapping"):
        ObserverProcess(Keeper, tmp_path / "closed.txt")
    assert not shared_files(ram_dir)


def test_the_object_is_closed_when_the_parent_goes_away_while_it_is_built(tmp_path: Path) -> None:
    context = mp.get_context("spawn")
    parent, child = context.Pipe()
    region = _Region()
    shared = (region.path, region.generation, region.size)
    args = (child, shared, Keeper, (tmp_path / "closed.txt",), {"start_delay_s": 1.0}, (), False)
    process = context.Process(target=_serve, args=args)
    process.start()
    child.close()
    parent.close()  # gone before the child's "ready"
    process.join(60)
    region.close()
    assert process.exitcode == 0
    assert (tmp_path / "closed.txt").read_text() == "0.0"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="the child's CPU time is read from /proc")
def test_the_childs_cpu_time_counts_what_it_ran_and_is_none_once_it_has_exited(tmp_path: Path) -> None:
    proc = ObserverProcess(Keeper, tmp_path / "closed.txt")
    before = proc.cpu_s()
    proc.call("spin", 0.3)
    after = proc.cpu_s()
    assert before is not None and after is not None
    assert 0.25 <= after - before <= 1.0  # clock ticks of 10 ms, and the call's own unpickling
    proc.close()
    assert proc.cpu_s() is None


def test_kill_ends_a_child_stuck_in_a_call_and_fails_the_waiting_call(tmp_path: Path) -> None:
    stuck = ObserverProcess(Keeper, tmp_path / "closed.txt", name="stuck")
    errors: list[BaseException] = []

    def call_that_never_returns() -> None:
        try:
            stuck.call("spin", 600.0)
        except ObserverProcessError as e:
            errors.append(e)

    waiting = threading.Thread(target=call_that_never_returns)
    waiting.start()
    time.sleep(0.5)
    child = {stuck._process.pid: start_time(stuck._process.pid)}
    stuck.kill()
    waiting.join(10)
    assert not waiting.is_alive() and len(errors) == 1, errors
    assert wait_until_ended(child, 5) == []
    assert not (tmp_path / "closed.txt").exists(), "killed, not closed"
    with pytest.raises(ObserverProcessError):
        stuck.call("echo", 1)


def test_a_call_with_a_timeout_that_overruns_it_kills_the_child_and_says_so(tmp_path: Path) -> None:
    stuck = ObserverProcess(Keeper, tmp_path / "closed.txt", name="stuck")
    assert stuck.call("echo", 7, timeout_s=30.0) == 7  # one that answers in time is a plain call
    child = {stuck._process.pid: start_time(stuck._process.pid)}
    t0 = time.monotonic()
    with pytest.raises(ObserverProcessError, match=r"stuck\.spin: no answer within 0\.5 s; the child was killed"):
        stuck.call("spin", 600.0, timeout_s=0.5)
    assert time.monotonic() - t0 < 10.0
    assert wait_until_ended(child, 5) == []
    with pytest.raises(ObserverProcessError, match="killed"):
        stuck.call("echo", 1)
    stuck.close()  # closing what was killed is a no-op


def test_a_close_bounded_by_a_call_timeout_kills_a_child_whose_close_hangs(tmp_path: Path) -> None:
    closed_file = tmp_path / "closed.txt"
    hanging = ObserverProcess(Keeper, closed_file, name="hanging")
    t0 = time.monotonic()
    with pytest.raises(ObserverProcessError, match=r"hanging.hang: no answer within 0\.5 s"):
        hanging.close("hang", call_timeout_s=0.5)
    assert time.monotonic() - t0 < 10.0 and hanging._process.exitcode is not None
    assert not closed_file.exists(), "killed, not closed"
