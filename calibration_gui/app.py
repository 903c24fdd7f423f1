"""The viser app: tabs Keypoints, ROI, Tuning and Poses; in the scene the robot at the current q, the robot-free cloud,
the rocks' boxes and the ranked poses (arrows ending at the pose, by score from blue to yellow, the best in red; click
the tip of one of the best eight for what ranked it there), and the suggested pushes of rocks that offer no strike
(magenta: from where the chisel's point is lowered to the end of its stroke). The Poses tab tables the ranking and
the pushes, so a weight changed in Tuning shows its effect.

The 3D scene is the aux frame. The selected camera's image is drawn as a plane in front of that camera, where its
pixels lie on their rays, so a click on it is a click on the image (`pixel_from_ray`); "View from camera" puts the
browser's view where the camera is, "Click view" in front of the image, face-on, the 3D scene hidden (the 2D view
keypoints are clicked in). Live, the image shows the rocks found on it. Callbacks only change state (the session,
the parameter store) and redraw.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import viser
import viser.transforms as vtf

from calibration_gui.state import KeypointSession, ParamStore
from pipeline.calibration import CameraCalibration, rms, standard_errors_text, worst_keypoints
from pipeline.config import TUNABLES, ConfigError, PipelineParams, get_path, load_params, load_robot_calibration
from pipeline.geometry import make_T

IMAGE_DISTANCE_M = 1.0  # the image plane's distance in front of its camera
PANEL_WIDTH_PX = 340  # about the width viser's control panel takes on the right of the view
CLICK_VIEW_FOV_DEG = 30.0
CLICKED, MODEL, ROI_COLOUR = (230, 30, 30), (40, 200, 60), (255, 220, 0)
MAX_CLOUD_POINTS = 60_000
SCENE_UPDATE_PERIOD_S = 0.2  # the robot and the cloud follow the live frames at most this often
LIVE_IMAGE_PERIOD_S = 1.0  # without stored captures the image plane shows the newest live image this often
POSE_ARROW_M = 0.25  # the drawn length of a pose's strike axis
POSES_LISTED = 8  # the ranking table's rows
BEST, ROCK_BOX, TIP, PUSH = (255, 60, 60), (255, 150, 40), (230, 230, 230), (230, 60, 230)


def get_roi(params: PipelineParams, camera: str) -> tuple[int, int, int, int] | None:
    """`camera`'s grate ROI (x0, y0, x1, y1) in the image branch's parameters, None when it has none."""
    rois = params.image_segmentation.rois
    if isinstance(rois, dict):
        return tuple(rois[camera]) if camera in rois else None  # type: ignore[return-value]
    return next((tuple(r[1:]) for r in rois if r[0] == camera), None)  # type: ignore[return-value]


def rois_with(params: PipelineParams, camera: str, roi: tuple[int, int, int, int]):
    """The `image_segmentation.rois` value (as a parameters file holds it) with `camera`'s ROI set to `roi`."""
    rois = params.image_segmentation.rois
    if isinstance(rois, dict):
        return {**{k: list(v) for k, v in rois.items()}, camera: list(roi)}
    rows = [list(r) for r in rois if r[0] != camera]
    return [*rows, [camera, *roi]]


@dataclass(frozen=True, eq=False)
class ImagePlane:
    """Where a camera's image is drawn: T_aux_plane (plane centre, axes those of the camera) and its size [m]."""

    T_aux_plane: np.ndarray
    width_m: float
    height_m: float
    width_px: int
    height_px: int

    @classmethod
    def for_camera(cls, K: np.ndarray, T_aux_cam: np.ndarray, width_px: int, height_px: int, d: float) -> ImagePlane:
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        centre = np.array([((width_px - 1) / 2 - cx) / fx * d, ((height_px - 1) / 2 - cy) / fy * d, d])
        T = T_aux_cam @ make_T(np.eye(3), centre)
        return cls(T, width_px / fx * d, height_px / fy * d, width_px, height_px)

    def local(self, u: float, v: float, z: float = 0.0) -> np.ndarray:
        """(3,) plane-local point of pixel (u, v) (pixel centres; u right, v down)."""
        return np.array(
            [((u + 0.5) / self.width_px - 0.5) * self.width_m, ((v + 0.5) / self.height_px - 0.5) * self.height_m, z]
        )

    def world(self, u: float, v: float) -> np.ndarray:
        return self.T_aux_plane[:3, :3] @ self.local(u, v) + self.T_aux_plane[:3, 3]

    def pixel_from_ray(self, origin: np.ndarray, direction: np.ndarray) -> tuple[float, float] | None:
        """The pixel where a ray (aux frame) meets the plane, or None when it misses the image."""
        R, t = self.T_aux_plane[:3, :3], self.T_aux_plane[:3, 3]
        o = R.T @ (np.asarray(origin, float) - t)
        d = R.T @ np.asarray(direction, float)
        if abs(d[2]) < 1e-12 or -o[2] / d[2] <= 0:
            return None
        x, y = (o + (-o[2] / d[2]) * d)[:2]
        u = (x / self.width_m + 0.5) * self.width_px - 0.5
        v = (y / self.height_m + 0.5) * self.height_px - 0.5
        if -0.5 <= u < self.width_px - 0.5 and -0.5 <= v < self.height_px - 0.5:
            return float(u), float(v)
        return None


