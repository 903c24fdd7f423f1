"""The Pipeline runner: one `step` per frame, stages in the paper's order, state held explicitly here."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np

from pipeline.background import BackgroundModel
from pipeline.baselines import centroid_poses
from pipeline.bilateral import bilateral_depth
from pipeline.breaking_poses import (
    BreakingPose,
    GeneratedPoses,
    RockCloud,
    SwingAxis,
    approach_obstructed,
    generate_poses,
)
from pipeline.clouds import depth_points_aux, flying_pixels, kept, workspace_filter
from pipeline.config import (
    PipelineParams,
    PlausibilityParams,
    PrioritisationParams,
    RobotCalibration,
    WorkspaceParams,
)
from pipeline.devices import use_jax_device
from pipeline.frames import CameraFrame, CameraResult, Frame, Result, RockSegmenter, SourceRocks
from pipeline.geometry import invert, transform_points
from pipeline.grizzly_model import GrizzlyDescription, GrizzlyFilter, GrizzlyModel, box_filter
from pipeline.guards import EmptyOutputWatch, site_warnings
from pipeline.kinematics import HammerIK
from pipeline.plausibility import (
    EntryGuard,
    Finding,
    ImplausibleFrame,
    RobotModelGuard,
    robot_model_misses,
    without_cameras,
)
from pipeline.prioritisation import PoseProcessor, ScoredPose, remove_redundant
from pipeline.reposition import NeedWatch, Push, push_reasons, suggest_pushes
from pipeline.robot import Robot, Role
from pipeline.robot_slices import RobotSlices, compute_slices
from pipeline.rock_segmentation import RockSegment, segment_rocks
from pipeline.sdf_filter import primitives_at, sdf_self_filter
from pipeline.self_filter import CameraView, DepthSelfFilter, apply_mask
from pipeline.shapes import Bool, Float, Float64, checked
from pipeline.site import SiteWatch
from pipeline.support import GrateTops, Support, pose_support


@contextmanager
def _timed(timings: dict[str, float], stage: str) -> Iterator[None]:
    """Adds the wall time of the block to `timings[stage]`."""
    t0 = time.perf_counter()
    yield
    timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0


@checked
def grid_intrinsics(K: Float[np.ndarray, "3 3"], stride: int) -> Float64[np.ndarray, "3 3"]:
    """K of the image made of every `stride`-th pixel: pixel (r, c) of the grid is (stride r, stride c) of the image."""
    return np.diag([1.0 / stride, 1.0 / stride, 1.0]) @ K


@dataclass(frozen=True, eq=False)
class RocksStep:
    """Stages 1 to 3 of one frame (`Pipeline.step_rocks`): what `Pipeline.step_poses` needs for stage 4."""

    result: Result  # every intermediate up to the sources' rocks; no poses yet
    q: np.ndarray  # (4,) the frame's joint readings
    started_s: float  # time.perf_counter() at the start of the frame's step
    sources: dict[str, SourceRocks] = field(default_factory=dict)  # each plug-in source's output this step


@checked
def rock_clouds_base(
    rocks: Sequence[RockSegment],
    points_aux: Float[np.ndarray, "N 3"],
    T_base_aux: Float[np.ndarray, "4 4"],
    source: str = "pcl",
) -> tuple[RockCloud, ...]:
    """The point-cloud branch's rocks (indices into the aux-frame rocks cloud) as base-frame rock clouds."""
    R = T_base_aux[:3, :3]
    return tuple(
        RockCloud(
            source=source,
            rock_id=r.rock_id,
            points_base=transform_points(T_base_aux, points_aux[r.point_indices]).astype(np.float64),
            volume_m3=r.volume_m3,
            centre_base=transform_points(T_base_aux, r.centre[None])[0],
            rotation_base=R @ r.rotation,
            half_extents=r.half_extents,
        )
        for r in rocks
    )


