"""The viser app: keypoint clicking, ROI editing and live parameter sliders.

`workbench` starts it with `start(...)`, handing it what it drives: the keypoint session (robot, cameras, stored
captures, calibration), the parameter store the running pipeline reads each frame, and the files to save to.
"""

from __future__ import annotations

import ipaddress
import socket
from pathlib import Path

import viser

from calibration_gui.app import AppFiles, CalibrationApp, ImagePlane
from calibration_gui.state import TUNABLES, Capture, KeypointSession, ParamStore, Tunable
from pipeline.config import ConfigError

__all__ = [
    "TUNABLES",
    "AppFiles",
    "AppStartError",
    "CalibrationApp",
    "Capture",
    "ImagePlane",
    "KeypointSession",
    "ParamStore",
    "Tunable",
    "start",
]


class AppStartError(ConfigError):
    """The app cannot be served as asked (its port is taken, or an address it must not be served on): an argument
    error, reported as the CLI reports a bad parameter."""


def _port_taken(host: str, port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


def start(
    session: KeypointSession,
    store: ParamStore,
    files: AppFiles | None = None,
    urdf_path: Path | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
) -> CalibrationApp:
    """Serve the app on host:port (port 0 picks a free one). Stop it with `app.server.stop()`; the URL is
    `http://{host}:{app.server.get_port()}`.

    A taken port is an error, not the next free one (viser's own choice): a user typing the usual address would
    reach another process's app. The app changes a running pipeline and has no access control, so it is served on
    loopback only; from another machine, through an SSH tunnel."""
    if not ipaddress.ip_address(socket.gethostbyname(host)).is_loopback:
        raise AppStartError(
            f"--host {host}: the app changes the running pipeline and has no access control, so it is served on "
            f"127.0.0.1 only; from another machine use an SSH tunnel (ssh -L {port or 8080}:127.0.0.1:"
            f"{port or 8080} THIS-HOST)"
        )
    if port and _port_taken(host, port):
        raise AppStartError(f"{host}:{port} is taken (another app or run?): stop it, or give another port (0: any)")
    server = viser.ViserServer(host=host, port=port, label="hammer calibration", verbose=False)
    if port and server.get_port() != port:  # another process took it since the check
        server.stop()
        raise AppStartError(f"{host}:{port} was taken while the app started: give another port (0: any)")
    return CalibrationApp(server, session, store, files, urdf_path)
