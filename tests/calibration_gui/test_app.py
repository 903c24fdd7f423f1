"""The viser app on the server side (no browser): keypoints placed, moved and deleted through image-plane rays, the
two calibration steps, tuning validation and apply, ROI editing and the files it saves."""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from calibration_gui import AppFiles, Capture, ImagePlane, KeypointSession, ParamStore, start
from calibration_gui.app import get_roi
from pipeline.calibration import CameraCalibration, KeypointModel, keypoints_to_csv
from pipeline.config import PipelineParams, RobotCalibration, load_params, load_robot_calibration
from pipeline.geometry import invert, look_at, make_T, project, transform_points

W, H = 96, 60
K = np.array([[46.0, 0.0, 47.0], [0.0, 45.0, 29.0], [0.0, 0.0, 1.0]])  # asymmetric principal point and focal


def _rig():
    T_base_aux = make_T(np.eye(3), [2.0, 0.0, 0.4])
    T_base_cams = {"left": look_at([1.7, 1.0, 2.9], [1.5, 0, 0.8]), "right": look_at([1.7, -1.0, 2.9], [1.5, 0, 0.8])}
    cams = CameraCalibration(
        "left", {n: invert(T_base_aux) @ T for n, T in T_base_cams.items()}, {n: K for n in T_base_cams}
    )
    return T_base_aux, T_base_cams, cams


@pytest.fixture
def app(robot, tmp_path):
    T_base_aux, _, cams = _rig()
    rng = np.random.default_rng(0)
    captures = [
        Capture(rng.uniform(-0.2, 0.2, 4), {n: rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for n in cams.K})
        for _ in range(6)
    ]
    session = KeypointSession(robot, KeypointModel.from_robot(robot), cams, RobotCalibration(T_base_aux), captures)
    written: dict[Path, bytes] = {}

    def write(path: Path, data: bytes) -> None:
        written[path] = data
        path.write_bytes(data)

    files = AppFiles(tmp_path / "kp.csv", tmp_path / "robot.yaml", tmp_path / "params.yaml", write)
    application = start(session, ParamStore(), files, port=0)
    application.written = written
    yield application
    application.server.stop()


def _ray_to_pixel(app, u: float, v: float, camera: str = "left"):
    """A click from the camera's centre through pixel (u, v) of the image plane."""
    origin = app.session.cameras.T_aux_cams[camera][:3, 3]
    return origin, app.plane(camera).world(u, v) - origin


def test_image_plane_pixels_lie_on_their_camera_rays():
    T_aux_cam = look_at(np.array([0.5, -2.0, 3.0]), np.zeros(3))
    plane = ImagePlane.for_camera(K, T_aux_cam, W, H, 1.0)
    for u, v in ((0.0, 0.0), (95.0, 59.0), (12.25, 40.5), (47.0, 29.0)):
        p = plane.world(u, v)
        uv, z = project(K, invert(T_aux_cam), p[None])
        np.testing.assert_allclose(uv[0], [u, v], atol=1e-9)  # the plane point of (u, v) projects to (u, v)
        assert z[0] == pytest.approx(1.0)
        np.testing.assert_allclose(plane.pixel_from_ray(T_aux_cam[:3, 3], p - T_aux_cam[:3, 3]), (u, v), atol=1e-9)
        # A ray from anywhere else through the plane point of (u, v) (as a viewer click from another view) meets it
        # at (u, v) too, whichever way along the line its origin lies.
        far = T_aux_cam[:3, 3] + 3.7 * (p - T_aux_cam[:3, 3]) + np.array([0, 0, 5.0])
        np.testing.assert_allclose(plane.pixel_from_ray(far, p - far), (u, v), atol=1e-9)
    o = T_aux_cam[:3, 3]
    assert plane.pixel_from_ray(o, -(plane.world(10, 10) - o)) is None  # pointing away
    assert plane.pixel_from_ray(o, plane.world(-3.0, 10) - o) is None  # beside the image


