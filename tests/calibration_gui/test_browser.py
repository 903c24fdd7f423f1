"""The app in a real headless Chromium (Debian's /usr/bin/chromium driven by pip's playwright, WebGL by SwiftShader):
a click on the image stores a keypoint at the pixel clicked; a tuning slider moved in the page changes the running
pipeline's next result."""

from __future__ import annotations

import itertools
import os
import re
import threading
import time
import urllib.parse

import numpy as np
import pytest
from support.frames import a_frame_later

from calibration_gui import TUNABLES, Capture, KeypointSession, ParamStore, start
from pipeline.calibration import CameraCalibration, KeypointModel
from pipeline.config import RobotCalibration
from pipeline.geometry import invert, look_at, make_T
from pipeline.robot import Robot
from workbench.sinks.rerun.viewer import url_at_frame

pytestmark = pytest.mark.slow


def wait_for(predicate, timeout_s: float = 20.0, what: str = "condition") -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def view_settled(reports, canvas, client, position: np.ndarray, forward: np.ndarray) -> bool:
    """Whether the page has reported a view at `position` looking along `forward` and held it for 0.5 s, with its
    canvas's shape: the server's copy of the view changes the moment it is set, the page applies it over a few
    frames, and a fixed wait once let CI click a view that was not yet the one set (20 image pixels off)."""
    if not reports:
        return False
    t, seen_position, seen_forward = reports[-1]
    if time.monotonic() - t < 0.5 or not np.allclose(seen_position, position, atol=1e-3):
        return False
    if seen_forward @ forward < 0.9999:
        return False
    box, cam = canvas.bounding_box(), client.camera
    return abs(box["width"] / box["height"] - cam.image_width / cam.image_height) < 1e-2


def screen_point(canvas, camera, p_world: np.ndarray) -> tuple[float, float]:
    """Where the page draws a scene point (aux frame), in page coordinates, for the view `camera` reports."""
    import viser.transforms as vtf

    T_world_view = vtf.SE3.from_rotation_and_translation(vtf.SO3(np.asarray(camera.wxyz)), np.asarray(camera.position))
    p = T_world_view.inverse().apply(p_world)  # OpenCV view frame: x right, y down, z forward
    f = 0.5 * camera.image_height / np.tan(camera.fov / 2)
    box = canvas.bounding_box()
    scale = box["height"] / camera.image_height
    return box["x"] + box["width"] / 2 + f * p[0] / p[2] * scale, box["y"] + box["height"] / 2 + f * p[1] / p[2] * scale


def report_views(client) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """A list the page's view reports are appended to: (when, position, forward axis)."""
    import viser.transforms as vtf

    reports: list[tuple[float, np.ndarray, np.ndarray]] = []
    client.camera.on_update(
        lambda cam: reports.append((time.monotonic(), np.array(cam.position), vtf.SO3(cam.wxyz).as_matrix()[:, 2]))
    )
    return reports


def _open(browser, app):
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(f"http://127.0.0.1:{app.server.get_port()}/")
    page.wait_for_selector("canvas", timeout=30_000)
    wait_for(lambda: app.server.get_clients(), what="the page to connect")
    return page, next(iter(app.server.get_clients().values()))


def _session(robot: Robot, captures, T_base_aux, K, W, H) -> KeypointSession:
    eyes = {"left": [1.7, 1.0, 2.9], "right": [1.7, -1.0, 2.9]}
    T_aux_cams = {n: invert(T_base_aux) @ look_at(np.array(e), np.array([1.5, 0.0, 0.8])) for n, e in eyes.items()}
    cams = CameraCalibration("left", T_aux_cams, {n: K for n in eyes})
    return KeypointSession(robot, KeypointModel.from_robot(robot), cams, RobotCalibration(T_base_aux), captures)


