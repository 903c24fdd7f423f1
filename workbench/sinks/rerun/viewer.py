"""The Rerun web viewer as a child process bound to the address asked for (loopback by default)."""

from __future__ import annotations

import signal
import socket
import subprocess
import time
import urllib.parse
import urllib.request
from pathlib import Path

import rerun_cli

from workbench.processes import child_dies_with_this_process


def free_port(bind_ip: str) -> int:
    with socket.socket() as s:
        s.bind((bind_ip, 0))
        return s.getsockname()[1]


def start_web_viewer(bind_ip: str, web_port: int, grpc_url: str, timeout_s: float = 10.0) -> subprocess.Popen:
    """Host the web viewer with the Rerun CLI, which can bind `bind_ip`: `rr.serve_web_viewer` always binds 0.0.0.0.

    The binary is started directly, not through the `rerun` console script, so that terminating it stops the server.
    Started from the main thread, as in the sink's process, it is also killed when this process ends without
    terminating it (a SIGKILL; `child_dies_with_this_process`).
    """
    exe = Path(rerun_cli.__file__).parent / "rerun"
    cmd = [str(exe), "--serve-web", "--bind", bind_ip, "--web-viewer-port", str(web_port), grpc_url]
    preexec = child_dies_with_this_process(signal.SIGKILL)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=preexec)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"RerunSink: the web viewer exited with code {proc.returncode}: {' '.join(cmd)}")
        try:
            with urllib.request.urlopen(f"http://{bind_ip}:{web_port}/", timeout=1.0):
                return proc
        except OSError:
            time.sleep(0.05)
    proc.terminate()
    proc.wait(5)
    raise RuntimeError(f"RerunSink: the web viewer did not answer on {bind_ip}:{web_port} within {timeout_s} s")