def test_image_plane_convention_pin():
    """A camera at (0.5, -2, 3) looking along +y of aux, image x along aux +x and image y (down) along aux -z: the plane
    point of pixel (u, v) at distance 2 is the camera centre plus 2 (K^-1 (u, v, 1)) in those axes, by hand."""
    T_aux_cam = make_T(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]), [0.5, -2.0, 3.0])
    plane = ImagePlane.for_camera(K, T_aux_cam, W, H, 2.0)
    u, v = 12.25, 40.5
    x, y = (12.25 - 47.0) / 46.0, (40.5 - 29.0) / 45.0  # K^-1 (u, v, 1) = (x, y, 1)
    np.testing.assert_allclose(plane.world(u, v), [0.5 + 2 * x, -2.0 + 2.0, 3.0 - 2 * y], atol=1e-12)
    np.testing.assert_allclose(plane.pixel_from_ray([0.5, -2.0, 3.0], [x, 1.0, -y]), (u, v), atol=1e-9)
    np.testing.assert_allclose(plane.pixel_from_ray([0.5, -2.0, 3.0], [0.0, 1.0, 0.0]), (47.0, 29.0), atol=1e-9)
    assert (plane.width_m, plane.height_m) == pytest.approx((2 * 96 / 46.0, 2 * 60 / 45.0))


def test_click_places_moves_and_deletes_a_keypoint(app):
    app.gui_capture.value = 2
    app.gui_frame.value = "arm"
    assert app.on_image_ray(*_ray_to_pixel(app, 30.0, 20.5)) == pytest.approx((30.0, 20.5))
    k = app.session.get("left", 2, "arm")
    assert (k.u, k.v) == pytest.approx((30.0, 20.5)) and k.side in (-1, 1)
    np.testing.assert_allclose(k.q, app.session.captures[2].q)
    assert "arm" in app.gui_result.content and "30.0, 20.5" in app.gui_result.content
    app.on_image_ray(*_ray_to_pixel(app, 31.0, 22.0))  # a second click moves it
    assert len(app.session.keypoints()) == 1
    assert (app.session.get("left", 2, "arm").u, app.session.get("left", 2, "arm").v) == pytest.approx((31.0, 22.0))
    app.gui_camera.value = "right"
    app.on_image_ray(*_ray_to_pixel(app, 5.0, 6.0, "right"))
    assert len(app.session.keypoints()) == 2
    app.delete_selected()
    assert app.session.get("right", 2, "arm") is None and len(app.session.keypoints()) == 1
    o = app.session.cameras.T_aux_cams["right"][:3, 3]
    assert app.on_image_ray(o, o - app.plane().world(5.0, 6.0)) is None  # a miss places nothing
    assert len(app.session.keypoints()) == 1


def _exact_dataset(app, T_base_aux, T_base_cams, dq):
    session = app.session
    out = []
    for s, cap in enumerate(session.captures):
        T = session.robot.fk(cap.q, dq)
        for cam, T_base_cam in T_base_cams.items():
            for j, name in enumerate(session.model.names):
                side = session.model.facing_side(session.robot, j, cap.q, dq, T_base_cam[:3, 3])
                L = T[session.model.link_index[j]]
                p = L[:3, :3] @ session.model.offset(j, side) + L[:3, 3]
                ((u, v),), _ = project(K, invert(T_base_cam), p[None])
                q = ",".join(repr(float(x)) for x in cap.q)
                out.append(f"{cam},{s},{name},{side},{float(u)!r},{float(v)!r},{q}")
    return "camera,sample,frame,side,u_px,v_px,q0,q1,q2,q3\n" + "\n".join(out) + "\n"


def test_steps_from_the_gui_and_the_files(app):
    T_nominal, _, cams = _rig()
    T_true = make_T(np.eye(3), T_nominal[:3, 3] + [0.03, -0.02, 0.01])
    T_base_cams = {n: T_true @ T for n, T in cams.T_aux_cams.items()}  # the cameras are placed relative to aux
    dq = np.array([0.0, 0.02, -0.03, 0.04])
    app.files.dataset.write_text(_exact_dataset(app, T_true, T_base_cams, dq))
    app.load_dataset()
    assert "loaded 48 keypoints" in app.gui_files_status.content
    rms_before = app.session.rms_px()
    app.run_step(1)
    assert "converged" in app.gui_loss.content and "| 0 |" in app.gui_loss.content
    np.testing.assert_allclose(app.session.calibration.T_base_aux[:3, 3], T_true[:3, 3], atol=1e-6)
    app.run_step(2)
    np.testing.assert_allclose(app.session.calibration.joint_offsets, dq, atol=1e-7)
    assert app.session.rms_px() < 1e-5 < rms_before
    app.save_results()
    saved = load_robot_calibration(app.files.results)
    np.testing.assert_allclose(saved.joint_offsets, dq, atol=1e-7)
    app.save_dataset()
    assert app.written[app.files.dataset].decode() == keypoints_to_csv(app.session.keypoints())
    app.files.dataset.write_text("not,a,dataset\n")
    app.load_dataset()
    assert "not loaded" in app.gui_files_status.content and len(app.session.keypoints()) == 48