def test_click_on_the_image_stores_the_keypoint_at_that_pixel(browser, robot):
    W, H = 96, 60
    K = np.array([[46.0, 0.0, 47.0], [0.0, 45.0, 29.0], [0.0, 0.0, 1.0]])
    image = np.zeros((H, W, 3), np.uint8)
    image[: H // 2, : W // 2] = (255, 0, 0)
    captures = [Capture(np.zeros(4), {"left": image, "right": image})]
    app = start(_session(robot, captures, make_T(np.eye(3), [2.0, 0.0, 0.4]), K, W, H), ParamStore(), port=0)
    try:
        page, client = _open(browser, app)
        app.gui_frame.value = "hammer"
        reports = report_views(client)
        app.view_from_camera(client)
        eye = app.session.cameras.T_aux_cams["left"][:3, 3]
        towards_image = app.plane().T_aux_plane[:3, 3] - eye
        towards_image /= np.linalg.norm(towards_image)
        canvas = page.query_selector("canvas")

        wait_for(lambda: view_settled(reports, canvas, client, eye, towards_image), what="the page to hold the view")
        u, v = 30.0, 17.0
        x, y = screen_point(canvas, client.camera, app.plane().world(u, v))
        page.mouse.click(x, y)
        wait_for(lambda: app.session.get("left", 0, "hammer") is not None, what="the keypoint")
        k = app.session.get("left", 0, "hammer")
        # One image pixel spans ~10 screen pixels here; a click lands within a fraction of one.
        assert abs(k.u - u) < 0.5 and abs(k.v - v) < 0.5, (k.u, k.v, len(reports), client.camera.position)
        page.wait_for_function("() => document.body.innerText.includes('hammer')")
    finally:
        app.server.stop()


def test_tuning_slider_changes_the_running_pipelines_next_result(browser):
    from workbench.live.loop import run_loop
    from workbench.pipelines import make_pipeline
    from workbench.sim.source import SimSource

    source = SimSource("empty", 1, 0)
    frame0 = source.frame(0)
    assert frame0.truth.cameras[0].robot_mask.any(), "the parked arm must be in view for the mask to change"
    pipeline = make_pipeline(source.rig)
    store = ParamStore()
    stop = threading.Event()
    results: list[tuple[int, float, int]] = []  # frame index, padding the step used, robot pixels masked

    class Spy:
        """The real pipeline; records the parameters each frame's stages 1-3 were given."""

        def __init__(self) -> None:
            self.used: dict[int, float] = {}
            self.last_index = -1

        def step_rocks(self, frame, params):
            self.used[frame.index] = params.self_filter.link_padding_m
            self.last_index = frame.index
            return pipeline.step_rocks(frame, params)

        def step_poses(self, rocks, params):
            return pipeline.step_poses(rocks, params)

    spy = Spy()

    def frames():
        for i in itertools.count():
            if stop.is_set():
                return
            yield a_frame_later(frame0, i) if i else frame0

    def observe(frame, result):
        results.append((frame.index, spy.used[frame.index], int(sum(c.robot_mask.sum() for c in result.cameras))))

    K, (H, W) = frame0.cameras[0].K, frame0.cameras[0].shape
    captures = [Capture(frame0.q, {c.name: c.rgb for c in frame0.cameras})]
    session = _session(pipeline.robot, captures, source.rig.T_base_aux, K, W, H)
    app = start(session, store, port=0)
    loop = threading.Thread(target=run_loop, args=(frames(), spy, store.get, [app.observe, observe]), daemon=True)
    loop.start()
    try:
        page, _ = _open(browser, app)
        wait_for(lambda: len(results) >= 1, timeout_s=240, what="the pipeline's first result (JIT)")
        page.get_by_role("tab", name="Tuning").click()
        index = [t.path for t in TUNABLES if not t.integer].index("self_filter.link_padding_m")
        slider = page.get_by_role("slider").nth(index)
        assert float(slider.get_attribute("aria-valuenow")) == pytest.approx(0.05)
        before = results[-1]
        slider.focus()
        for _ in range(10):  # 10 steps of 5 mm
            page.keyboard.press("ArrowRight")
        wait_for(lambda: store.get().self_filter.link_padding_m == pytest.approx(0.10), what="the new value")
        first_after = spy.last_index + 1  # the steps begun so far may have read an older value; later ones cannot
        wait_for(lambda: any(r[0] >= first_after for r in results), timeout_s=60, what="the next result")
        after = next(r for r in results if r[0] >= first_after)
        assert before[1] == pytest.approx(0.05) and after[1] == pytest.approx(0.10)
        assert after[2] > before[2]  # a wider padding masks more of the robot's surroundings
        assert "self_filter.link_padding_m = 0.1: applied from the next frame" in app.gui_tuning_status.content
    finally:
        stop.set()
        loop.join(timeout=60)
        app.server.stop()


def test_a_weight_moved_in_the_page_reranks_the_poses_shown_and_is_recorded(browser, tmp_path):
    """`workbench run --serve` as a user starts it: with lambda_3 (volume) at 0 the best pose is the nearest one; the
    slider moved to 10 in the page puts a pose of the largest rock first in the Poses tab within a few frames, and
    the change is in the recording's log and in the run's parameters history. The page's link to the frame it shows
    names the run's Rerun web viewer and that frame, which the viewer's page takes up."""
    import json
    import signal
    import socket
    import subprocess
    import sys

    from rerun.chunk import RrdReader

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rrd, log = tmp_path / "tune.rrd", tmp_path / "tune.log"
    command = [sys.executable, "-c", "from workbench.cli import main; main()", "run", "--scenario", "rocks-7"]
    command += ["--frames", "3000", "--serve", "--gui-port", str(port), "--rrd", str(rrd)]
    command += ["--pipeline.prioritisation.lambda-volume", "0", "--pipeline.prioritisation.lambda-temporal", "0"]
    with open(log, "w") as out:
        env = os.environ | {"PYTHONUNBUFFERED": "1"}
        runner = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=env)

    def ranking(page) -> list[dict[str, float]]:
        """The Poses tab's table: per row its cells by column name."""
        rows = page.locator("table").last.locator("tr").all_inner_texts()
        cells = [[c.strip() for c in r.split("\t")] for r in rows]
        if len(cells) < 2:
            return []
        numeric = [r for r in cells[1:] if len(r) >= 6 and r[0].isdigit()]
        return [dict(zip(cells[0], map(float, r[:6]), strict=False)) for r in numeric]

    try:
        wait_for(lambda: "calibration and tuning app" in log.read_text() or runner.poll() is not None, 240, "the app")
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(f"http://127.0.0.1:{port}/")
        page.get_by_role("tab", name="Poses").click()
        wait_for(lambda: len(ranking(page)) >= 2, 240, "the first ranked poses (the first frame compiles)")
        top = ranking(page)[0]
        assert top["distance"] == 1.0 and top["volume"] < 1.0, top  # nearest first: volume does not count yet
        page.get_by_role("tab", name="Tuning").click()
        index = [t.path for t in TUNABLES if not t.integer].index("prioritisation.lambda_volume")
        slider = page.get_by_role("slider").nth(index)
        slider.focus()
        page.keyboard.press("End")  # lambda_3 = 10: the largest rock's poses outscore any nearer one
        page.get_by_role("tab", name="Poses").click()

        def largest_first() -> bool:
            rows = ranking(page)
            return bool(rows) and rows[0]["volume"] >= max(r["volume"] for r in rows) - 0.1 and rows[0]["volume"] > 0.5

        wait_for(largest_first, 60, "the poses reranked by volume")

        # The link names the run's served viewer and the frame on the page, and the viewer's page takes it up. That it
        # then moves the time cursor there is tests/workbench/sinks/rerun/test_frame_link.py's: here the viewer,
        # drawing a rocks-7 run in software on the run's two cores, answers in tens of seconds.
        href = page.locator("a", has_text="this frame in the Rerun viewer").first.get_attribute("href")
        served = re.search(r"Rerun web viewer: (\S+)", log.read_text()).group(1)
        shown = int(urllib.parse.parse_qs(urllib.parse.urlsplit(href).query)["frame"][0])
        assert href == url_at_frame(served, shown)
        viewer = browser.new_page()
        viewer.goto(href)
        link = viewer.evaluate("window.workbenchFrameLink")
        assert (link["frame"], link["timeline"]) == (shown, "frame"), link
    finally:
        runner.send_signal(signal.SIGTERM)
        runner.wait(timeout=120)
    history = [json.loads(line) for line in rrd.with_suffix(".params-history.jsonl").read_text().splitlines()]
    changes = [c for h in history for c in h["changes"]]
    assert {"path": "prioritisation.lambda_volume", "old": 0.0, "new": 10.0} in changes
    texts = []
    for chunk in RrdReader(rrd).store().stream().to_chunks():
        if chunk.entity_path == "/log":
            batch = chunk.to_record_batch()
            for name in (n for n in batch.schema.names if n.endswith(":text")):
                texts += [str(t) for t in batch.column(name).to_pylist()]
    assert any("prioritisation.lambda_volume: 0.0 -> 10.0" in t for t in texts), texts[-3:]