class Pipeline:
    """Runs the perception stages on each frame. Built once per machine; parameters may change every step.

    State across frames: one background model per camera (by name) and the self-filter built for the current slice
    count. `slices_for(n)` gives the robot's slices for n slices per link; the workbench passes a cached loader.
    `grizzly` (the grate's pose and box) and `grizzly_model` (its point model) enable the rocks filter stack.
    `segmenters` are segmentation sources besides the point-cloud branch; stage 4 takes the rocks of every source
    named in `params.pose_generation.sources`. The pose processor (tracks, last visited pose) lives across frames.
    `workspace` and `rois` are the site's (the rig's): what a step's parameters leave out (`effective_params`).
    """

    def __init__(
        self,
        robot: Robot,
        calibration: RobotCalibration,
        slices_for: Callable[[int], RobotSlices] | None = None,
        grizzly: GrizzlyDescription | None = None,
        grizzly_model: GrizzlyModel | None = None,
        segmenters: Sequence[RockSegmenter] = (),
        workspace: WorkspaceParams | None = None,
        rois: Sequence[tuple[str, int, int, int, int]] = (),
    ) -> None:
        self.robot = robot
        self.calibration = calibration
        # The grate (its box) and its model, in the aux frame of this calibration; without them no rocks stack.
        self.grizzly = grizzly
        self._T_aux_box = None if grizzly is None else invert(calibration.T_base_aux) @ grizzly.T_base_box
        # The bar tops hold the rocks: the support criterion's grate, on the model's voxels.
        self._grizzly_filter, self._grate_tops = None, None
        if grizzly is not None and grizzly_model is not None:
            T_aux_grizzly = invert(calibration.T_base_aux) @ grizzly.T_base_grizzly
            self._grizzly_filter = GrizzlyFilter(grizzly_model, T_aux_grizzly)
            points, cell = grizzly_model.points_grizzly, grizzly_model.voxel_m
            self._grate_tops = GrateTops.from_model(points, grizzly.T_base_grizzly, cell)
        self._dq = np.asarray(calibration.joint_offsets, dtype=np.float64)
        self._slices_for = slices_for or (lambda n: compute_slices(robot, n))
        self._self_filter: DepthSelfFilter | None = None
        self.backgrounds: dict[str, BackgroundModel] = {}
        self.segmenters = tuple(segmenters)
        self.workspace = workspace
        self.rois = tuple(rois)
        self.processor = PoseProcessor()
        self.site = SiteWatch()
        self.push_watch = NeedWatch()
        self._ik = HammerIK(robot, self._dq)
        self.swing_axis = self._swing_axis()
        self._empty_outputs = EmptyOutputWatch()
        self.entry_guard = EntryGuard(robot.joint_names, robot.joint_limits, robot.joint_speed_limits, self._dq)
        self.robot_model_guard = RobotModelGuard()
        self._site_checked: tuple | None = None  # what the site's warnings were last worked out from
        self._site_warnings: list[str] = []

    @checked
    def effective_params(self, params: PipelineParams) -> PipelineParams:
        """`params` with what they leave to the site filled in: the workspace (None there) and each camera's ROI (a
        camera the parameters give none gets the site's)."""
        workspace = params.workspace if params.workspace is not None else self.workspace
        if workspace is None:
            raise ValueError("no workspace: the parameters give none and the pipeline was built without a rig's")
        seg = params.image_segmentation
        named = {r[0] for r in seg.rois}
        rois = seg.rois + tuple(r for r in self.rois if r[0] not in named)
        if workspace is params.workspace and rois == seg.rois:
            return params
        return replace(params, workspace=workspace, image_segmentation=replace(seg, rois=rois))

    def pose_visited(self, position_base: Float[np.ndarray, " 3"]) -> None:
        """The controller reports the chisel reached a pose; the processor then favours poses away from it."""
        self.processor.visited(position_base)

    def generate_poses(self, source: str, rocks: Sequence[RockCloud], params: PipelineParams) -> GeneratedPoses:
        """Stage 4's generator on `source`'s rocks: the paper's surface poses, or the Centroid baseline's strikes
        along the grate's normal. Safe to call from any thread (a scheduler may run it beside the pipeline)."""
        pg = params.pose_generation
        if pg.generator == "centroid":
            up = self.grizzly.T_base_grizzly[:3, 2] if self.grizzly is not None else np.array([0.0, 0.0, 1.0])
            return centroid_poses(rocks, source, self.swing_axis, up, pg)
        return generate_poses(rocks, source, self.swing_axis, pg)

    def _swing_axis(self) -> SwingAxis:
        """The swing joint's axis in the base frame, pointing up. The swing joint turns the whole arm about this
        axis, so the axis does not move with the joints' readings."""
        link = int(np.flatnonzero(self.robot.q_index == Role.SWING)[0])
        T_base_joint = self.robot.joint_frame(Role.SWING, np.zeros(len(self.robot.joint_names)), self._dq)
        direction = T_base_joint[:3, :3] @ self.robot.axis[link]
        return SwingAxis(T_base_joint[:3, 3].copy(), direction if direction[2] >= 0 else -direction)

    def _depth_self_filter(self, n_slices: int) -> DepthSelfFilter:
        if self._self_filter is None or self._self_filter.n_slices != n_slices:
            self._self_filter = DepthSelfFilter(self.robot, self._slices_for(n_slices))
        return self._self_filter

    def _view(self, camera: CameraFrame, stride: int) -> CameraView:
        h, w = camera.depth_m[::stride, ::stride].shape
        T_cam_base = invert(self.calibration.T_base_aux @ camera.T_aux_cam)
        return CameraView(grid_intrinsics(camera.K, stride), T_cam_base, h, w)

    def step(self, frame: Frame, params: PipelineParams) -> Result:
        """Stages 1 to 4 of one frame."""
        return self.step_poses(self.step_rocks(frame, params), params)

    def step_rocks(self, frame: Frame, params: PipelineParams) -> RocksStep:
        """Stages 1 to 3 of one frame: the robot-free cloud and every source's rocks, no poses yet. With
        `step_poses` it splits `step` in two, so that stage 4 can run more than once on the same rocks (e.g. for
        several pose sources, each with its own `PoseProcessor`)."""
        timings: dict[str, float] = {}
        latency: dict[str, float] = {}
        t_start = time.perf_counter()
        timed = partial(_timed, timings)
        params = self.effective_params(params)
        use_jax_device(params.compute.device)
        # Before any state: a frame the guards refuse raises here; a camera they leave out is not in `frame` below.
        frame, left_out = self.entry_guard.check(frame, params.acquisition, params.plausibility, self._last_depth)

        stride = params.acquisition.stride
        # Stage 1: the machine posed at the corrected configuration q + dq.
        with timed("forward_kinematics"):
            if frame.q.shape != (4,):
                raise ValueError(f"Frame[{frame.index}].q: expected 4 joint angles, got shape {frame.q.shape}")
            T_base_links = self.robot.link_poses(frame.q, self._dq)
            cylinder_pins = self.robot.cylinder_pins(frame.q, self._dq)

        # Stage 2a: spurious depth removed (range check, bilateral filter, flying pixels), on the cloud's pixel grid.
        # A flying pixel's neighbours differ from it by far more than the range sigma, so it barely enters their
        # bilateral average and can be dropped from the filtered grid afterwards.
        with timed("bilateral"):
            valid_range = (params.acquisition.min_depth_m, params.acquisition.max_depth_m)
            depths = [bilateral_depth(c.depth_m, params.bilateral, stride, valid_range) for c in frame.cameras]
        with timed("flying_pixels"):
            threshold = params.acquisition.flying_pixel_threshold_m
            for camera, depth_m in zip(frame.cameras, depths, strict=True):
                depth_m[flying_pixels(camera.depth_m, threshold, stride)] = np.nan

        # Stage 2b: the robot's projected slices and cylinders masked out of each depth map.
        with timed("depth_self_filter"):
            views = [self._view(c, stride) for c in frame.cameras]
            if params.self_filter.mode == "3d":
                masks = [np.zeros((v.height, v.width), bool) for v in views]
            else:
                masks = self._depth_self_filter(params.self_filter.n_slices).masks(
                    T_base_links, cylinder_pins, params.self_filter, views
                )
            filtered = [apply_mask(d, m) for d, m in zip(depths, masks, strict=True)]

        # The robot model against what each camera sees, before any state takes the frame in.
        if params.plausibility.enabled and params.plausibility.robot_model_miss_share < 1:
            with timed("robot_model_check"):
                findings = self._robot_model_findings(frame, views, depths, masks, T_base_links, params.plausibility)
            if len(findings) == len(frame.cameras):
                raise ImplausibleFrame(frame.index, findings)
            if findings:
                names = {f.camera for f in findings}
                keep = [i for i, c in enumerate(frame.cameras) if c.name not in names]
                views, depths, masks, filtered = ([x[i] for i in keep] for x in (views, depths, masks, filtered))
                frame = without_cameras(frame, names)
                left_out = left_out + findings

        # Stage 2c: what the arm hides filled from each camera's background model.
        states = []
        with timed("background"):
            for camera, depth_m, mask in zip(frame.cameras, filtered, masks, strict=True):
                model = self.backgrounds.setdefault(camera.name, BackgroundModel(params.background))
                states.append(model.update(depth_m, mask, params.background))

        # The filled depth of each camera as a cloud in the aux frame.
        cameras = []
        with timed("unproject"):
            for camera, view, depth_m, mask, masked, state in zip(
                frame.cameras, views, depths, masks, filtered, states, strict=True
            ):
                cameras.append(
                    CameraResult(
                        name=camera.name,
                        stride=stride,
                        K_grid=view.K,
                        depth_m=depth_m,
                        robot_mask=mask,
                        depth_self_filtered_m=masked,
                        background_m=state.background_m,
                        dynamic=state.dynamic,
                        changed_fraction=state.changed_fraction,
                        filled_m=state.filled_m,
                        points_aux=depth_points_aux(state.filled_m, view.K, camera.T_aux_cam),
                    )
                )
        # The cameras' clouds fused in the aux frame, keeping which camera each point came from.
        cloud_aux = np.concatenate([c.points_aux for c in cameras]).reshape(-1, 3)
        cloud_camera = np.repeat(np.arange(len(cameras), dtype=np.int16), [len(c.points_aux) for c in cameras])

        # Stage 3, point-cloud branch: the paper's two filter stacks over the fused cloud.
        self_filter_3d = params.self_filter.mode in ("3d", "both")
        with timed("workspace_filter"):
            T_swing_aux = invert(self.robot.joint_frame(Role.SWING, frame.q, self._dq)) @ self.calibration.T_base_aux
            cloud_w = kept(cloud_aux, workspace_filter(cloud_aux, params.workspace, T_swing_aux))
        cloud_scene = cloud_w
        if self_filter_3d:
            with timed("sdf_self_filter_scene"):
                cloud_scene = kept(cloud_w, self.sdf_keep(cloud_w, T_base_links, cylinder_pins, params))
        latency["cloud"] = time.perf_counter() - t_start
        cloud_b = cloud_bs = cloud_rocks = np.zeros((0, 3), np.float32)
        if self.grizzly is not None:
            with timed("box_filter"):
                cloud_b = kept(cloud_aux, box_filter(cloud_aux, self._T_aux_box, self.grizzly.box_half_extents))
            cloud_bs = cloud_b
            if self_filter_3d:
                with timed("sdf_self_filter_rocks"):
                    cloud_bs = kept(cloud_b, self.sdf_keep(cloud_b, T_base_links, cylinder_pins, params))
            cloud_rocks = cloud_bs
            if self._grizzly_filter is not None:
                with timed("grizzly_filter"):
                    cloud_rocks = kept(cloud_bs, self._grizzly_filter.keep(cloud_bs, params.grizzly))
        with timed("rock_segmentation"):
            rocks, rock_labels = segment_rocks(cloud_rocks, params.rock_segmentation)
        keep_rock_points = partial(self.grate_keep, params=params)
        rock_clouds = {"pcl": rock_clouds_base(rocks, cloud_rocks, self.calibration.T_base_aux)}
        sources: dict[str, SourceRocks] = {}
        for segmenter in self.segmenters:
            with timed(f"{segmenter.name}_segmentation"):
                sources[segmenter.name] = segmenter.segment(
                    frame, tuple(cameras), self.calibration.T_base_aux, params, keep_rock_points
                )
            rock_clouds[segmenter.name] = sources[segmenter.name].rocks
        sizes = {"robot-free cloud": len(cloud_scene)} | ({"rocks cloud": len(cloud_rocks)} if self.grizzly else {})
        warnings = self._check_site(frame, params, T_swing_aux) + self._empty_outputs.update(frame.index, sizes)
        warnings = [f.left_out() for f in left_out] + warnings + [w for s in sources.values() for w in s.warnings]
        self.entry_guard.accept(frame)
        result = Result(
            frame_index=frame.index,
            stamp=frame.stamp,
            cameras=tuple(cameras),
            T_base_links=T_base_links,
            T_base_aux=self.calibration.T_base_aux,
            cloud_aux=cloud_aux,
            cloud_camera=cloud_camera,
            cloud_workspace_aux=cloud_w,
            cloud_scene_aux=cloud_scene,
            cloud_box_aux=cloud_b,
            cloud_box_robot_free_aux=cloud_bs,
            cloud_rocks_aux=cloud_rocks,
            rocks=tuple(rocks),
            rock_labels=rock_labels,
            rock_clouds=rock_clouds,
            segmentation_details={name: s.details for name, s in sources.items()},
            timings_s=timings,
            output_latency_s=latency,
            warnings=tuple(warnings),
            guards=tuple(left_out),
        )
        return RocksStep(result, frame.q.copy(), t_start, sources)

    def step_poses(
        self, rocks_step: RocksStep, params: PipelineParams, processor: PoseProcessor | None = None
    ) -> Result:
        """Stage 4 of a frame whose stages 1 to 3 `step_rocks` ran: poses from each source's rocks, merged, checked
        reachable, tracked and ranked by `processor` (default: the pipeline's own, whose tracks and last visited pose
        carry across frames). Poses a source handed over with its rocks (`SourceRocks.poses`) are used where they were
        made under this step's pose-generation parameters. The poses' latency counts from the start of `step_rocks`."""
        rocks_result, q = rocks_step.result, rocks_step.q
        processor = self.processor if processor is None else processor
        timings = dict(rocks_result.timings_s)
        timed = partial(_timed, timings)
        rock_clouds = rocks_result.rock_clouds
        pg, pr = params.pose_generation, params.prioritisation
        with timed("pose_generation"):
            generated: dict[str, GeneratedPoses] = {}
            for source in pg.sources:
                if source not in rock_clouds:
                    continue
                ready = rocks_step.sources.get(source)
                if ready is not None and ready.poses is not None and ready.poses_params == pg:
                    generated[source] = ready.poses
                else:
                    generated[source] = self.generate_poses(source, rock_clouds[source], params)
        with timed("pose_processing"):
            merged = [p for g in generated.values() for p in g.poses]
            unique = remove_redundant(merged, pr.redundancy_distance_m)
            rc = params.reachability
            # In the aux frame, the rocks cloud's: turning the few poses is cheaper than turning its points.
            T_aux_base = invert(rocks_result.T_base_aux)
            obstructed = approach_obstructed(
                transform_points(T_aux_base, np.array([p.position_base for p in unique]).reshape(-1, 3)),
                np.array([p.strike_axis_base for p in unique]).reshape(-1, 3) @ T_aux_base[:3, :3].T,
                rocks_result.cloud_rocks_aux,
                rc.approach_length_m,
                rc.approach_radius_m,
                rc.approach_contact_m,
                rc.approach_min_points,
            )
            clear = [p for p, blocked in zip(unique, obstructed, strict=True) if not blocked]
            ik = self._ik.solve(
                np.array([p.position_base for p in clear]).reshape(-1, 3),
                np.array([p.strike_axis_base for p in clear]).reshape(-1, 3),
                q,
                rc,
            )
            reachable = [p for p, ok in zip(clear, ik.reachable, strict=True) if ok]
            eef_base = rocks_result.T_base_links[self.robot.link_names[self.robot.tip_index]][:3, 3]
            support = self.support(reachable, rock_clouds, pr)
            poses = processor.process(reachable, ik.q[ik.reachable], eef_base, pr, support)
        with timed("reposition"):
            needing = self.needing_push(rocks_result, generated, poses, params)
            pushes = self.pushes(rocks_result, needing, q, params)
        latency = {**rocks_result.output_latency_s, "poses": time.perf_counter() - rocks_step.started_s}
        site = self.site.update(
            rocks_result.stamp, rock_clouds.get("pcl", ()), len(poses), processor.visits, self.grizzly
        )
        pose_counts = {
            "proto": sum(len(g.protos) for g in generated.values()),
            "soft_rejected": sum(g.soft_rejected for g in generated.values()),
            "hard_rejected": sum(g.hard_rejected for g in generated.values()),
            "redundant": len(merged) - len(unique),
            "obstructed": len(unique) - len(clear),
            "unreachable": len(clear) - len(reachable),
            "output": len(poses),
            "pushes": len(pushes),
        }
        return replace(
            rocks_result,
            generated_poses=generated,
            poses=poses,
            last_visited_base=None if processor.last_visited_base is None else processor.last_visited_base.copy(),
            pose_counts=pose_counts,
            timings_s=timings,
            output_latency_s=latency,
            site=site,
            needing_push=needing,
            pushes=pushes,
        )

    def support(
        self, poses: Sequence[BreakingPose], rock_clouds: dict[str, Sequence[RockCloud]], params: PrioritisationParams
    ) -> Support | None:
        """The support of each pose on its rock among the rocks of its own source (another source's rocks are the
        same rocks, not neighbours); None without a grate model, or where it weighs nothing (lambda_5 0): it costs
        5-7 ms a frame per source on one core."""
        if self._grate_tops is None or params.lambda_support <= 0:
            return None
        n = len(poses)
        margin, ends_on, ground = np.zeros(n), np.zeros(n, np.int8), np.zeros((n, 2))
        for source in {p.proto.source for p in poses}:
            rocks = rock_clouds.get(source, ())
            index = {r.rock_id: k for k, r in enumerate(rocks)}
            mine = [i for i, p in enumerate(poses) if p.proto.source == source]
            found = pose_support(
                np.array([poses[i].position_base for i in mine]),
                np.array([poses[i].strike_axis_base for i in mine]),
                np.array([index[poses[i].proto.rock_id] for i in mine]),
                [r.points_base for r in rocks],
                self._grate_tops,
                params,
            )
            margin[mine], ends_on[mine], ground[mine] = found.margin_m, found.ends_on, found.ground_grate
        return Support(margin, ends_on, ground)

    def needing_push(
        self,
        rocks_result: Result,
        generated: dict[str, GeneratedPoses],
        poses: Sequence[ScoredPose],
        params: PipelineParams,
    ) -> tuple[tuple[str, int, str], ...]:
        """(source, rock id, reason) of the rocks that have needed a push (`reposition.push_reasons`) for
        `persist_frames` frames, of one source: "pcl" where it ran, else the first that did. Updates the pipeline's
        `push_watch`; none without a grate description or with the suggestions off."""
        source = next((s for s in ("pcl", *params.pose_generation.sources) if rocks_result.rock_clouds.get(s)), None)
        if not params.reposition.enabled or self.grizzly is None or source is None:
            self.push_watch.update(np.zeros((0, 3)), [], params.reposition, 0.0)
            return ()
        rocks = rocks_result.rock_clouds[source]
        candidates = np.array([p.position_base for g in generated.values() for p in g.poses]).reshape(-1, 3)
        reasons = push_reasons(rocks, candidates, poses)
        centres = np.array([r.centre_base for r in rocks]).reshape(-1, 3)
        match_m = params.prioritisation.track_distance_m
        held = self.push_watch.update(centres, [r is not None for r in reasons], params.reposition, match_m)
        return tuple((source, r.rock_id, why) for r, why, h in zip(rocks, reasons, held, strict=True) if h)

    def pushes(
        self, rocks_result: Result, needing: Sequence[tuple[str, int, str]], q: np.ndarray, params: PipelineParams
    ) -> tuple[Push, ...]:
        """The suggested pushes (pipeline/reposition.py) of the rocks `needing` one ((source, rock id, reason)), at
        joint readings q; none without a grate description."""
        if not needing or self.grizzly is None:
            return ()
        rc = params.reachability
        why = {(source, rock_id): reason for source, rock_id, reason in needing}
        rocks = [r for s in {s for s, _, _ in needing} for r in rocks_result.rock_clouds.get(s, ())]
        reasons = [why.get((r.source, r.rock_id)) for r in rocks]
        T_aux_base = invert(rocks_result.T_base_aux)
        points_aux = rocks_result.cloud_rocks_aux

        def reaches(points_base: np.ndarray, axes_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            ik = self._ik.solve(points_base, axes_base, q, rc)
            return ik.reachable, ik.q

        def obstructed(points_base: np.ndarray, axes_base: np.ndarray) -> np.ndarray:
            points = transform_points(T_aux_base, points_base)
            axes = axes_base @ T_aux_base[:3, :3].T
            length = max(rc.approach_length_m, params.reposition.standoff_m)
            return approach_obstructed(
                points, axes, points_aux, length, rc.approach_radius_m, 0.0, rc.approach_min_points
            )

        return suggest_pushes(rocks, reasons, self.grizzly.T_base_grizzly, reaches, obstructed, params.reposition)

    def _robot_model_findings(
        self,
        frame: Frame,
        views: Sequence[CameraView],
        depths: Sequence[np.ndarray],
        masks: Sequence[np.ndarray],
        T_base_links: dict[str, np.ndarray],
        params: PlausibilityParams,
    ) -> list[Finding]:
        """The robot model's check (`plausibility.RobotModelGuard`) of each camera: its depth against the model's
        meshes, inside its robot mask."""
        scene = self.robot.raycasting_scene(T_base_links)
        findings = []
        for camera, view, depth_m, mask in zip(frame.cameras, views, depths, masks, strict=True):
            misses = robot_model_misses(scene, view.K, view.T_cam_base, depth_m, mask, params)
            finding = self.robot_model_guard.judge(camera.name, misses, params)
            findings += [finding] if finding else []
        return findings

    def _last_depth(self, camera: str) -> np.ndarray | None:
        model = self.backgrounds.get(camera)
        return None if model is None else model.last_depth_m

    def _check_site(self, frame: Frame, params: PipelineParams, T_swing_aux: np.ndarray) -> list[str]:
        """The site's warnings (`guards.site_warnings`) where they differ from those last said: at the first step,
        and after a change of the workspace or of a camera's intrinsics, extrinsics or image size."""
        if self.grizzly is None:
            return []
        cameras = tuple((c.name, c.shape, c.K.tobytes(), c.T_aux_cam.tobytes()) for c in frame.cameras)
        key = (params.workspace, params.reachability, cameras)
        if key == self._site_checked:
            return []
        self._site_checked = key
        down_base = -self.grizzly.T_base_grizzly[:3, 2]

        def reaches(points_base: np.ndarray) -> np.ndarray:
            axes = np.broadcast_to(down_base, points_base.shape)
            return self._ik.solve(points_base, axes, frame.q, params.reachability).reachable

        found = site_warnings(
            self.grizzly, params.workspace, self.calibration.T_base_aux, T_swing_aux, frame.cameras, reaches
        )
        said, self._site_warnings = self._site_warnings, found
        if found == said:
            return []
        return found if found else ["the site's checks pass again: the workspace, the cameras and the reach"]

    @checked
    def grate_keep(self, points_aux: Float[np.ndarray, "N 3"], params: PipelineParams) -> Bool[np.ndarray, " N"]:
        """Aux-frame points -> keep of the rocks stack's box and grizzly filters: inside the grate's box and off the
        grate (all kept without a grate, inside the box without its model)."""
        if self.grizzly is None or not len(points_aux):
            return np.ones(len(points_aux), bool)
        keep = np.array(box_filter(points_aux, self._T_aux_box, self.grizzly.box_half_extents), bool)
        if self._grizzly_filter is not None and keep.any():
            keep[keep] = self._grizzly_filter.keep(points_aux[keep], params.grizzly)
        return keep

    @checked
    def sdf_keep(
        self,
        points_aux: Float[np.ndarray, "N 3"],
        T_base_links: dict[str, Float[np.ndarray, "4 4"]],
        cylinder_pins: Float[np.ndarray, "C 2 3"],
        params: PipelineParams,
    ) -> Bool[np.ndarray, " N"]:
        """Aux-frame points -> keep of the 3D SDF self-filter with the current slices."""
        sf = params.self_filter
        slices = self._depth_self_filter(sf.n_slices).slices
        if sf.primitive == "boxes":
            boxes = {n: (s.box_centre, s.box_rotation, s.box_half_extents) for n, s in slices.links.items()}
            spheres = None
        else:
            boxes, spheres = {}, {n: (s.sphere_centre, s.sphere_radius) for n, s in slices.links.items()}
        radii = np.array([c.barrel_radius for c in self.robot.cylinders])
        primitives = primitives_at(
            T_base_links, boxes, cylinder_pins, radii, sf.link_padding_m, sf.cylinder_padding_m, spheres
        )
        points_base = transform_points(self.calibration.T_base_aux, points_aux).astype(np.float32)
        return sdf_self_filter(points_base, primitives, sf.sdf_threshold_m)