def test_step_without_keypoints_says_why(app):
    app.run_step(1)
    assert "not run" in app.gui_loss.content and "boom" in app.gui_loss.content


def test_tuning_applies_valid_values_and_refuses_invalid_ones(app):
    store = app.store
    before = store.get()
    assert app.set_tunable("prioritisation.lambda_volume", 4.5) is None
    assert store.get().prioritisation.lambda_volume == 4.5 and before.prioritisation.lambda_volume == 3.0
    assert store.get() is not before  # a new object: the pipeline's current params are never mutated
    # Through the handle, as a browser change arrives.
    app.gui_tunables["rock_segmentation.eps_m"].value = 0.04
    assert store.get().rock_segmentation.eps_m == pytest.approx(0.04)
    # theta_hard above theta_soft: the stage's own check refuses it, and the slider goes back.
    error = app.set_tunable("pose_generation.theta_hard_rad", 0.9)
    assert "theta_hard_rad <= theta_soft_rad" in error and "refused" in app.gui_tuning_status.content
    assert store.get().pose_generation.theta_hard_rad == pytest.approx(0.3618)
    assert app.gui_tunables["pose_generation.theta_hard_rad"].value == pytest.approx(0.3618)
    assert "between" in app.set_tunable("prioritisation.t_max", 0)
    assert "integer" in app.set_tunable("prioritisation.t_max", 2.5)
    assert app.set_tunable("prioritisation.t_max", 20) is None and store.get().prioritisation.t_max == 20
    seen = []
    store.settle()  # the changes above have been reported
    store.on_change.append(seen.append)
    app.reset_params()
    assert store.get() == PipelineParams()
    store.settle()
    assert seen == [PipelineParams()]
    assert app.gui_tunables["prioritisation.t_max"].value == 15


def test_a_dragged_slider_applies_the_value_it_ended_at_at_the_next_frame_once(app):
    store, seen = app.store, []
    store.on_change.append(seen.append)
    applied = store.get()
    for value in np.linspace(3.1, 4.0, 10):  # a drag between two frames
        app.set_tunable("prioritisation.lambda_volume", float(value))
    assert applied.prioritisation.lambda_volume == 3.0 and store.latest().prioritisation.lambda_volume == 4.0
    assert store.get().prioritisation.lambda_volume == 4.0  # the frame boundary
    store.get()
    store.settle()
    assert [p.prioritisation.lambda_volume for p in seen] == [4.0]  # one change, logged once


def test_params_file_save_load(app):
    app.set_tunable("background.d_th_m", 0.2)
    app.save_params(app.gui_tuning_status)
    assert load_params(app.files.params).background.d_th_m == pytest.approx(0.2)
    app.reset_params()
    app.load_params()
    assert app.store.get().background.d_th_m == pytest.approx(0.2)
    assert app.gui_tunables["background.d_th_m"].value == pytest.approx(0.2)
    app.files.params.write_text("background: {d_th_m: fast}\n")
    app.load_params()
    assert "not loaded" in app.gui_tuning_status.content and app.store.get().background.d_th_m == pytest.approx(0.2)


def test_roi_drawn_by_two_corners_and_saved(app):
    app.gui_camera.value = "right"
    app.start_roi_pick()
    app.on_image_ray(*_ray_to_pixel(app, 70.0, 40.0, "right"))
    assert get_roi(app.store.get(), "right") != (10, 5, 71, 41)
    app.on_image_ray(*_ray_to_pixel(app, 10.0, 5.0, "right"))
    assert get_roi(app.store.get(), "right") == (10, 5, 71, 41)  # end exclusive
    assert app.session.keypoints() == []  # corner clicks place no keypoint
    assert app.gui_roi_x.value == (10, 71) and app.gui_roi_y.value == (5, 41)
    app.gui_roi_x.value = (12, 60)  # adjusted with the sliders
    assert get_roi(app.store.get(), "right") == (12, 5, 60, 41)
    assert get_roi(app.store.get(), "left") == get_roi(PipelineParams(), "left")  # the other camera's kept
    app.save_params(app.gui_roi_status)
    assert get_roi(load_params(app.files.params), "right") == (12, 5, 60, 41)