def test_calibration_clicked_in_the_page_reaches_the_accuracy_of_the_issue(browser, tmp_path, monkeypatch, run_cli):
    """The whole workflow as an engineer runs it: `calibrate icp`, then `workbench gui` on 6 stored captures of the
    `calibration` scenario. In the page: Run step 3 on three clicks is refused with what to add; every keypoint is
    clicked in the Click view at its true pixel (the simulator's); the three steps run and the dataset is saved.
    `calibrate keypoints` and `eval calibration --dataset` on the saved file reach p_aux <= 1 cm and dq <= 0.3 deg."""
    import json
    import re
    import signal

    import workbench.calibrate as calibrate
    from workbench.calibrate import read_keypoints

    truth_csv, captures, cameras = tmp_path / "truth.csv", tmp_path / "captures", tmp_path / "cameras.yaml"
    argv = ["calibrate", "keypoint-dataset", "--frames", "6", "--noise-px", "0", "--out", str(truth_csv)]
    assert run_cli([*argv, "--captures", str(captures)]) == 0
    assert run_cli(["calibrate", "icp", "--frames", "8", "--out", str(cameras)]) == 0
    truth = sorted(read_keypoints(truth_csv), key=lambda k: (k.camera, k.sample))
    clicked_csv = tmp_path / "clicked.csv"
    apps = []
    start_gui = calibrate.start_gui
    monkeypatch.setattr(calibrate, "start_gui", lambda *a, **kw: apps.append(start_gui(*a, **kw)) or apps[0])

    def in_the_page() -> None:
        (app,) = apps
        page = browser.new_page(viewport={"width": 1920, "height": 1080})
        page.goto(f"http://127.0.0.1:{app.server.get_port()}/")
        page.wait_for_selector("canvas", timeout=30_000)
        wait_for(lambda: app.server.get_clients(), what="the page to connect")
        client = next(iter(app.server.get_clients().values()))
        reports = report_views(client)
        canvas = page.query_selector("canvas")
        wait_for(lambda: client.camera.image_height > 0, what="the page's view size")
        # The page warns that WebGL runs in software (SwiftShader); its notice lies over the image's top-left.
        page.locator(".mantine-Notification-root button").first.click(timeout=30_000)
        page.get_by_role("button", name="Click view").click()
        refused_once = False
        for n, k in enumerate(truth):
            app.gui_camera.value, app.gui_capture.value, app.gui_frame.value = k.camera, k.sample, k.frame
            forward = app.plane().T_aux_plane[:3, 2]

            def view_of_this_camera(f=forward) -> bool:
                # The view follows a change of camera: wait until the page holds the new camera's image face-on.
                return view_settled(reports, canvas, client, np.asarray(client.camera.position), f)

            for attempt in range(2):  # a click the page swallowed (e.g. while it redrew) is clicked again
                wait_for(view_of_this_camera, 60, "the view of this camera's image")
                page.mouse.click(*screen_point(canvas, client.camera, app.plane().world(k.u, k.v)))
                try:
                    wait_for(lambda k=k: app.session.get(k.camera, k.sample, k.frame) is not None, 30, "keypoint")
                    break
                except AssertionError:
                    page.screenshot(path=str(tmp_path / f"keypoint-{n}-{attempt}.png"))
            assert app.session.get(k.camera, k.sample, k.frame) is not None, (n, k, tmp_path)
            if n == 2 and not refused_once:  # 3 keypoints, 6 equations: step 3's 7 unknowns are not determined
                page.get_by_role("button", name="Run step 3 (both, refined together)").click()
                page.wait_for_function("() => document.body.innerText.includes('Step 3 not run')")
                assert "step 3 refused: " in app.gui_loss.content and "keypoints: 3 of 4 needed" in app.gui_loss.content
                refused_once = True
        for k in truth:
            placed = app.session.get(k.camera, k.sample, k.frame)
            assert abs(placed.u - k.u) < 0.75 and abs(placed.v - k.v) < 0.75, (k, placed)
        for step, label in ((1, "p_aux"), (2, "joint offsets"), (3, "both, refined together")):
            page.get_by_role("button", name=f"Run step {step} ({label})").click()
            wait_for(lambda step=step: f"step{step}" in app.session.last_solve, 120, f"step {step}")
            page.wait_for_function("() => document.body.innerText.includes('standard errors: ')")
        page.get_by_role("button", name="Save dataset").click()
        wait_for(clicked_csv.exists, what="the saved dataset")
        raise KeyboardInterrupt  # as Ctrl-C ends `workbench gui`

    monkeypatch.setattr(signal, "pause", in_the_page)
    argv = ["gui", "--captures", str(captures), "--cameras", str(cameras), "--dataset", str(clicked_csv)]
    assert run_cli([*argv, "--results", str(tmp_path / "app-robot.yaml"), "--port", "0", "--no-live"]) == 0
    assert len(read_keypoints(clicked_csv)) == len(truth)
    robot_yaml, report = tmp_path / "robot.yaml", tmp_path / "eval.json"
    assert (
        run_cli(["calibrate", "keypoints", str(clicked_csv), "--cameras", str(cameras), "--out", str(robot_yaml)]) == 0
    )
    argv = ["eval", "calibration", "--dataset", str(clicked_csv), "--cameras", str(cameras), "--json", str(report)]
    assert run_cli(argv) == 0
    m = json.loads(report.read_text())["metrics"]["keypoints"]
    assert m["p_aux_err_m"] <= 0.01 and m["dq_err_deg_max"] <= 0.3, (m["p_aux_err_m"], m["dq_err_deg"])
    assert re.fullmatch(r"[\d.]+", str(m["reprojection_rms_px"])) and m["reprojection_rms_px"] < 2.0


