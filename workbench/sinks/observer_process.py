"""An object (the Rerun sink) run in a child process, so that its work takes neither the pipeline's GIL nor its time.

On a thread of the pipeline's process, the Rerun sink slowed the pipeline's step (docs/experiments/performance.md):
the sink's Python side (arrow conversions of a frame's images and clouds) holds the GIL while the pipeline's Python
glue waits for it. In its own process it has its own interpreter and only shares the cores.

`ObserverProcess(make, *args, **kwargs)` builds `make(*args, **kwargs)` in a child started with "spawn" (no fork of
a process that has torch and Open3D threads) and forwards method calls to it: `call(name, *args)` pickles the
arguments with protocol 5, the numpy arrays' buffers out of band, and waits until the child has run the method, so
an error is raised for the call that caused it. Calls are serialised by a lock, so the GUI's thread may call the
child between two frames of the loop's thread.

The buffers travel through a file in RAM (/dev/shm) that both processes map, copied in by the parent and out by
the child: one copy on each side, a fraction of what the pipe itself cost, whose reader copies each message three
times (docs/experiments/performance.md). A call waits for the child's answer before the next is sent, so one region
serves every call; it grows (a new file) when a call needs more. The child removes a file's name as soon as it has
mapped it (the first one as it starts), so none is left behind however either process ends.

The child ignores Ctrl-C (the parent decides when it closes) and closes its object when the parent goes away
without calling `close()`, so a recording is finished whenever the parent stops, normally or not: it sees the pipe
close, or gets the parent-death signal (SIGTERM; workbench/processes.py) where a process that inherited the parent's
end of the pipe keeps it open. A SIGTERM while the parent lives is ignored like Ctrl-C.
"""

from __future__ import annotations

import mmap
import multiprocessing as mp
import os
import pickle
import signal
import tempfile
import threading
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from workbench.processes import die_with_parent


class ObserverProcessError(RuntimeError):
    """The child raised (its exception type and message are in the text), could not start, or has exited."""