def live_app(robot, urdf: bool = False):
    """An app without stored captures, as a live run starts it: (app, T_base_aux); stop its server when done."""
    T_base_aux, _, cams = _rig()
    session = KeypointSession(robot, KeypointModel.from_robot(robot), cams, RobotCalibration(T_base_aux), [])
    urdf_path = robot.urdf_path if urdf else None
    return start(session, ParamStore(), AppFiles(), urdf_path=urdf_path, port=0), T_base_aux


def test_live_scene_shows_robot_and_cloud(robot, tmp_path):
    application, T_base_aux = live_app(robot, urdf=True)
    try:
        frame = SimpleNamespace(q=np.array([0.1, 0.2, -0.3, 0.1]), cameras=[])
        cloud = np.random.default_rng(0).normal(size=(100_000, 3)).astype(np.float32)
        result = SimpleNamespace(cloud_scene_aux=cloud, poses=(), rocks=(), T_base_aux=T_base_aux, site=None, pushes=())
        application.observe(frame, result)
        assert len(application._cloud.points) <= 60_000
        nodes = application.server.scene._handle_from_node_name
        assert any(n.startswith("/robot/") for n in nodes) and "/cloud" in nodes
        application.gui_show_scene.value = False
        assert not nodes["/cloud"].visible and not any(h.visible for n, h in nodes.items() if n.startswith("/robot/"))
        application.on_image_click(3.0, 4.0)  # no captures: nothing to click on, said so
        assert "No stored captures" in application.gui_kp_status.content
    finally:
        application.server.stop()


def test_mark_visited_hands_the_newest_best_pose_over_once(robot):
    application, _ = live_app(robot)
    try:
        application.mark_best_visited()
        assert application.take_visited() == [] and "no pose" in application.gui_tuning_status.content

        def ranked(rank, x):
            return SimpleNamespace(rank=rank, pose=SimpleNamespace(position_base=np.array([x, 0.2, 0.3])))

        frame = SimpleNamespace(q=np.zeros(4), cameras=[])
        result = SimpleNamespace(poses=(ranked(1, 9.0), ranked(0, 1.5)), site=None)
        application._last_scene_update = time.monotonic()  # the scene's own update is not what is tested here
        application.observe(frame, result)
        application.mark_best_visited()
        (visited,) = application.take_visited()
        np.testing.assert_allclose(visited, [1.5, 0.2, 0.3])
        assert application.take_visited() == [] and "1.50, 0.20, 0.30" in application.gui_tuning_status.content
    finally:
        application.server.stop()


