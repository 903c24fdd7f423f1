"""The viser app: keypoint clicking, ROI editing and live parameter sliders.

`workbench` starts it with `start(...)`, handing it what it drives: the keypoint session (robot, cameras, stored
captures, calibration), the parameter store the running pipeline reads each frame, and the files to save to.
"""

from __future__ import annotations

from pathlib import Path

import viser

from calibration_gui.app import AppFiles, CalibrationApp, ImagePlane
from calibration_gui.state import TUNABLES, Capture, KeypointSession, ParamStore, Tunable

__all__ = [
    "TUNABLES",
    "AppFiles",
    "CalibrationApp",
    "Capture",
    "ImagePlane",
    "KeypointSession",
    "ParamStore",
    "Tunable",
    "start",
]


def start(
    session: KeypointSession,
    store: ParamStore,
    files: AppFiles | None = None,
    urdf_path: Path | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
) -> CalibrationApp:
    """Serve the app on host:port (127.0.0.1 unless asked otherwise; port 0 picks a free one). Stop it with
    `app.server.stop()`; the URL is `http://{host}:{app.server.get_port()}`."""
    server = viser.ViserServer(host=host, port=port, label="hammer calibration", verbose=False)
    return CalibrationApp(server, session, store, files, urdf_path)
