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
from calibration_gui.state import Capture, KeypointSession, ParamStore
from pipeline.config import TUNABLES, ConfigError, Tunable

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
    """Serve the app on host:port (port 0 picks a free one); open `app.url`, stop it with `app.stop()`.

    A taken port is an error, not the next free one (viser's own choice): a user typing the usual address would
    reach another process's app. The app changes a running pipeline and has no access control of its own, so
    beyond loopback it is served through a token proxy (calibration_gui/remote.py): `app.url` carries the token,
    and a request without it is refused."""
    if port and _port_taken(host, port):
        raise AppStartError(f"{host}:{port} is taken (another app or run?): stop it, or give another port (0: any)")
    remote = not ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    server = viser.ViserServer(host="127.0.0.1" if remote else host, port=0 if remote else port,
                               label="hammer calibration", verbose=False)  # fmt: skip
    if not remote and port and server.get_port() != port:  # another process took it since the check
        server.stop()
        raise AppStartError(f"{host}:{port} was taken while the app started: give another port (0: any)")
    app = CalibrationApp(server, session, store, files, urdf_path)
    if remote:
        from calibration_gui.remote import TokenProxy, new_token

        try:
            app.proxy = TokenProxy(host, port, server.get_port(), new_token())
        except OSError as e:
            app.stop()
            raise AppStartError(f"{host}:{port}: cannot serve the app there ({e.strerror})") from None
        app.url = app.proxy.url
    return app
