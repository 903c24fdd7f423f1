"""An object (the Rerun sink) run in a child process, so that its work takes neither the pipeline's GIL nor its time.

On 2 cores, the Rerun sink on a thread of the pipeline's process slowed the pipeline's step from ~95 to ~150 ms:
the sink's Python side (arrow conversions of ~20 MB of images and clouds per frame) holds the GIL while the
pipeline's Python glue waits for it. In its own process it has its own interpreter and only shares the cores.

`ObserverProcess(make, *args, **kwargs)` builds `make(*args, **kwargs)` in a child started with "spawn" (no fork of
a process that has torch and Open3D threads) and forwards method calls to it: `call(name, *args)` pickles the
arguments with protocol 5, sends the numpy arrays' buffers out of band over a pipe (no copy into the pickle), and
waits until the child has run the method, so an error is raised for the call that caused it. Calls are serialised
by a lock, so the GUI's thread may call the child between two frames of the loop's thread.

The child ignores Ctrl-C (the parent decides when it closes) and closes its object when the parent goes away
without calling `close()`, so a recording is finished whenever the parent stops, normally or not.
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
import signal
import threading
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any


class ObserverProcessError(RuntimeError):
    """The child raised (its exception type and message are in the text), could not start, or has exited."""


def _remote_error(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


def _send(conn: Connection, message: tuple) -> None:
    """`message` as one pickle with its contiguous buffers (numpy arrays) sent after it, each as they are."""
    buffers: list[pickle.PickleBuffer] = []
    header = pickle.dumps(message, protocol=5, buffer_callback=buffers.append)
    views = [b.raw() for b in buffers]
    conn.send((len(header), [v.nbytes for v in views]))
    conn.send_bytes(header)
    for view in views:
        conn.send_bytes(view)


def _receive(conn: Connection) -> tuple:
    header_size, sizes = conn.recv()
    header = bytearray(header_size)
    conn.recv_bytes_into(header)
    buffers = []
    for size in sizes:
        buffer = bytearray(size)  # writable: the arrays unpickled on top of it are writable, as they were
        conn.recv_bytes_into(buffer)
        buffers.append(buffer)
    return pickle.loads(header, buffers=buffers)


def _serve(conn: Connection, make: Callable[..., Any], args: tuple, kwargs: dict, share: Sequence[str]) -> None:
    """The child: build the object, then run the calls the parent sends until told to stop or the parent is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        obj = make(*args, **kwargs)
    except Exception as e:
        conn.send(("failed", _remote_error(e)))
        return
    conn.send(("ready", {name: getattr(obj, name, None) for name in share}))
    closed = False
    while True:
        try:
            method, call_args = _receive(conn)
        except (EOFError, OSError):  # the parent went away without close(): finish what the object holds
            if not closed and hasattr(obj, "close"):
                obj.close()
            return
        if method is None:
            conn.send(("ok", None))
            return
        try:
            value = getattr(obj, method)(*call_args)
            closed = closed or method == "close"
            conn.send(("ok", value))
        except Exception as e:
            conn.send(("error", _remote_error(e)))


class ObserverProcess:
    """Proxy of an object built and run in a child process; see the module's docstring.

    `share` names attributes of the object that are read once it is built (e.g. the sink's `viewer_url`) and are
    then available in `attributes`.
    """

    def __init__(
        self,
        make: Callable[..., Any],
        /,
        *args: Any,
        name: str = "observer",
        share: Sequence[str] = (),
        start_timeout_s: float = 120.0,
        **kwargs: Any,
    ) -> None:
        context = mp.get_context("spawn")
        self.name = name
        self._conn, child_conn = context.Pipe()
        self._process = context.Process(
            target=_serve, args=(child_conn, make, args, kwargs, tuple(share)), name=name, daemon=True
        )
        self._process.start()
        child_conn.close()
        self._lock = threading.Lock()
        self._gone: str | None = None
        if not self._conn.poll(start_timeout_s):
            self._process.kill()
            raise ObserverProcessError(f"{name}: the child process did not start within {start_timeout_s:.0f} s")
        try:
            status, value = self._conn.recv()
        except (EOFError, OSError) as e:
            self._process.join(5)
            raise ObserverProcessError(
                f"{name}: the child process exited while starting (code {self._exit_code()})"
            ) from e
        if status == "failed":
            self._process.join(5)
            raise ObserverProcessError(f"{name}: could not start: {value}")
        self.attributes: dict[str, Any] = value

    def _exit_code(self) -> int | None:
        self._process.join(0.5)
        return self._process.exitcode

    def call(self, method: str, *args: Any) -> Any:
        """Run `method(*args)` on the child's object and return its value; raises ObserverProcessError when it
        raised there, and on every call once the child has exited."""
        with self._lock:
            if self._gone is not None:
                raise ObserverProcessError(self._gone)
            try:
                _send(self._conn, (method, args))
                status, value = self._conn.recv()
            except (EOFError, OSError) as e:
                self._gone = f"{self.name}: the child process exited (code {self._exit_code()})"
                raise ObserverProcessError(self._gone) from e
        if status == "error":
            raise ObserverProcessError(f"{self.name}.{method}: {value}")
        return value

    def method(self, name: str) -> Callable[..., Any]:
        """`call(name, ...)` as a function, e.g. an observer for the live loop or a GUI callback."""
        return lambda *args: self.call(name, *args)

    def close(self, method: str | None = "close", timeout_s: float = 60.0) -> None:
        """Call `method` on the child's object (when given), stop the child and wait for it. Safe to call twice."""
        try:
            if self._gone is None and method is not None:
                self.call(method)
        finally:
            self._stop(timeout_s)

    def _stop(self, timeout_s: float) -> None:
        with self._lock:
            if self._gone is None:
                try:
                    _send(self._conn, (None, ()))
                    self._conn.recv()
                except (EOFError, OSError):
                    pass
                self._gone = f"{self.name}: closed"
            self._conn.close()
        self._process.join(timeout_s)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(5)