def test_the_app_beyond_loopback_opens_with_its_token_and_not_without(browser, robot):
    """Served on 0.0.0.0, the app is behind its token proxy: the printed URL opens it in a real browser (the page's
    websocket gets through on the cookie the first answer set); the same address without the token is refused."""
    W, H = 96, 60
    K = np.array([[46.0, 0.0, 47.0], [0.0, 45.0, 29.0], [0.0, 0.0, 1.0]])
    captures = [Capture(np.zeros(4), {"left": np.zeros((H, W, 3), np.uint8), "right": np.zeros((H, W, 3), np.uint8)})]
    session = _session(robot, captures, make_T(np.eye(3), [2.0, 0.0, 0.4]), K, W, H)
    app = start(session, ParamStore(), host="0.0.0.0", port=0)
    try:
        local = app.url.replace("0.0.0.0", "127.0.0.1")
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(local)
        page.wait_for_selector("canvas", timeout=30_000)
        wait_for(lambda: app.server.get_clients(), what="the page's websocket through the proxy")
        page.get_by_role("tab", name="Tuning").click()
        page.wait_for_function("() => document.body.innerText.includes('Save parameters file')")
        stranger = browser.new_page()  # a new context: no cookie
        answer = stranger.goto(local.split("?token=")[0])
        assert answer.status == 403 and "token" in stranger.content()
    finally:
        app.stop()