@dataclass
class AppFiles:
    """Where Save and Load read and write, and the atomic `write(path, bytes)` the workbench gives (its
    `workbench.files.write_bytes_atomic`; without one, Save says it has nowhere to write)."""

    dataset: Path | None = None
    results: Path | None = None
    params: Path | None = None
    write: Callable[[Path, bytes], None] | None = None
    run_icp: Callable[[], CameraCalibration] | None = None  # runs ICP, writes the cameras file, returns it


class CalibrationApp:
    """Builds the GUI on a server. `observe(frame, result)` (a live-loop observer) shows the robot and cloud."""

    def __init__(
        self,
        server: viser.ViserServer,
        session: KeypointSession,
        store: ParamStore,
        files: AppFiles | None = None,
        urdf_path: Path | None = None,
    ) -> None:
        self.server, self.session, self.store = server, session, store
        self.files = files or AppFiles()
        self._lock = threading.RLock()
        self._draw_lock = threading.Lock()
        self._roi_corners: list[tuple[float, float]] | None = None  # corners clicked while picking a ROI
        self._last_scene_update = 0.0
        self._last_image_update = 0.0
        self._loss_lines: list[str] = []
        self.camera_names = tuple(session.cameras.T_aux_cams)
        self._live_images: dict[str, np.ndarray] = {}
        self._best_pose_base: np.ndarray | None = None  # the newest frame's best pose, for "mark visited"
        self._visited: list[np.ndarray] = []
        self._scene_nodes: set[str] = set()  # the rocks drawn for the last frame
        self._tips: dict[int, object] = {}  # rank -> the clickable tip of the pose at that rank
        self._ranked: list = []  # the last frame's poses, best first
        self._click_view_clients: set[int] = set()
        # The Rerun web viewer's page for the same run opened at a frame, set by the workbench.
        self.rerun_link: Callable[[int], str] | None = None
        self.url = f"http://{server.get_host()}:{server.get_port()}"  # what to open (start() may put a proxy first)
        self.proxy = None
        self._build_gui()
        self._urdf = self._load_urdf(urdf_path)
        self._cloud = None
        self.redraw(roi_sliders=True)

    def stop(self) -> None:
        """Stop serving (the token proxy first, where there is one)."""
        if self.proxy is not None:
            self.proxy.stop()
        self.server.stop()

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        names = self.session.model.names
        self.gui_camera = gui.add_dropdown("Camera", self.camera_names)
        self.gui_view = gui.add_button("View from camera")
        self.gui_show_scene = gui.add_checkbox("Show robot and cloud", True, hint="hide them to click behind them")
        self.gui_frame_status = gui.add_markdown("")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Keypoints", icon=viser.Icon.CAMERA):
            n = max(len(self.session.captures), 1)
            self.gui_capture = gui.add_slider("Capture", 0, n - 1, 1, 0, disabled=n == 1)
            self.gui_frame = gui.add_dropdown("Frame", names)
            self.gui_click_view = gui.add_button(
                "Click view", hint="the image face-on, the 3D scene hidden; scroll to zoom, right-drag to pan"
            )
            self.gui_overlay = gui.add_checkbox("Robot overlay", False, hint="the model under the current calibration")
            self.gui_delete = gui.add_button("Delete keypoint")
            self.gui_kp_status = gui.add_markdown("Click on the image to place the selected frame's keypoint.")
            with gui.add_folder("Calibrate"):
                self.gui_guide = gui.add_markdown("")
                self.gui_run_icp = gui.add_button(
                    "Run ICP (cameras)", disabled=self.files.run_icp is None, hint="as `./wb calibrate icp` does"
                )
                self.gui_step1 = gui.add_button("Run step 1 (p_aux)")
                self.gui_step2 = gui.add_button("Run step 2 (joint offsets)")
                self.gui_step3 = gui.add_button("Run step 3 (both, refined together)")
                self.gui_loss = gui.add_markdown("")
                self.gui_result = gui.add_markdown("")
            with gui.add_folder("Files"):
                self.gui_save_dataset = gui.add_button("Save dataset")
                self.gui_load_dataset = gui.add_button("Load dataset")
                self.gui_save_results = gui.add_button("Save results")
                self.gui_load_results = gui.add_button("Load results")
                self.gui_files_status = gui.add_markdown("")
        with tabs.add_tab("ROI", icon=viser.Icon.CROP):
            self.gui_roi_x = gui.add_multi_slider("ROI x [px]", 0, 4096, 1, (0, 4096))
            self.gui_roi_y = gui.add_multi_slider("ROI y [px]", 0, 4096, 1, (0, 4096))
            self.gui_roi_pick = gui.add_button("Pick two corners on the image")
            self.gui_roi_save = gui.add_button("Save parameters file")
            self.gui_roi_status = gui.add_markdown("")
        with tabs.add_tab("Poses", icon=viser.Icon.TARGET):
            self.gui_site = gui.add_markdown("")
            self.gui_ranking = gui.add_markdown("no poses yet")
            self.gui_pushes = gui.add_markdown("")
            self.gui_pose_details = gui.add_markdown("click a pose in the scene for what ranked it there")
        with tabs.add_tab("Tuning", icon=viser.Icon.ADJUSTMENTS):
            self.gui_tunables = {}
            params = self.store.latest()
            for t in TUNABLES:
                value = get_path(params, t.path)
                if t.integer:
                    handle = gui.add_number(t.label, int(value), min=int(t.min), max=int(t.max), step=1)
                else:
                    handle = gui.add_slider(t.label, t.min, t.max, t.step, float(value))
                self.gui_tunables[t.path] = handle
                handle.on_update(lambda ev, path=t.path: self.set_tunable(path, ev.target.value))
            self.gui_tuning_status = gui.add_markdown("")
            self.gui_mark_visited = gui.add_button(
                "Mark the best pose visited", hint="as a controller reports a strike: lambda_4 then favours others"
            )
            self.gui_params_save = gui.add_button("Save parameters file")
            self.gui_params_load = gui.add_button("Load parameters file")
            self.gui_params_reset = gui.add_button("Reset to defaults")

        self.gui_camera.on_update(lambda _: self._camera_changed())
        self.gui_capture.on_update(lambda _: self.redraw())
        self.gui_frame.on_update(lambda _: self.redraw())
        self.gui_view.on_click(lambda ev: self.view_from_camera(ev.client))
        self.gui_click_view.on_click(lambda ev: self.click_view(ev.client))
        self.gui_overlay.on_update(lambda _: self.redraw())
        self.gui_run_icp.on_click(lambda _: self.run_icp())
        self.gui_show_scene.on_update(lambda _: self._show_scene(self.gui_show_scene.value))
        self.gui_delete.on_click(lambda _: self.delete_selected())
        self.gui_step1.on_click(lambda _: self.run_step(1))
        self.gui_step2.on_click(lambda _: self.run_step(2))
        self.gui_step3.on_click(lambda _: self.run_step(3))
        self.gui_save_dataset.on_click(lambda _: self.save_dataset())
        self.gui_load_dataset.on_click(lambda _: self.load_dataset())
        self.gui_save_results.on_click(lambda _: self.save_results())
        self.gui_load_results.on_click(lambda _: self.load_results())
        self.gui_roi_x.on_update(lambda _: self.roi_from_sliders())
        self.gui_roi_y.on_update(lambda _: self.roi_from_sliders())
        self.gui_roi_pick.on_click(lambda _: self.start_roi_pick())
        self.gui_roi_save.on_click(lambda _: self.save_params(self.gui_roi_status))
        self.gui_mark_visited.on_click(lambda _: self.mark_best_visited())
        self.gui_params_save.on_click(lambda _: self.save_params(self.gui_tuning_status))
        self.gui_params_load.on_click(lambda _: self.load_params())
        self.gui_params_reset.on_click(lambda _: self.reset_params())

    # ------------------------------------------------------------------ selection and the image plane
    @property
    def camera(self) -> str:
        return self.gui_camera.value

    @property
    def sample(self) -> int:
        return int(self.gui_capture.value)

    @property
    def frame(self) -> str:
        return self.gui_frame.value

    def image(self, camera: str) -> np.ndarray:
        if self.session.captures:
            return self.session.captures[self.sample].images[camera]
        return self._live_images.get(camera, np.zeros((600, 960, 3), np.uint8))

    def plane(self, camera: str | None = None) -> ImagePlane:
        camera = camera or self.camera
        h, w = self.image(camera).shape[:2]
        cams = self.session.cameras
        return ImagePlane.for_camera(cams.K[camera], cams.T_aux_cams[camera], w, h, IMAGE_DISTANCE_M)

    def on_image_ray(self, origin: np.ndarray, direction: np.ndarray) -> tuple[float, float] | None:
        """A click on the image plane: place the selected keypoint, or a ROI corner while picking one."""
        uv = self.plane().pixel_from_ray(origin, direction)
        if uv is not None:
            self.on_image_click(*uv)
        return uv

    def on_image_click(self, u: float, v: float) -> None:
        with self._lock:
            picking = self._roi_corners is not None
            if picking:
                self._roi_corners.append((u, v))
                corners = list(self._roi_corners)
                if len(corners) == 2:
                    self._roi_corners = None
        if picking:
            if len(corners) == 2:
                (u0, v0), (u1, v1) = corners
                self.set_roi(self.camera, (min(u0, u1), min(v0, v1), max(u0, u1) + 1, max(v0, v1) + 1))
            else:
                self.gui_roi_status.content = f"corner 1 at ({u:.0f}, {v:.0f}); click the opposite corner"
            return
        if not self.session.captures:
            self.gui_kp_status.content = "No stored captures: start the app with captures to click keypoints."
            return
        k = self.session.place(self.camera, self.sample, self.frame, u, v)
        self.gui_kp_status.content = f"{k.camera} capture {k.sample} {k.frame}: ({k.u:.1f}, {k.v:.1f}) px"
        self.redraw()

    def delete_selected(self) -> None:
        removed = self.session.delete(self.camera, self.sample, self.frame)
        self.gui_kp_status.content = "deleted" if removed else "no keypoint to delete for this selection"
        self.redraw()

    def view_from_camera(self, client: viser.ClientHandle | None) -> None:
        """Put a browser's view at the selected camera, looking at its image."""
        if client is None:
            return
        self._click_view_clients.discard(client.client_id)
        T = self.session.cameras.T_aux_cams[self.camera]
        plane = self.plane()
        with client.atomic():
            client.camera.position = T[:3, 3]
            client.camera.look_at = plane.T_aux_plane[:3, 3]
            client.camera.up_direction = -T[:3, 1]
            client.camera.fov = 2 * np.arctan(0.5 * plane.height_m / IMAGE_DISTANCE_M) * 1.15

    def _camera_changed(self) -> None:
        self.redraw(roi_sliders=True)
        clients = self.server.get_clients()
        for client_id in list(self._click_view_clients):
            self.click_view(clients.get(client_id))  # the view follows to the new camera's image

    def click_view(self, client: viser.ClientHandle | None) -> None:
        """Show a browser the selected image face-on, filling the part of its view the panel leaves free, with the
        3D scene hidden: a 2D view of the image at its own resolution (PNG), zoomed by scrolling. It follows a
        change of camera until "View from camera" is pressed."""
        if client is None:
            return
        self._click_view_clients.add(client.client_id)
        self.gui_show_scene.value = False
        plane = self.plane()
        R, centre = plane.T_aux_plane[:3, :3], plane.T_aux_plane[:3, 3]
        width_px = max(client.camera.image_width, 1) - PANEL_WIDTH_PX
        height_px = max(client.camera.image_height, 1)
        px_per_m = 0.95 * min(height_px / plane.height_m, max(width_px, 1) / plane.width_m)
        fov = np.deg2rad(CLICK_VIEW_FOV_DEG)
        distance = client.camera.image_height / px_per_m / (2 * np.tan(fov / 2))
        look_at = centre + R[:, 0] * (PANEL_WIDTH_PX / 2 / px_per_m)  # the image left of centre, clear of the panel
        with client.atomic():
            client.camera.fov = fov
            client.camera.position = look_at - R[:, 2] * distance
            client.camera.look_at = look_at
            client.camera.up_direction = -R[:, 1]

    # ------------------------------------------------------------------ drawing
    def redraw(self, roi_sliders: bool = False) -> None:
        # Callbacks and the live loop redraw from their own threads: a node made anew by one while another makes it
        # is removed under it (viser then refuses to set it up).
        with self._draw_lock:
            self._redraw(roi_sliders)

    def _redraw(self, roi_sliders: bool) -> None:
        camera, plane = self.camera, self.plane()
        image = self.image(camera)
        if self.session.captures and self.gui_overlay.value:
            mask = self.session.robot_overlay(camera, self.sample)
            image = image.copy()
            image[mask] = (0.55 * image[mask] + 0.45 * np.array(MODEL)).astype(np.uint8)
        wxyz = vtf.SO3.from_matrix(plane.T_aux_plane[:3, :3]).wxyz
        # Stored captures go lossless, so that a click lands on the pixel seen; live images as JPEG, for speed.
        fmt = "png" if self.session.captures else "jpeg"
        with self.server.atomic():
            node = self.server.scene.add_image(
                "/image", image, plane.width_m, plane.height_m, format=fmt, wxyz=wxyz, position=plane.T_aux_plane[:3, 3]
            )
            node.on_click(lambda ev: self.on_image_ray(np.asarray(ev.ray_origin), np.asarray(ev.ray_direction)))
            self.image_node = node
            self._draw_keypoints(plane, camera)
            self._draw_roi(plane, camera)
        if roi_sliders:
            self._roi_to_sliders(camera, image.shape)

    def _draw_keypoints(self, plane: ImagePlane, camera: str) -> None:
        scene = self.server.scene
        if not self.session.captures:
            return
        sample = self.sample
        model_uv = self.session.projections(camera, sample)
        clicked, lines, lines_sel, text = [], [], [], []
        for name in self.session.model.names:
            k = self.session.get(camera, sample, name)
            m = model_uv[name]
            if k is None:
                continue
            clicked.append(plane.local(k.u, k.v, -2e-3))
            residual = float(np.hypot(k.u - m[0], k.v - m[1]))
            segment = [plane.local(k.u, k.v, -2e-3), plane.local(*m, -2e-3)]
            (lines_sel if name == self.frame else lines).append(segment)
            text.append(f"| {name} | {k.u:.1f}, {k.v:.1f} | {m[0]:.1f}, {m[1]:.1f} | {residual:.1f} |")
        model_pts = np.array([plane.local(*m, -1e-3) for m in model_uv.values() if np.all(np.isfinite(m))])
        prefix = "/image"
        for name, m in model_uv.items():
            if np.all(np.isfinite(m)):
                scene.add_label(f"{prefix}/labels/{name}", name, position=plane.local(*m, -1e-3), anchor="bottom-left")
        scene.add_point_cloud(
            f"{prefix}/model", model_pts.reshape(-1, 3), colors=MODEL, point_size=0.008, point_shape="circle"
        )
        scene.add_point_cloud(
            f"{prefix}/clicked",
            np.array(clicked).reshape(-1, 3),
            colors=CLICKED,
            point_size=0.008,
            point_shape="circle",
        )
        segments = np.array(lines + lines_sel).reshape(-1, 2, 3)
        scene.add_line_segments(
            f"{prefix}/residuals", segments, colors=(255, 255, 255), thickness=2.0, thickness_units="screen"
        )
        keypoints, _, errors = self.session.residuals()
        worst = [
            f"| {k.camera} | {k.sample} | {k.frame} | {e:.1f}{' (check this click)' if suspect else ''} |"
            for k, e, suspect in worst_keypoints(keypoints, errors, 5)
        ]
        self._update_guide()
        self.gui_result.content = (
            "This capture:\n\n| frame | clicked | model | residual [px] |\n|---|---|---|---|\n"
            + "\n".join(text)
            + "\n\nLargest residuals:\n\n| camera | capture | frame | residual [px] |\n|---|--:|---|--:|\n"
            + "\n".join(worst)
            + f"\n\nAll keypoints: {len(keypoints)}, reprojection RMS {rms(errors):.2f} px"
            + f"\n\np_aux = {np.round(self.session.calibration.T_base_aux[:3, 3], 4).tolist()} m, "
            + f"dq = {np.round(np.rad2deg(self.session.calibration.joint_offsets), 3).tolist()} deg"
        )

    def _draw_roi(self, plane: ImagePlane, camera: str) -> None:
        roi = get_roi(self.store.latest(), camera)
        if roi is None:
            self.server.scene.add_line_segments("/image/roi", np.zeros((0, 2, 3)), colors=ROI_COLOUR)
            return
        x0, y0, x1, y1 = roi
        corners = [plane.local(u - 0.5, v - 0.5, -3e-3) for u, v in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))]
        segments = np.stack([np.array(corners), np.roll(np.array(corners), -1, axis=0)], axis=1)
        self.server.scene.add_line_segments(
            "/image/roi", segments, colors=ROI_COLOUR, thickness=3.0, thickness_units="screen"
        )

    # ------------------------------------------------------------------ calibration steps and files
    def run_step(self, step: int) -> None:
        losses: list[str] = []

        def on_iteration(i: int, loss: float) -> None:
            losses.append(f"| {i} | {loss:.2f} |")
            self.gui_loss.content = f"**Step {step}**\n\n| iteration | loss [px^2] |\n|---|---|\n" + "\n".join(losses)

        try:
            solve = self.session.run_step(step, on_iteration)
        except (ValueError, ConfigError) as e:
            self.gui_loss.content = f"**Step {step} not run**: {e}"
            return
        seen = solve.observability
        self.gui_loss.content += (
            f"\n\n{'converged' if solve.converged else 'not converged'} in {solve.iterations} iterations, "
            f"{solve.time_s:.2f} s; {seen.equations} equations for {len(seen.unknowns)} unknowns, condition number "
            f"{seen.condition:.1f}; residual sigma {solve.residual_sigma:.2f} px\n\n{standard_errors_text(solve)}"
        )
        self.redraw()

    def run_icp(self) -> None:
        """Register the cameras (the workbench's ICP, which writes the cameras file) and use them for the steps."""
        if self.files.run_icp is None:
            return
        self.gui_guide.content = "running ICP on the static scene ..."
        try:
            cameras = self.files.run_icp()
        except (ValueError, ConfigError, RuntimeError) as e:
            self.gui_guide.content = f"**ICP failed**: {e}"
            return
        self.session.set_cameras(cameras)
        self.redraw()

    def _update_guide(self) -> None:
        """What each step needs and what is clicked, and where the cameras come from."""
        lines = []
        if self.session.cameras_missing:
            lines.append(f"**Cameras**: {self.session.cameras_missing}")
        else:
            lines.append("**Cameras**: from ICP")
        for step, what in ((1, "p_aux"), (2, "joint offsets"), (3, "both")):
            needs = self.session.requirements(step)
            mark = "ready" if all(r.met for r in needs) else "needs more"
            lines.append(f"- step {step} ({what}), {mark}: " + "; ".join(map(str, needs)))
        per_capture = self.session.clicked_per_capture()
        n = len(self.session.captures)
        here = per_capture.get(self.sample, 0)
        lines.append(
            f"\nClicked on {len(per_capture)} of {n} captures; this capture: {here} of "
            f"{len(self.camera_names) * len(self.session.model.names)} keypoints (every frame in each camera)"
        )
        self.gui_guide.content = "\n".join(lines)

    def _write(self, path: Path | None, data: bytes, what: str) -> None:
        if path is None or self.files.write is None:
            self.gui_files_status.content = f"no {what} file given (start the app with one)"
            return
        self.files.write(path, data)
        self.gui_files_status.content = f"saved {what} to {path}"

    def save_dataset(self) -> None:
        self._write(self.files.dataset, self.session.dataset_text().encode(), "dataset")

    def load_dataset(self) -> None:
        path = self.files.dataset
        try:
            if path is None:
                raise ConfigError("no dataset file given")
            n = self.session.load_dataset_text(Path(path).read_text(), str(path))
            self.gui_files_status.content = f"loaded {n} keypoints from {path}"
        except (OSError, ConfigError) as e:
            self.gui_files_status.content = f"not loaded: {e}"
        self.redraw()

    def save_results(self) -> None:
        self._write(self.files.results, self.session.results_yaml(), "results")

    def load_results(self) -> None:
        try:
            if self.files.results is None:
                raise ConfigError("no results file given")
            self.session.load_results(load_robot_calibration(self.files.results))
            self.gui_files_status.content = f"loaded results from {self.files.results}"
        except ConfigError as e:
            self.gui_files_status.content = f"not loaded: {e}"
        self.redraw()

    # ------------------------------------------------------------------ ROI
    def set_roi(self, camera: str, roi: tuple[float, float, float, float]) -> str | None:
        roi = tuple(round(v) for v in roi)
        error = self._set_param("image_segmentation.rois", rois_with(self.store.latest(), camera, roi))
        self.gui_roi_status.content = error or f"{camera} ROI: {roi}"
        self.redraw(roi_sliders=True)
        return error

    def start_roi_pick(self) -> None:
        with self._lock:
            self._roi_corners = []
        self.gui_roi_status.content = "click the ROI's first corner on the image"

    def roi_from_sliders(self) -> None:
        if getattr(self, "_syncing_roi", False):
            return
        (x0, x1), (y0, y1) = self.gui_roi_x.value, self.gui_roi_y.value
        if x1 > x0 and y1 > y0:
            self.set_roi(self.camera, (x0, y0, x1, y1))

    def _roi_to_sliders(self, camera: str, shape: tuple[int, ...]) -> None:
        h, w = shape[:2]
        x0, y0, x1, y1 = get_roi(self.store.latest(), camera) or (0, 0, w, h)
        self._syncing_roi = True
        try:
            self.gui_roi_x.max, self.gui_roi_y.max = w, h
            self.gui_roi_x.value, self.gui_roi_y.value = (min(x0, w), min(x1, w)), (min(y0, h), min(y1, h))
        finally:
            self._syncing_roi = False

    # ------------------------------------------------------------------ tuning
    def _set_param(self, path: str, value) -> str | None:
        return self.store.set_value(path, value)

    def set_tunable(self, path: str, value) -> str | None:
        """Apply a tuning value from the next frame on, or refuse it with the reason (the handle goes back)."""
        if get_path(self.store.latest(), path) == value:
            return None  # e.g. the handle echoing a value just loaded: nothing changes
        error = self._set_param(path, value)
        if error is None:
            self.gui_tuning_status.content = f"{path} = {value}: applied from the next frame"
            return None
        self.gui_tuning_status.content = f"**refused**: {error}"
        handle = self.gui_tunables[path]
        current = get_path(self.store.latest(), path)
        if handle.value != current:
            handle.value = current
        return error

    def _sync_tunables(self) -> None:
        params = self.store.latest()
        for path, handle in self.gui_tunables.items():
            value = get_path(params, path)
            if handle.value != value:
                handle.value = value

    def save_params(self, status) -> None:
        if self.files.params is None:
            status.content = "no parameters file given (start the app with one)"
            return
        self.files.write(self.files.params, self.store.to_yaml())
        status.content = f"saved the parameters to {self.files.params}"

    def load_params(self) -> None:
        try:
            if self.files.params is None:
                raise ConfigError("no parameters file given")
            self.store.replace(load_params(self.files.params))
            self.gui_tuning_status.content = f"loaded {self.files.params}"
        except ConfigError as e:
            self.gui_tuning_status.content = f"**not loaded**: {e}"
            return
        self._sync_tunables()
        self.redraw(roi_sliders=True)

    def reset_params(self) -> None:
        self.store.replace(PipelineParams())
        self._sync_tunables()
        self.gui_tuning_status.content = "reset to the defaults"
        self.redraw(roi_sliders=True)

    # ------------------------------------------------------------------ live scene
    def _load_urdf(self, urdf_path: Path | None):
        if urdf_path is None:
            return None
        import yourdfpy
        from viser.extras import ViserUrdf

        T_aux_base = np.linalg.inv(self.session.calibration.T_base_aux)
        self.server.scene.add_frame(
            "/robot", wxyz=vtf.SO3.from_matrix(T_aux_base[:3, :3]).wxyz, position=T_aux_base[:3, 3], show_axes=False
        )
        urdf = yourdfpy.URDF.load(str(urdf_path), mesh_dir=str(Path(urdf_path).parent))
        viser_urdf = ViserUrdf(self.server, urdf, root_node_name="/robot")
        names = viser_urdf.get_actuated_joint_names()
        self._urdf_order = [self.session.robot.joint_names.index(n) for n in names]
        viser_urdf.update_cfg(np.zeros(len(names)))
        return viser_urdf

    def _show_scene(self, visible: bool) -> None:
        with self.server.atomic():
            for name, handle in list(self.server.scene._handle_from_node_name.items()):
                if name == "/cloud" or name.startswith(("/robot/", "/rocks/", "/poses/")):
                    handle.visible = visible

    def show_robot(self, q: np.ndarray) -> None:
        if self._urdf is not None:
            q = np.asarray(q, float) + np.asarray(self.session.calibration.joint_offsets)
            self._urdf.update_cfg(q[self._urdf_order])

    def mark_best_visited(self) -> None:
        """Queue the best pose of the newest frame as visited (`take_visited` hands it to the pipeline)."""
        with self._lock:
            best = self._best_pose_base
            if best is not None:
                self._visited.append(best.copy())
        where = "" if best is None else ", ".join(f"{v:.2f}" for v in best)
        self.gui_tuning_status.content = "no pose to mark yet" if best is None else f"marked visited: ({where}) m"

    def take_visited(self, frame=None) -> list[np.ndarray]:
        """The poses marked visited since the last call (base frame), oldest first."""
        with self._lock:
            out, self._visited = self._visited, []
        return out

    def observe(self, frame, result) -> None:
        """Live-loop observer: the robot at the frame's q, the robot-free cloud, the rocks, the ranked poses and their
        table, the newest images (at most every SCENE_UPDATE_PERIOD_S, so that the app leaves the loop its frames)."""
        best = next((p.pose.position_base for p in result.poses if p.rank == 0), None)
        with self._lock:
            self._best_pose_base = None if best is None else np.asarray(best, np.float64)
        now = time.monotonic()
        if now - self._last_scene_update < SCENE_UPDATE_PERIOD_S:
            return
        self._last_scene_update = now
        self.gui_ranking.content = ranking_table(result.poses)
        self.gui_site.content = site_panel(result.site)
        self.gui_pushes.content = push_table(result.pushes)
        points = np.asarray(result.cloud_scene_aux, np.float32)
        if len(points) > MAX_CLOUD_POINTS:
            points = points[:: int(np.ceil(len(points) / MAX_CLOUD_POINTS))]
        z = points[:, 2] if len(points) else np.zeros(0)
        shade = np.clip((z - z.min()) / max(np.ptp(z), 1e-6), 0, 1) if len(z) else z
        colors = (np.stack([0.3 + 0.7 * shade, 0.5 + 0.3 * shade, 1.0 - 0.6 * shade], 1) * 255).astype(np.uint8)
        with self.server.atomic():
            self.show_robot(frame.q)
            self._cloud = self.server.scene.add_point_cloud(
                "/cloud", points, colors=colors, point_size=0.01, precision="float32", visible=self.gui_show_scene.value
            )
            self._show_rocks_and_poses(result)
        if not self.session.captures and now - self._last_image_update >= LIVE_IMAGE_PERIOD_S:
            self._last_image_update = now
            self._show_live_image(frame, result)

    def _show_live_image(self, frame, result) -> None:
        """The selected camera's newest image with the rocks the pipeline found tinted on it, one colour per rock,
        and the frame it shows with a link to the same run in the Rerun viewer."""
        shown = next((c for c in frame.cameras if c.name == self.camera), None)
        if shown is None:
            return
        labels = rock_labels_in_image(result, shown.name, shown.K, shown.T_aux_cam, shown.rgb.shape[:2])
        self._live_images = {c.name: c.rgb for c in frame.cameras}
        self._live_images[shown.name] = tint_labels(shown.rgb, labels)
        rocks = len(np.unique(labels[labels > 0]))
        text = f"frame {frame.index}: {rocks} rocks in {shown.name}'s view"
        if self.rerun_link is not None:
            text += f" ([this frame in the Rerun viewer]({self.rerun_link(frame.index)}))"
        self.gui_frame_status.content = text
        self.redraw()

    def _show_rocks_and_poses(self, result) -> None:
        """The rocks' boxes and the ranked poses in the scene (aux frame): every pose's strike axis in one node,
        coloured by score, and a clickable tip for each of the best POSES_LISTED. The tips are made once and moved,
        since a node made anew with a click callback each frame slowed the app (and the loop) as a run went on."""
        scene, drawn = self.server.scene, set()
        for rock in result.rocks:
            name = f"/rocks/{rock.rock_id}"
            scene.add_box(
                name, ROCK_BOX, 2 * np.asarray(rock.half_extents), wireframe=True,
                wxyz=vtf.SO3.from_matrix(rock.rotation).wxyz, position=rock.centre,
            )  # fmt: skip
            drawn.add(name)
        for name in self._scene_nodes - drawn:
            scene.remove_by_name(name)
        self._scene_nodes = drawn
        T_aux_base = np.linalg.inv(result.T_base_aux)
        poses = sorted(result.poses, key=lambda p: p.rank)
        self._ranked = poses
        tips = np.array([T_aux_base[:3, :3] @ p.pose.position_base + T_aux_base[:3, 3] for p in poses]).reshape(-1, 3)
        axes = np.array([T_aux_base[:3, :3] @ p.pose.strike_axis_base for p in poses]).reshape(-1, 3)
        scores = np.array([p.score for p in poses])
        s = (scores - scores.min()) / np.ptp(scores) if len(scores) and np.ptp(scores) > 0 else np.ones(len(scores))
        colours = np.stack([40 + 215 * s, 60 + 180 * s, 255 - 215 * s], axis=1).astype(np.uint8).reshape(-1, 3)
        colours[:1] = BEST
        segments = np.stack([tips - POSE_ARROW_M * axes, tips], axis=1)
        scene.add_line_segments(
            "/poses/axes", segments, np.repeat(colours[:, None], 2, axis=1), thickness=4, thickness_units="screen"
        )
        pushes = np.array([[p.start_base, p.end_base] for p in result.pushes]).reshape(-1, 2, 3)
        scene.add_line_segments(
            "/pushes", pushes @ T_aux_base[:3, :3].T + T_aux_base[:3, 3], PUSH, thickness=6, thickness_units="screen"
        )
        for rank in range(POSES_LISTED):
            if rank not in self._tips:
                self._tips[rank] = scene.add_icosphere(f"/poses/tip_{rank}", 0.03, BEST if rank == 0 else TIP)
                self._tips[rank].on_click(lambda _, rank=rank: self._show_pose_details(self._ranked[rank]))
            handle = self._tips[rank]
            handle.visible = rank < len(poses)
            if rank < len(poses):
                handle.position = tips[rank]

    def _show_pose_details(self, pose) -> None:
        self.gui_pose_details.content = pose_details(pose)


