"""The Rerun web viewer as a child process bound to the address asked for (loopback by default), behind a page that
opens it at a frame."""

from __future__ import annotations

import http.server
import shutil
import signal
import socket
import subprocess
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import rerun_cli

from workbench.processes import child_dies_with_this_process

FRAME_LINK_SCRIPT = Path(__file__).with_name("frame_link.js")
# What the front passes on from the Rerun CLI's answers: the wasm's loader reads `rerun-final-length` for its progress.
PASSED_HEADERS = ("Content-Type", "Content-Length", "Content-Encoding", "Cache-Control", "rerun-final-length")


def free_port(bind_ip: str) -> int:
    with socket.socket() as s:
        s.bind((bind_ip, 0))
        return s.getsockname()[1]


def url_at_frame(viewer_url: str, frame: int, timeline: str = "frame") -> str:
    """The viewer's URL opening the run paused at `frame` on `timeline`, for a page served by `WebViewer`."""
    return f"{viewer_url}&{urllib.parse.urlencode({'frame': frame, 'timeline': timeline})}"


class WebViewer:
    """The Rerun web viewer for one gRPC stream, served on `bind_ip:web_port`.

    The Rerun CLI hosts the viewer on a private port of the same address (it can bind `bind_ip`:
    `rr.serve_web_viewer` always binds 0.0.0.0). In front of it a small HTTP server passes every file on, adding to
    the page a script (`frame_link.js`) that moves the time cursor to the frame a `frame` query names: Rerun 0.41's
    viewer ignores a `#when=` fragment on a live stream's URL, and its page has no option for it.

    The CLI's binary is started directly, not through the `rerun` console script, so that terminating it stops the
    server. Started from the main thread, as in the sink's process, it is also killed when this process ends without
    terminating it (a SIGKILL; `child_dies_with_this_process`).
    """

    def __init__(self, bind_ip: str, web_port: int, grpc_url: str, timeout_s: float = 10.0) -> None:
        self.url = f"http://{bind_ip}:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"
        cli_port = free_port(bind_ip)
        self._cli_base = f"http://{bind_ip}:{cli_port}"
        exe = Path(rerun_cli.__file__).parent / "rerun"
        cmd = [str(exe), "--serve-web", "--bind", bind_ip, "--web-viewer-port", str(cli_port), grpc_url]
        preexec = child_dies_with_this_process(signal.SIGKILL)
        self._cli = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=preexec)
        try:
            page = self._wait_for_page(cmd, timeout_s)
            self._front = http.server.ThreadingHTTPServer((bind_ip, web_port), _front_handler(self._cli_base, page))
        except BaseException:
            self._stop_cli()
            raise
        self._front.daemon_threads = True
        threading.Thread(target=self._front.serve_forever, name="rerun-web-front", daemon=True).start()

    def _wait_for_page(self, cmd: list[str], timeout_s: float) -> bytes:
        """The CLI's page with the frame-link script added after the viewer's own, once the CLI answers."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._cli.poll() is not None:
                code = self._cli.returncode
                raise RuntimeError(f"RerunSink: the web viewer exited with code {code}: {' '.join(cmd)}")
            try:
                with urllib.request.urlopen(f"{self._cli_base}/", timeout=1.0) as response:
                    page = response.read()
                break
            except OSError:
                time.sleep(0.05)
        else:
            raise RuntimeError(f"RerunSink: the web viewer did not answer on {self._cli_base} within {timeout_s} s")
        viewer_script = b'<script src="re_viewer.js"></script>'
        if viewer_script not in page:
            raise RuntimeError(f"RerunSink: the Rerun web viewer's page has no {viewer_script.decode()}: a new layout")
        return page.replace(viewer_script, viewer_script + b'\n<script src="frame_link.js"></script>', 1)

    def stop(self) -> None:
        """Close the front and stop the CLI. Safe to call twice."""
        self._front.shutdown()
        self._front.server_close()
        self._stop_cli()

    def _stop_cli(self) -> None:
        if self._cli.poll() is None:
            self._cli.terminate()
            try:
                self._cli.wait(5)
            except subprocess.TimeoutExpired:  # e.g. on a loaded machine: it has the SCHED_IDLE of the sink's process
                self._cli.kill()
                self._cli.wait()


def _front_handler(cli_base: str, page: bytes) -> type[http.server.BaseHTTPRequestHandler]:
    script = FRAME_LINK_SCRIPT.read_bytes()

    class FrontHandler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            path = urllib.parse.urlsplit(self.path).path
            if path in ("/", "/index.html"):
                self._send(page, "text/html; charset=utf-8")
            elif path == "/frame_link.js":
                self._send(script, "text/javascript")
            else:
                self._pass_on()

        def _send(self, body: bytes, content_type: str) -> None:
            self.send_response(200)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def _pass_on(self) -> None:
            try:
                upstream = urllib.request.urlopen(cli_base + self.path, timeout=30)
            except urllib.error.HTTPError as error:
                self.send_error(error.code)
                return
            except OSError as error:  # the CLI stopped or does not answer
                self.send_error(502, f"the Rerun web viewer does not answer: {error}")
                return
            with upstream:
                self.send_response(upstream.status)
                for name in PASSED_HEADERS:
                    if upstream.headers.get(name) is not None:
                        self.send_header(name, upstream.headers[name])
                self.end_headers()
                try:
                    shutil.copyfileobj(upstream, self.wfile, 1 << 20)
                except ConnectionError:  # the page went away mid-file: nothing to tell it
                    pass

        def log_message(self, format: str, *args) -> None:
            """Quiet: the run's own output is its progress."""

    return FrontHandler