def test_the_operator_sees_the_rocks_the_ranked_poses_and_what_ranked_each(robot):
    from pipeline.breaking_poses import BreakingPose, ProtoPose
    from pipeline.prioritisation import ScoredPose
    from pipeline.reposition import REASONS, Push
    from pipeline.rock_segmentation import RockSegment
    from pipeline.site import SiteNumbers

    application, T_base_aux = live_app(robot)

    def scored(rank, x, score, source="pcl"):
        proto = ProtoPose(source, rank + 1, 30, 0.01 * (rank + 1), np.array([x, 0.0, 0.5]), np.array([0.0, 0, 1]))
        pose = BreakingPose(proto, np.array([0.0, 0.0, 1.0]), 0.0, 0.0, 0.0)
        criteria = np.array([1.0 - rank, 0.5, rank, 0.0, 1.0 - rank])
        raw = np.array([1.0 + rank, 3, 0.01 * (rank + 1), 0, 0.05 - 0.1 * rank])
        return ScoredPose(pose, np.zeros(4), 7 + rank, 3, criteria, raw, score, rank, ("bar", "opening")[rank])

    rock = RockSegment(1, np.arange(3), np.array([0.1, 0.2, 0.3]), np.eye(3), np.array([0.1, 0.2, 0.05]), 0.008)
    site = SiteNumbers(rocks=1, occupancy=0.123, oversize=0, since_clear_s=None, offered=2, visited=1)
    push = Push("pcl", 4, REASONS[0], np.array([2.2, 0.1, 0.6]), np.array([0.0, 1.0, 0.0]), 0.15,
                np.array([2.2, 0.05, 0.6]), np.zeros(4))  # fmt: skip
    result = SimpleNamespace(
        cloud_scene_aux=np.zeros((10, 3), np.float32), rocks=(rock,), T_base_aux=T_base_aux,
        poses=(scored(0, 2.0, 0.9), scored(1, 2.5, 0.4, "img")), site=site, pushes=(push,),
    )  # fmt: skip
    try:
        application.observe(SimpleNamespace(q=np.zeros(4), cameras=[]), result)
        table = application.gui_ranking.content
        assert table.splitlines()[2].startswith("| 0 | 0.90 | 1.00 | 0.50 | 0.00 | 0.00 | 1.00 | pcl | 1 |")
        panel = application.gui_site.content
        assert "1 rocks, 12 % covered" in panel and "too large to pass: 0" in panel and "not seen clear" in panel
        assert table.splitlines()[3].startswith("| 1 | 0.40 |") and "img" in table.splitlines()[3]
        nodes = application.server.scene._handle_from_node_name
        assert {"/rocks/1", "/poses/axes", "/poses/tip_0", "/poses/tip_1", "/pushes"} <= set(nodes)
        np.testing.assert_allclose(
            nodes["/pushes"].points[0],
            transform_points(np.linalg.inv(T_base_aux), np.array([push.start_base, push.end_base])),
        )
        assert "| 4 | no feasible face | (+0.00, +1.00) | 0.15 |" in application.gui_pushes.content
        tip = nodes["/poses/tip_0"]
        np.testing.assert_allclose(tip.position, (np.linalg.inv(T_base_aux) @ [2.0, 0.0, 0.5, 1.0])[:3], atol=1e-6)
        assert tip.visible and nodes["/poses/tip_1"].visible and not nodes["/poses/tip_2"].visible
        application._show_pose_details(application._ranked[1])
        details = application.gui_pose_details.content
        assert "pose #1" in details and "img rock 2" in details
        assert "| distance | 2.000 (distance_m) | 0.00 |" in details
        assert "| support | -0.050 (support_m) | 0.00 |" in details and "ends on an opening" in details
        application._last_scene_update = 0.0
        empty = SimpleNamespace(**{**result.__dict__, "rocks": (), "poses": (), "pushes": ()})
        application.observe(SimpleNamespace(q=np.zeros(4), cameras=[]), empty)
        assert not [n for n in nodes if n.startswith("/rocks/")]  # the last frame's are gone
        assert not any(nodes[f"/poses/tip_{r}"].visible for r in range(2))
        assert application.gui_ranking.content == "no poses this frame"
        assert application.gui_pushes.content == "" and len(nodes["/pushes"].points) == 0
    finally:
        application.server.stop()


def test_the_live_image_shows_the_rocks_found_and_links_to_the_run_in_rerun(robot):
    """Without the image branch the point-cloud branch's rock points are drawn on the image at their pixels, one
    colour per rock; the status names the frame and links to the same run in the Rerun viewer."""
    application, T_base_aux = live_app(robot)
    application.rerun_link = lambda index: f"http://127.0.0.1:9090/?url=u&frame={index}"
    cams = application.session.cameras
    T_aux_cam = cams.T_aux_cams["left"]
    pixels = np.array([[20.0, 30.0], [70.0, 12.0]])
    rays = np.c_[(pixels - K[:2, 2]) / np.diag(K)[:2], np.ones(2)] * 2.5  # 2.5 m in front of the camera
    points_aux = rays @ T_aux_cam[:3, :3].T + T_aux_cam[:3, 3]
    image = np.full((H, W, 3), 100, np.uint8)
    camera = SimpleNamespace(name="left", K=K, T_aux_cam=T_aux_cam, rgb=image)
    result = SimpleNamespace(
        cloud_scene_aux=np.zeros((0, 3), np.float32), rocks=(), poses=(), T_base_aux=T_base_aux,
        cloud_rocks_aux=points_aux.astype(np.float32), rock_labels=np.array([3, 5]), segmentation_details={}, site=None,
        pushes=(),
    )  # fmt: skip
    try:
        application.observe(SimpleNamespace(index=42, q=np.zeros(4), cameras=[camera]), result)
        shown = application.image("left")
        for (u, v), other in zip(pixels.astype(int), pixels[::-1].astype(int), strict=True):
            assert not np.array_equal(shown[v, u], image[v, u])  # tinted
            assert not np.array_equal(shown[v, u], shown[other[1], other[0]])  # each rock its own colour
        assert np.array_equal(shown[50, 5], image[50, 5])  # where no rock is, the image as it was
        status = application.gui_frame_status.content
        assert status.startswith("frame 42: 2 rocks in left's view")
        assert "([this frame in the Rerun viewer](http://127.0.0.1:9090/?url=u&frame=42))" in status
    finally:
        application.server.stop()