def pose_details(pose) -> str:
    """What ranked a pose where it is: rank, score, each criterion raw and normalised, source, rock, age."""
    from pipeline.prioritisation import CRITERIA, RAW_CRITERIA

    rows = [f"| {n} | {pose.raw_criteria[j]:.3f} ({r}) | {pose.criteria[j]:.2f} |"
            for j, (n, r) in enumerate(zip(CRITERIA, RAW_CRITERIA, strict=True))]  # fmt: skip
    head = f"**pose #{pose.rank}**: score {pose.score:.3f}, {pose.pose.proto.source} rock {pose.pose.proto.rock_id}"
    head += f", seen {pose.temporal} frames (track {pose.track_id})"
    if pose.ends_on:
        ends_on = {"bar": "a bar", "opening": "an opening", "rock": "another rock"}[pose.ends_on]
        head += f"; its strike line ends on {ends_on}"
    return "\n".join([head, "", "| criterion | raw | normalised |", "|:--|--:|--:|", *rows])


def site_panel(site) -> str:
    """The site's numbers (pipeline/site.py) in one line each, for the operator; "" before the first frame."""
    if site is None:
        return ""
    since = "not seen clear yet" if site.since_clear_s is None else f"{site.since_clear_s:.0f} s ago"
    lines = [f"**grate**: {site.rocks} rocks"]
    if site.occupancy is not None:
        lines[0] += f", {100 * site.occupancy:.0f} % covered"
    if site.oversize is not None:
        lines.append(f"too large to pass: {site.oversize}")
    lines += [f"last clear: {since}", f"poses offered: {site.offered}, visited so far: {site.visited}"]
    return "  \n".join(lines)


