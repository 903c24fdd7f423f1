"""Log a run to Rerun: each `Frame` and its `Result`, after the step returns (an observer, never in the hot path).

Entity layout (the robot base frame is the world frame):
    world                                   ViewCoordinates RIGHT_HAND_Z_UP (static)
    world/robot/<robot>/visual_geometries   URDF geometry in named link frames (static; joint origins at /tf_static)
    world/robot/root                        connects the URDF root link's frame to world (static)
    world/robot/joints/<joint>              joint transform at Frame.q
    world/aux                               T_base_aux
    world/aux/<cam>                         T_aux_cam
    world/aux/<cam>/image                   Pinhole (K, resolution, RDF)
    world/aux/<cam>/image/rgb               JPEG
    world/aux/<cam>/grid                    Pinhole of the cloud's pixel grid (every stride-th pixel)
    world/aux/<cam>/grid/depth              the camera's depth on that grid, uint16 mm, 0 = invalid
    world/aux/<cam>/grid/truth/robot_mask   SegmentationImage (simulated frames only)
    world/aux/<cam>/grid/truth/rock_ids     SegmentationImage (simulated frames only)
    world/aux/<cam>/grid/depth_filtered     the depth after the bilateral and the self-filter (robot NaN)
    world/aux/<cam>/grid/robot_mask         the self-filter's robot mask M(t)
    world/aux/<cam>/grid/background         the background model B(t)
    world/aux/<cam>/grid/dynamic            the dynamic matrix D(t) (frames left before a pixel may update B)
    world/aux/<cam>/grid/filled             the filled depth I_filled(t)
    world/aux/points/<cam>                  Points3D of the camera's filled depth
    world/aux/stacks/<stage>                each filter's output: workspace, scene (robot-free, an output of the
                                            system), box, box_robot_free, rocks (coloured by rock id)
    world/aux/rocks                         Boxes3D of the segmented rocks, labelled with their volumes
    world/poses/...                         stage 4: normal clusters, proto, candidate and ranked poses
                                            (poses.py)
    world/aux/<cam>/image/img/..., world/aux/<cam>/grid/img/..., world/aux/img_rocks/<cam>, world/img_rocks, img/...
                                            the image branch: ROI, masks, labelled clouds, fused rocks, model
                                            input, age of the masks in use (image_branch.py)
    poses/<count>                           stage 4's per-frame pose counts
    timings/<stage>                         stage wall time [ms]
    log                                     warnings: the pipeline's guards (Result.warnings), frames that could not
                                            be logged in full
"""

from __future__ import annotations

import atexit
import os
import uuid
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr
from rerun.urdf import UrdfJoint, UrdfTree

from pipeline.config import PipelineParams, PrioritisationParams, parameter_changes, to_dict
from pipeline.frames import CameraFrame, CameraResult, CameraTruth, Frame, Result
from workbench.sinks.rerun import image_branch as rerun_image
from workbench.sinks.rerun.blueprint import blueprint
from workbench.sinks.rerun.images import (
    depth_image,
    jpeg_image,
    rock_annotations,
    rock_boxes,
    rock_ids_image,
    segmentation_image,
)
from workbench.sinks.rerun.payload import MAX_POINTS_PER_CAMERA, MAX_POINTS_PER_STACK, STACK_CLOUDS, decimated
from workbench.sinks.rerun.poses import log_poses
from workbench.sinks.rerun.viewer import WebViewer, free_port

ROBOT_CLASS = 1
# Per-camera point colours (RGB), cycled when there are more cameras.
STACK_COLOURS = {
    "workspace": (150, 150, 150),
    "scene": (90, 160, 230),
    "box": (230, 170, 60),
    "box_robot_free": (200, 120, 40),
}
CAMERA_COLOURS = np.array([[230, 90, 40], [40, 140, 230], [60, 190, 90], [200, 60, 200]], np.uint8)