def _remote_error(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


def _ram_dir() -> str | None:
    """/dev/shm where there is one (RAM), else the temporary folder's default."""
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None


class _Region:
    """The parent's side of the shared file: written with a call's buffers, replaced by a larger one when needed."""

    def __init__(self, size: int = 32 << 20) -> None:
        self.path: str | None = None
        self.size = 0
        self.generation = 0  # which file: a new name could repeat an old, unlinked one
        self._map: mmap.mmap | None = None
        self._grow(size)

    def _grow(self, size: int) -> None:
        self.close()
        fd, self.path = tempfile.mkstemp(prefix="observer-", dir=_ram_dir())
        try:
            os.ftruncate(fd, size)
            self._map = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        self.size = size
        self.generation += 1

    def write(self, views: Sequence[memoryview]) -> list[tuple[int, int]]:
        """Copy `views` in, one after the other; (offset, size) of each."""
        total = sum(v.nbytes for v in views)
        if total > self.size:
            self._grow(max(total, 2 * self.size))
        assert self._map is not None
        spans, offset = [], 0
        for view in views:
            # NumPy's copy releases the GIL; the mmap's slice assignment holds it through the memcpy, stalling the
            # pipeline's thread (docs/experiments/performance.md).
            np.frombuffer(self._map, np.uint8, view.nbytes, offset)[:] = np.frombuffer(view, np.uint8)
            spans.append((offset, view.nbytes))
            offset += view.nbytes
        return spans

    def close(self) -> None:
        if self._map is not None:
            self._map.close()
            self._map = None
        if self.path is not None:  # the child never mapped it
            Path(self.path).unlink(missing_ok=True)


class _RegionReader:
    """The child's side: maps whichever file the parent names and removes its name (both have it mapped then, and
    the mappings outlive the name), and copies the buffers out of it."""

    def __init__(self) -> None:
        self.generation = 0
        self._map: mmap.mmap | None = None

    def map(self, path: str, generation: int, size: int) -> None:
        if generation != self.generation:
            self.close()
            with open(path, "r+b") as f:
                self._map = mmap.mmap(f.fileno(), size)
            Path(path).unlink(missing_ok=True)
            self.generation = generation

    def read(self, path: str, generation: int, size: int, spans: Sequence[tuple[int, int]]) -> list[np.ndarray]:
        self.map(path, generation, size)
        view = memoryview(self._map)
        try:
            # Copies: the object may keep what it was given (Rerun's batcher holds arrow buffers until it flushes),
            # and the next call overwrites the file.
            return [np.frombuffer(view, np.uint8, n, o).copy() for o, n in spans]
        finally:
            view.release()

    def close(self) -> None:
        if self._map is not None:
            self._map.close()
            self._map = None


def _send(conn: Connection, region: _Region, message: tuple) -> None:
    """`message` pickled, its contiguous buffers (numpy arrays) through `region`."""
    buffers: list[pickle.PickleBuffer] = []
    header = pickle.dumps(message, protocol=5, buffer_callback=buffers.append)
    spans = region.write([b.raw() for b in buffers])
    conn.send_bytes(header)
    conn.send((region.path, region.generation, region.size, spans))


def _receive(conn: Connection, reader: _RegionReader) -> tuple:
    header = conn.recv_bytes()
    path, generation, size, spans = conn.recv()
    return pickle.loads(header, buffers=reader.read(path, generation, size, spans))


def run_when_idle() -> None:
    """Schedule the calling thread, and the threads it starts from then on, only on CPU time no other thread wants:
    Linux's SCHED_IDLE, which also gives the core back as soon as another thread wakes (nice 19 where the OS has no
    SCHED_IDLE). With the sink's process at nice 10 the pipeline's parallel stages still waited for the core the
    sink held; under SCHED_IDLE the replayed live loop runs faster (docs/experiments/performance.md)."""
    if hasattr(os, "SCHED_IDLE"):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    else:
        os.nice(19)


def run_normally(pid: int) -> None:
    """Undo `run_when_idle` for every thread of process `pid`, once nothing is left to leave time to (the pipeline
    has stopped or is gone), so that a loaded machine does not hold up the end of a recording. Only where the OS lets
    a thread leave SCHED_IDLE: with CAP_SYS_NICE (root), or a RLIMIT_NICE of 20; elsewhere it stays idle."""
    if not hasattr(os, "SCHED_IDLE"):
        return  # nice 19 cannot be undone either
    try:
        threads = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return
    for tid in threads:
        try:
            os.sched_setscheduler(int(tid), os.SCHED_OTHER, os.sched_param(0))
        except ProcessLookupError:  # a thread that has just ended
            continue
        except PermissionError:
            return


class _ParentGone(BaseException):
    """Ends the child's wait for the next call once the parent-death signal came (not an Exception: no method's
    error handling catches it)."""


class _Parent:
    """The child's side of the parent-death signal: SIGTERM when the parent ends (`die_with_parent`), set up first
    thing, as the parent may already be gone. While the child waits for a call (`waiting`), the signal ends the wait;
    otherwise the child sees `gone` once its call returns."""

    def __init__(self) -> None:
        parent = mp.parent_process()
        self.pid = parent.pid if parent is not None else os.getppid()
        self.waiting = False
        # The handler first: the signal's default action would end the child before it closes its object.
        signal.signal(signal.SIGTERM, self._on_sigterm)
        self.gone = not die_with_parent(signal.SIGTERM, self.pid)

    def _on_sigterm(self, _signum: int, _frame: object) -> None:
        if os.getppid() == self.pid:  # sent by another process, or the parent's starting thread ended: it lives
            return
        self.gone = True
        if self.waiting:
            self.waiting = False
            raise _ParentGone


def _serve(
    conn: Connection,
    region: tuple[str, int, int],
    make: Callable[..., Any],
    args: tuple,
    kwargs: dict,
    share: Sequence[str],
    idle: bool,
) -> None:
    """The child: map the region (`(path, generation, size)`), build the object, then run the calls the parent sends
    until told to stop or the parent is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = _Parent()
    reader = _RegionReader()
    reader.map(*region)  # also when the parent is gone already: that removes the file's name
    try:
        if parent.gone:
            return
        if idle:
            run_when_idle()
        try:
            obj = make(*args, **kwargs)
        except Exception as e:
            _reply(conn, ("failed", _remote_error(e)))
            return
        ready = _reply(conn, ("ready", {name: getattr(obj, name, None) for name in share}))
        # The parent went away without close(), at any point after the object was built: finish what it holds.
        if (not ready or _run_calls(conn, reader, obj, parent)) and hasattr(obj, "close"):
            if idle:
                run_normally(os.getpid())
            obj.close()
    finally:
        reader.close()


def _run_calls(conn: Connection, reader: _RegionReader, obj: Any, parent: _Parent) -> bool:
    """Run the calls the parent sends on `obj` until it says stop or is gone; whether `obj` is left to close (the
    parent went away without calling its close())."""
    closed = False
    try:
        while True:
            parent.waiting = True
            try:
                if parent.gone:
                    break
                method, call_args, call_kwargs = _receive(conn, reader)
            except (EOFError, OSError):
                break
            finally:
                parent.waiting = False
            if method is None:
                _reply(conn, ("ok", None))
                return False
            try:
                answer = ("ok", getattr(obj, method)(*call_args, **call_kwargs))
            except Exception as e:
                answer = ("error", _remote_error(e))
            closed = closed or (method == "close" and answer[0] == "ok")
            if not _reply(conn, answer):
                break
    except _ParentGone:
        pass
    return not closed


def _reply(conn: Connection, message: tuple) -> bool:
    """Send `message` to the parent; False when the parent is gone."""
    try:
        conn.send(message)
    except (EOFError, OSError):
        return False
    return True


class ObserverProcess:
    """Proxy of an object built and run in a child process; see the module's docstring.

    `share` names attributes of the object that are read once it is built (e.g. the sink's `viewer_url`) and are
    then available in `attributes`. With `idle` the child runs on the time the pipeline leaves (`run_when_idle`):
    for an observer that must not take the cores from the pipeline, the sink; until `stop_idling()` or `close()`.
    """

    def __init__(
        self,
        make: Callable[..., Any],
        /,
        *args: Any,
        name: str = "observer",
        share: Sequence[str] = (),
        idle: bool = False,
        start_timeout_s: float = 120.0,
        **kwargs: Any,
    ) -> None:
        context = mp.get_context("spawn")
        self.name = name
        self._idle = idle
        self._conn, child_conn = context.Pipe()
        self._region = _Region()
        region = (self._region.path, self._region.generation, self._region.size)
        self._process = context.Process(
            target=_serve, args=(child_conn, region, make, args, kwargs, tuple(share), idle), name=name, daemon=True
        )
        self._lock = threading.Lock()
        self._gone: str | None = None
        # A child that cannot be started (e.g. while this process is itself being spawned) or that fails to build
        # its object never maps the file, or maps it and is gone: either way it is removed here.
        try:
            try:
                self._process.start()
            finally:
                child_conn.close()
            self.attributes: dict[str, Any] = self._started(start_timeout_s)
        except BaseException:
            self._region.close()
            self._conn.close()
            raise

    def _started(self, timeout_s: float) -> dict[str, Any]:
        """The attributes the child reports once its object is built; ObserverProcessError when it is not."""
        if not self._conn.poll(timeout_s):
            self._process.kill()
            raise ObserverProcessError(f"{self.name}: the child process did not start within {timeout_s:.0f} s")
        try:
            status, value = self._conn.recv()
        except (EOFError, OSError) as e:
            self._process.join(5)
            code = self._exit_code()
            raise ObserverProcessError(f"{self.name}: the child process exited while starting (code {code})") from e
        if status == "failed":
            self._process.join(5)
            raise ObserverProcessError(f"{self.name}: could not start: {value}")
        return value

    def _exit_code(self) -> int | None:
        self._process.join(0.5)
        return self._process.exitcode

    def call(self, method: str, *args: Any, timeout_s: float | None = None, **kwargs: Any) -> Any:
        """Run `method(*args, **kwargs)` on the child's object and return its value; raises ObserverProcessError when
        it raised there, and on every call once the child has exited. With `timeout_s` (this call's own, never passed
        on), a call that has not returned by then ends the child (`kill`) and raises: for a child whose work may be
        lost, stuck behind what it serves."""
        overran = False
        with self._lock:
            if self._gone is not None:
                raise ObserverProcessError(self._gone)
            try:
                _send(self._conn, self._region, (method, args, kwargs))
                if timeout_s is not None and not self._conn.poll(timeout_s):
                    overran = True
                else:
                    status, value = self._conn.recv()
            except (EOFError, OSError) as e:
                self._gone = f"{self.name}: the child process exited (code {self._exit_code()})"
                raise ObserverProcessError(self._gone) from e
        if overran:
            self.kill()
            raise ObserverProcessError(f"{self.name}.{method}: no answer within {timeout_s:g} s; the child was killed")
        if status == "error":
            raise ObserverProcessError(f"{self.name}.{method}: {value}")
        return value

    def cpu_s(self) -> float | None:
        """CPU time (user + system, all its threads) the child has used so far [s]; None where the OS does not say
        (it is read from /proc) or once the child has exited (its process id may then be another process's)."""
        if self._process.pid is None or self._process.exitcode is not None:
            return None
        try:
            fields = Path(f"/proc/{self._process.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            return None
        # After the ")" that ends the command's name: state is field 3 of proc(5), utime and stime fields 14 and 15.
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stop_idling(self) -> None:
        """Have the child run like any process from now on (`run_normally`), e.g. once the pipeline stops: what the
        child has still to do is then what the caller waits for."""
        # While the child has not exited, its process id is still its own (cpu_s).
        if self._idle and self._process.pid is not None and self._process.exitcode is None:
            run_normally(self._process.pid)

    def method(self, name: str) -> Callable[..., Any]:
        """`call(name, ...)` as a function, e.g. an observer for the live loop or a GUI callback."""
        return lambda *args, **kwargs: self.call(name, *args, **kwargs)

    def close(self, method: str | None = "close", timeout_s: float = 60.0, call_timeout_s: float | None = None) -> None:
        """Call `method` on the child's object (when given; bounded by `call_timeout_s` as `call` bounds a call),
        stop the child and wait for it. Safe to call twice."""
        self.stop_idling()
        try:
            if self._gone is None and method is not None:
                self.call(method, timeout_s=call_timeout_s)
        finally:
            self._stop(timeout_s)

    def kill(self) -> None:
        """End the child at once (SIGKILL), also while a call waits for it: for one whose work may be lost, stuck in a
        call that does not return (the live view behind a viewer that reads no more). Its own children end with it
        (their parent-death signal); a call waiting for it raises ObserverProcessError."""
        self._process.kill()
        self._process.join(5)
        with self._lock:
            self._gone = self._gone or f"{self.name}: killed"
            self._conn.close()
            self._region.close()

    def _stop(self, timeout_s: float) -> None:
        with self._lock:
            if self._gone is None:
                try:
                    _send(self._conn, self._region, (None, (), {}))
                    self._conn.recv()
                except (EOFError, OSError):
                    pass
                self._gone = f"{self.name}: closed"
            self._conn.close()
            self._region.close()
        self._process.join(timeout_s)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(5)