def ranking_table(poses) -> str:
    """The best POSES_LISTED poses as a Markdown table: rank, score, the normalised criteria, source, rock."""
    from pipeline.prioritisation import CRITERIA

    if not poses:
        return "no poses this frame"
    ranked = sorted(poses, key=lambda p: p.rank)[:POSES_LISTED]
    lines = ["| # | score | " + " | ".join(CRITERIA) + " | source | rock |", "|--:" * (len(CRITERIA) + 4) + "|"]
    for p in ranked:
        criteria = " | ".join(f"{c:.2f}" for c in p.criteria)
        lines.append(f"| {p.rank} | {p.score:.2f} | {criteria} | {p.pose.proto.source} | {p.pose.proto.rock_id} |")
    more = len(poses) - len(ranked)
    return "\n".join(lines + (["", f"... and {more} more"] if more > 0 else []))


def push_table(pushes) -> str:
    """The suggested pushes (pipeline/reposition.py) as a Markdown table: rock, why, direction, stroke; "" for none."""
    if not pushes:
        return ""
    lines = [
        "**pushes** (rocks that offer no strike)",
        "",
        "| rock | why | toward (base xy) | stroke m |",
        "|--:|:--|:--|--:|",
    ]
    for p in pushes:
        x, y = p.direction_base[:2]
        lines.append(f"| {p.rock_id} | {p.reason} | ({x:+.2f}, {y:+.2f}) | {p.stroke_m:.2f} |")
    return "\n".join(lines)