def _flatten(tree: dict, prefix: str = "") -> list[tuple[str, object]]:
    """Nested dict -> [(dotted path, leaf value)]."""
    out: list[tuple[str, object]] = []
    for key, value in tree.items():
        path = f"{prefix}{key}"
        out += _flatten(value, f"{path}.") if isinstance(value, dict) else [(path, value)]
    return out


def _transform(T_parent_child: np.ndarray) -> rr.Transform3D:
    """(4, 4) rigid transform -> Rerun transform of the child entity in its parent."""
    return rr.Transform3D(translation=T_parent_child[:3, 3], mat3x3=T_parent_child[:3, :3])


_ROBOT_CLASSES = [
    rr.AnnotationInfo(id=0, label="background", color=(0, 0, 0, 0)),
    rr.AnnotationInfo(id=ROBOT_CLASS, label="robot", color=(255, 40, 40)),
]


def _dynamic_colours() -> list[rr.AnnotationInfo]:
    """D(t) = 0 (static) transparent; frames still to wait shade from yellow (few) to red (many)."""
    infos = [rr.AnnotationInfo(id=0, label="static", color=(0, 0, 0, 0))]
    for d in range(1, 256):
        t = min(d / 15.0, 1.0)
        infos.append(rr.AnnotationInfo(id=d, label=f"D={d}", color=(255, int(230 * (1 - t)), 0)))
    return infos