def test_the_guide_says_what_each_step_needs_and_refuses_steps_without_the_icp_cameras(robot, tmp_path):
    T_base_aux, _, cams = _rig()
    captures = [Capture(np.zeros(4), {n: np.zeros((H, W, 3), np.uint8) for n in cams.K})]
    missing = "cameras.yaml: no cameras file; make it with `./wb calibrate icp --out cameras.yaml`"
    session = KeypointSession(
        robot, KeypointModel.from_robot(robot), cams, RobotCalibration(T_base_aux), captures, cameras_missing=missing
    )
    application = start(session, ParamStore(), AppFiles(), port=0)
    try:
        guide = application.gui_guide.content
        assert f"**Cameras**: {missing}" in guide
        assert "step 1 (p_aux), needs more: boom keypoints: 0 of 2 needed" in guide
        assert "step 3 (both), needs more: boom keypoints: 0 of 1 needed; chisel_tip keypoints: 0 of 1 needed" in guide
        application.on_image_click(10.0, 20.0)
        assert "this capture: 1 of 8 keypoints" in application.gui_guide.content
        application.run_step(1)
        assert application.gui_loss.content == f"**Step 1 not run**: {missing}"
        session.set_cameras(cams)
        application.redraw()
        assert "**Cameras**: from ICP" in application.gui_guide.content
    finally:
        application.server.stop()


def test_the_robot_overlay_covers_the_arm_where_the_model_projects(robot):
    """The overlay is the model's silhouette under the session's calibration: the middle of the boom, between its
    joint and the arm's, projects inside it, and it leaves most of the image free."""
    T_base_aux, _, cams = _rig()
    q = np.array([0.0, 0.2, -0.4, 0.1])
    session = KeypointSession(
        robot, KeypointModel.from_robot(robot), cams, RobotCalibration(T_base_aux),
        [Capture(q, {n: np.zeros((H, W, 3), np.uint8) for n in cams.K})],
    )  # fmt: skip
    mask = session.robot_overlay("left", 0)
    model = session.model
    T_links = robot.fk(q)
    middle_base = 0.5 * (T_links[model.link_index[0]][:3, 3] + T_links[model.link_index[1]][:3, 3])
    T_cam_base = invert(cams.T_aux_cams["left"]) @ invert(T_base_aux)
    uv, _ = project(K, T_cam_base, middle_base[None])
    u, v = uv[0]
    assert mask.shape == (H, W) and mask[round(v), round(u)] and 0 < mask.mean() < 0.9


def test_the_app_refuses_a_taken_port_and_serves_beyond_loopback_only_with_its_token(robot):
    """A taken port is an error (viser would move to the next one, where a user typing the usual address would
    reach another process's app). Beyond loopback the app is behind a token proxy: a request or a websocket without
    the URL's token (or the cookie it sets) gets 403; with it, the page and the app's own websocket come through."""
    import asyncio
    import socket
    import urllib.error
    import urllib.request

    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    from calibration_gui import AppStartError

    T_base_aux, _, cams = _rig()
    session = KeypointSession(robot, KeypointModel.from_robot(robot), cams, RobotCalibration(T_base_aux), [])
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(AppStartError, match=f"127.0.0.1:{port} is taken"):
            start(session, ParamStore(), port=port)
    application = start(session, ParamStore(), host="0.0.0.0", port=0)
    try:
        assert application.proxy is not None and "?token=" in application.url
        local = f"127.0.0.1:{application.proxy.port}"
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(f"http://{local}/", timeout=10)
        assert refused.value.code == 403
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(f"http://{local}/?token=not-it", timeout=10)
        token = application.url.split("?token=")[1]
        with urllib.request.urlopen(f"http://{local}/?token={token}", timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
            cookie = page.headers["Set-Cookie"].split(";")[0]

        async def websocket(headers) -> str:
            async with connect(f"ws://{local}/", subprotocols=["viser-v1.1.1"], additional_headers=headers) as ws:
                return ws.subprotocol

        with pytest.raises(InvalidStatus, match="403"):
            asyncio.run(websocket({}))
        assert asyncio.run(websocket({"Cookie": cookie})) == "viser-v1.1.1"
    finally:
        application.stop()