def rock_labels_in_image(result, camera: str, K: np.ndarray, T_aux_cam: np.ndarray, shape: tuple[int, int]):
    """(H, W) int32 rock id per pixel of a camera image (0: none): the image branch's instances where it ran on this
    camera, else the point-cloud branch's rock points projected, each grown to a few pixels."""
    import cv2

    from pipeline.image_segmentation import ImageSegmentationDetails

    details = result.segmentation_details.get("img")
    if isinstance(details, ImageSegmentationDetails) and details.masks is not None:
        for masks in details.masks.cameras:
            if masks.name == camera and masks.instances.labels.shape == tuple(shape):
                return masks.instances.labels.astype(np.int32)
    labels = np.zeros(shape, np.int32)
    points = np.asarray(result.cloud_rocks_aux, np.float64)
    if not len(points):
        return labels
    T = np.linalg.inv(np.asarray(T_aux_cam, np.float64))
    p_cam = points @ T[:3, :3].T + T[:3, 3]
    front = p_cam[:, 2] > 0.05
    uvw = p_cam[front] @ np.asarray(K, np.float64).T
    u, v = np.rint(uvw[:, 0] / uvw[:, 2]).astype(int), np.rint(uvw[:, 1] / uvw[:, 2]).astype(int)
    inside = (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
    labels[v[inside], u[inside]] = np.asarray(result.rock_labels)[front][inside]
    return cv2.dilate(labels.astype(np.float32), np.ones((5, 5), np.uint8)).astype(np.int32)


def tint_labels(image: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """The image with each labelled pixel blended half-way to its label's colour (golden-angle hues)."""
    import colorsys

    out = image.copy()
    for label in np.unique(labels[labels > 0]):
        colour = np.array(colorsys.hsv_to_rgb((0.618 * int(label)) % 1.0, 0.8, 1.0)) * 255
        mask = labels == label
        out[mask] = (0.5 * out[mask] + 0.5 * colour).astype(np.uint8)
    return out