class RerunSink:
    """Logs frames and results to an .rrd file and/or a live viewer. One explicit recording stream per sink."""

    def __init__(
        self,
        app_id: str,
        rrd_path: Path | None,
        serve: bool = False,
        bind_ip: str = "127.0.0.1",
        grpc_port: int = 0,
        web_port: int = 0,
        urdf_path: Path | None = None,
        joint_names: Sequence[str] = (),
        camera_names: Sequence[str] = (),
        T_base_aux: np.ndarray | None = None,
        t_max: int = PrioritisationParams().t_max,
        focus_base: np.ndarray | None = None,
        rrd_part_frames: int = 0,
    ) -> None:
        """`grpc_port`/`web_port` 0 pick free ports. `joint_names` give the order of `Frame.q` (URDF joint names);
        `camera_names` (the rig's) get an image view each in the default layout and a colour each. `t_max` is the
        temporal-consistency bound the poses' opacity is scaled by; the 3D views look at `focus_base` (3,), e.g. the
        grate's centre, when given.

        `T_base_aux` (4, 4), when given, is the aux pose for the whole run, logged once; otherwise each Result's
        calibrated `T_base_aux` is logged on the frames where it changes.

        `rrd_part_frames` > 0 writes the recording in parts of that many frames, NAME-000.rrd, NAME-001.rrd, ...,
        each complete in itself (its static data logged again) and all of one recording, which `rerun NAME-*.rrd`
        opens as one. A new stream per part is what bounds the sink's memory over a long run: the Rerun SDK keeps
        a share of what a stream has written to a file (docs/experiments/reliability.md).
        """
        if rrd_path is None and not serve:
            raise ValueError("RerunSink: nothing to log to: give rrd_path and/or serve=True")
        if rrd_part_frames < 0 or (rrd_part_frames and (rrd_path is None or serve)):
            raise ValueError(
                "RerunSink: a recording in parts needs an rrd_path and no serving (a stream's gRPC server ends "
                f"with the stream); got rrd_part_frames={rrd_part_frames}, rrd_path={rrd_path}, serve={serve}"
            )
        self.viewer_url: str | None = None
        self._app_id, self._recording_id = app_id, str(uuid.uuid4())
        self._rec = rr.RecordingStream(app_id, recording_id=self._recording_id)
        self._rrd_path = Path(rrd_path) if rrd_path is not None else None
        self._part_frames, self._part, self._frames_in_part = rrd_part_frames, 0, 0
        self._tmp_path: Path | None = None
        self._web: WebViewer | None = None
        self._closed = False
        self._t_max = t_max
        self._params: PipelineParams | None = None
        self._camera_colour = {name: CAMERA_COLOURS[i % len(CAMERA_COLOURS)] for i, name in enumerate(camera_names)}
        self._blueprint = blueprint(camera_names, focus_base)
        self._forget_logged()

        sinks: list[rr.FileSink | rr.GrpcServerSink] = []
        if self._rrd_path is not None:
            self._rrd_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(self._file_sink())
        if serve:
            grpc_port = grpc_port or free_port(bind_ip)
            # Newest first: a viewer opened on a long run shows the present (and a link's recent frame) at once, and
            # the history fills in behind it, instead of replaying the run from its first frame.
            sinks.append(rr.GrpcServerSink(bind_ip=bind_ip, port=grpc_port, newest_first=True))
        self._rec.set_sinks(*sinks, default_blueprint=self._blueprint)
        if serve:
            grpc_url = f"rerun+http://{bind_ip}:{grpc_port}/proxy"
            web_port = web_port or free_port(bind_ip)
            try:
                self._web = WebViewer(bind_ip, web_port, grpc_url)
            except RuntimeError:
                self._rec.disconnect()
                if self._tmp_path is not None:
                    self._tmp_path.unlink(missing_ok=True)
                raise
            # The viewer is a child process: stop it even when the caller never reaches close().
            atexit.register(self._stop_web_viewer)
            self.viewer_url = self._web.url

        self._T_base_aux = T_base_aux
        self._fixed_aux = T_base_aux is not None
        self._urdf_path, self._joint_names = urdf_path, joint_names
        self._joints = self._log_static()

    def _part_path(self) -> Path:
        """The final name of the file being written: NAME.rrd, or NAME-PART.rrd for a recording in parts."""
        assert self._rrd_path is not None
        if not self._part_frames:
            return self._rrd_path
        return self._rrd_path.with_name(f"{self._rrd_path.stem}-{self._part:03d}{self._rrd_path.suffix}")

    def _file_sink(self) -> rr.FileSink:
        # Written under a temporary name in the same folder and renamed once complete, so a crash never leaves a
        # half-written file under the final name (the rename is atomic on one file system).
        final = self._part_path()
        self._tmp_path = final.with_name(f".{final.name}.{os.getpid()}.partial")
        return rr.FileSink(str(self._tmp_path))

    def _finish_file(self) -> None:
        self._rec.flush()
        self._rec.disconnect()
        if self._tmp_path is not None and self._rrd_path is not None:
            os.replace(self._tmp_path, self._part_path())

    def _forget_logged(self) -> None:
        """What was logged once per stream (contexts, pinholes, series styles), to be logged again in a new one."""
        self._last_T_base_aux: np.ndarray | None = None
        self._last_T_aux_cam: dict[str, np.ndarray] = {}
        self._last_pinhole: dict[str, tuple[np.ndarray, tuple[int, int]]] = {}
        self._truth_contexts: set[str] = set()
        self._grid_contexts: set[str] = set()
        self._rocks_context = False
        self._last_grid_pinhole: dict[str, tuple[np.ndarray, tuple[int, int]]] = {}
        self._series: set[str] = set()
        self._pose_series: set[str] = set()
        self._image_branch = rerun_image.ImageBranchLogger()

    def _log_static(self) -> list[UrdfJoint]:
        """The world's axes, the fixed aux pose, the robot; its joints in `Frame.q` order."""
        self._rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if self._T_base_aux is not None:
            self._rec.log("world/aux", _transform(self._T_base_aux), static=True)
        return self._log_robot(self._urdf_path, self._joint_names) if self._urdf_path is not None else []

    def _next_part(self) -> None:
        """Finish the current part and go on in a new stream of the same recording, writing the next."""
        self._finish_file()
        self._part, self._frames_in_part = self._part + 1, 0
        self._rec = rr.RecordingStream(self._app_id, recording_id=self._recording_id)
        self._rec.set_sinks(self._file_sink(), default_blueprint=self._blueprint)
        self._forget_logged()
        self._log_static()
        params, self._params = self._params, None
        if params is not None:
            self.log_params(params)

    def _log_robot(self, urdf_path: Path, joint_names: Sequence[str]) -> list[UrdfJoint]:
        """Log the URDF under world/robot (static) and return its joints in `Frame.q` order."""
        tree = UrdfTree.from_file_path(urdf_path)
        joints = [tree.get_joint_by_name(name) for name in joint_names]
        missing = [name for name, j in zip(joint_names, joints, strict=True) if j is None]
        if missing:
            raise ValueError(f"RerunSink: joints {missing} are not in {urdf_path}")
        # The importer, not UrdfTree.log_urdf_to_recording: the latter takes "world/robot" as one escaped path part.
        # Geometry lands at world/robot/<robot name>/visual_geometries/<link>/..., the URDF's joint origins at
        # /tf_static; moving joints are then driven by transforms between the named link frames.
        self._rec.log_file_from_path(urdf_path, entity_path_prefix="world/robot", static=True)
        # The importer places links in named frames (the link names); the root link's frame is the base = world.
        root_tf = rr.Transform3D(parent_frame="tf#/world", child_frame=tree.root_link().name)
        self._rec.log("world/robot/root", root_tf, static=True)
        return joints

    def log_frame(self, frame: Frame, result: Result, bulk: bool = True) -> None:
        """Log one step. Data problems are logged as warnings at `log`; only programming errors raise.

        Without `bulk`, the step's images, stage-2 maps, truth masks and clouds are left out (the viewer goes on
        showing the last ones logged): its transforms, rocks' boxes, poses, image branch, joints, timings and
        warnings are logged as always (`SinkFeed.bulk_min_interval_s`)."""
        if self._part_frames and self._frames_in_part == self._part_frames:
            self._next_part()
        self._frames_in_part += 1
        rec = self._rec
        rec.set_time("frame", sequence=frame.index)
        rec.set_time("capture_time", timestamp=frame.stamp)

        if not self._fixed_aux and (
            self._last_T_base_aux is None or not np.array_equal(self._last_T_base_aux, result.T_base_aux)
        ):
            rec.log("world/aux", _transform(result.T_base_aux))
            self._last_T_base_aux = result.T_base_aux.copy()

        truths: Sequence[CameraTruth | None] = [None] * len(frame.cameras)
        if frame.truth is not None:
            if len(frame.truth.cameras) == len(frame.cameras):
                truths = frame.truth.cameras
            else:
                self._warn(f"frame {frame.index}: {len(frame.truth.cameras)} camera truths for {len(frame.cameras)}")
        captures = {cam.name: (cam, truth) for cam, truth in zip(frame.cameras, truths, strict=True)}
        for cam in frame.cameras:
            self._log_extrinsics(cam)
        self._log_rocks(result)
        if bulk:
            for cam in frame.cameras:
                self._log_camera(cam)
            for cam_result in result.cameras:
                self._log_grid(cam_result, *captures.get(cam_result.name, (None, None)))
                self._log_points(frame.index, cam_result.name, cam_result.points_aux)
            self._log_stacks(result)
        log_poses(rec, result, self._t_max, self._pose_series)
        self._image_branch.log(rec, result)
        for warning in result.warnings:
            self._warn(f"frame {frame.index}: {warning}")
        for count, why in (("obstructed", "their approach blocked"), ("unreachable", "unreachable")):
            if result.pose_counts.get(count):
                message = f"frame {frame.index}: {result.pose_counts[count]} candidate pose(s) {why}, dropped"
                rec.log("log", rr.TextLog(message, level=rr.TextLogLevel.INFO))

        if self._joints:
            if len(frame.q) == len(self._joints):
                for joint, angle in zip(self._joints, frame.q, strict=True):
                    rec.log(f"world/robot/joints/{joint.name}", joint.compute_transform(float(angle), clamp=False))
            else:
                self._warn(f"frame {frame.index}: q has {len(frame.q)} angles for {len(self._joints)} joints")

        for stage, seconds in result.timings_s.items():
            if stage not in self._series:
                rec.log(f"timings/{stage}", rr.SeriesLines(names=stage), static=True)
                self._series.add(stage)
            rec.log(f"timings/{stage}", rr.Scalars(seconds * 1e3))

    def _log_extrinsics(self, cam: CameraFrame) -> None:
        """The camera's pose in the aux frame, on the frames where it changes."""
        last_T = self._last_T_aux_cam.get(cam.name)
        if last_T is None or not np.array_equal(last_T, cam.T_aux_cam):
            self._rec.log(f"world/aux/{cam.name}", _transform(cam.T_aux_cam))
            self._last_T_aux_cam[cam.name] = cam.T_aux_cam.copy()

    def _log_camera(self, cam: CameraFrame) -> None:
        """The camera's pinhole, on the frames where it changes, and its RGB as a JPEG."""
        rec, base = self._rec, f"world/aux/{cam.name}"
        h, w = cam.shape
        last_pinhole = self._last_pinhole.get(cam.name)
        if last_pinhole is None or last_pinhole[1] != (h, w) or not np.array_equal(last_pinhole[0], cam.K):
            pinhole = rr.Pinhole(image_from_camera=cam.K, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF)
            rec.log(f"{base}/image", pinhole)
            self._last_pinhole[cam.name] = (cam.K.copy(), (h, w))

        jpeg = jpeg_image(cam.rgb)
        if jpeg is not None:
            rec.log(f"{base}/image/rgb", jpeg)
        else:
            self._warn(f"camera {cam.name}: JPEG encoding failed")

    def _log_grid(self, cam: CameraResult, capture: CameraFrame | None, truth: CameraTruth | None) -> None:
        """Stage-2 maps on the cloud's pixel grid, under a pinhole of that grid so they overlay in 2D views, with the
        camera's depth and the simulator's truth masks taken on the same grid. Rerun's cost grows with the bytes
        logged, so full-resolution maps would be most of the sink's work (docs/experiments/performance.md); the
        grid's pixels are the ones the pipeline reads."""
        rec, base = self._rec, f"world/aux/{cam.name}/grid"
        h, w = cam.filled_m.shape
        if cam.name not in self._grid_contexts:
            rec.log(base, rr.AnnotationContext(_ROBOT_CLASSES), static=True)
            rec.log(f"{base}/dynamic", rr.AnnotationContext(_dynamic_colours()), static=True)
            self._grid_contexts.add(cam.name)
        last = self._last_grid_pinhole.get(cam.name)
        if last is None or last[1] != (h, w) or not np.array_equal(last[0], cam.K_grid):
            rec.log(
                base, rr.Pinhole(image_from_camera=cam.K_grid, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF)
            )
            self._last_grid_pinhole[cam.name] = (cam.K_grid.copy(), (h, w))
        rec.log(f"{base}/depth_filtered", depth_image(cam.depth_self_filtered_m))
        rec.log(f"{base}/robot_mask", segmentation_image(cam.robot_mask.astype(np.uint8) * ROBOT_CLASS, opacity=0.5))
        rec.log(f"{base}/background", depth_image(cam.background_m))
        rec.log(f"{base}/dynamic", segmentation_image(np.clip(cam.dynamic, 0, 255).astype(np.uint8)))
        rec.log(f"{base}/filled", depth_image(cam.filled_m))
        if capture is None:
            return
        s = cam.stride
        if capture.depth_m[::s, ::s].shape != (h, w):
            self._warn(f"camera {cam.name}: its {capture.shape} depth at stride {s} is not the {h}x{w} grid")
            return
        rec.log(f"{base}/depth", depth_image(capture.depth_m[::s, ::s]))
        if truth is None:
            return
        truth_step = s  # the masks at the camera's resolution, sampled on the grid
        if truth.robot_mask.shape == truth.rock_ids.shape == (h, w):
            truth_step = 1  # already on the grid (`logged_parts`)
        elif truth.robot_mask.shape != capture.shape or truth.rock_ids.shape != capture.shape:
            self._warn(f"camera {cam.name}: truth masks are neither {capture.shape[0]}x{capture.shape[1]} nor {h}x{w}")
            return
        if cam.name not in self._truth_contexts:
            rec.log(f"{base}/truth/robot_mask", rr.AnnotationContext(_ROBOT_CLASSES), static=True)
            rec.log(f"{base}/truth/rock_ids", rr.AnnotationContext(rock_annotations()), static=True)
            self._truth_contexts.add(cam.name)
        robot = truth.robot_mask[::truth_step, ::truth_step].astype(np.uint8) * ROBOT_CLASS
        rec.log(f"{base}/truth/robot_mask", segmentation_image(robot, opacity=0.5))
        rec.log(f"{base}/truth/rock_ids", rock_ids_image(truth.rock_ids[::truth_step, ::truth_step]))

    def _log_stacks(self, result: Result) -> None:
        """Each filter's output cloud, and the rocks' points coloured by id."""
        rec = self._rec
        for name, field in STACK_CLOUDS.items():
            points = decimated(getattr(result, field), MAX_POINTS_PER_STACK)
            rec.log(f"world/aux/stacks/{name}", rr.Points3D(points, colors=STACK_COLOURS[name], radii=0.004))
        rec.log(
            "world/aux/stacks/rocks",
            rr.Points3D(result.cloud_rocks_aux, class_ids=np.asarray(result.rock_labels, np.uint16), radii=0.005),
        )

    def _log_rocks(self, result: Result) -> None:
        """The segmented rocks' oriented boxes, labelled with their volumes (and, once, the rocks' annotation context,
        which their points in the stacks share)."""
        if not self._rocks_context:
            self._rec.log("world/aux/stacks/rocks", rr.AnnotationContext(rock_annotations()), static=True)
            self._rec.log("world/aux/rocks", rr.AnnotationContext(rock_annotations()), static=True)
            self._rocks_context = True
        rocks = result.rocks
        self._rec.log(
            "world/aux/rocks",
            rock_boxes(
                [r.rock_id for r in rocks],
                [r.centre for r in rocks],
                [r.rotation for r in rocks],
                [r.half_extents for r in rocks],
                [f"rock {r.rock_id}: {r.volume_m3 * 1e3:.1f} L" for r in rocks],
            ),
        )

    def _log_points(self, frame_index: int, name: str, points_aux: np.ndarray) -> None:
        """(N, 3) points, decimated by a regular step to at most MAX_POINTS_PER_CAMERA, one colour per camera."""
        if points_aux.ndim != 2 or points_aux.shape[1] != 3:
            self._warn(f"frame {frame_index}: camera {name} points_aux has shape {points_aux.shape}, expected (N, 3)")
            return
        points = decimated(points_aux, MAX_POINTS_PER_CAMERA)
        colour = self._camera_colour.get(name, CAMERA_COLOURS[-1])
        self._rec.log(f"world/aux/points/{name}", rr.Points3D(points, colors=colour, radii=0.004))

    def log_params(self, params: PipelineParams) -> None:
        """The parameters in use, then each change made while running (the GUI's Tuning tab): the changed values,
        logged at the current time, so the recording shows from which frame on they apply."""
        if self._params is None:
            changed = [f"{path} = {value}" for path, value in _flatten(to_dict(params))]
        else:
            changed = [f"{path}: {old} -> {new}" for path, old, new in parameter_changes(self._params, params)]
        title = "parameters changed" if self._params is not None else "parameters in use"
        self._params = params
        message = f"{title}: " + (", ".join(changed) if changed else "none")
        self._rec.log("log", rr.TextLog(message, level=rr.TextLogLevel.INFO))

    def _warn(self, message: str) -> None:
        self._rec.log("log", rr.TextLog(message, level=rr.TextLogLevel.WARN))

    def _stop_web_viewer(self) -> None:
        if self._web is not None:
            self._web.stop()
            self._web = None

    def close(self) -> None:
        """Flush and disconnect, move the .rrd to its final name, then stop the web viewer: the recording is finished
        whatever stopping the viewer takes. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._finish_file()
        self._stop_web_viewer()
        atexit.unregister(self._stop_web_viewer)
