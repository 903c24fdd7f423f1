"""`workbench eval self-filter`: the depth self-filter's masks and the 3D SDF self-filter against the true robot.

Masks are compared with the simulator's robot mask on the cloud's pixel grid (robot_recall, robot_precision), for
several paddings. The 3D filter runs on a cloud made from the unfiltered depth, each point labelled robot or not by
its pixel's truth, restricted to the workspace: the share of robot points it leaves and of other points it removes.
A pixel of the robot whose stereo depth is a flying pixel (interpolated between the arm and what lies behind it)
yields a point in free space that no robot model can remove; `cloud_robot_surface_points_left_pct` counts only robot
points within SURFACE_BAND_M of the robot's true surface.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from pipeline.clouds import depth_points_aux, workspace_filter
from pipeline.config import PipelineParams
from pipeline.frames import Frame, Result
from pipeline.geometry import transform_points, unproject
from pipeline.runner import Pipeline
from workbench.eval.report import T_swing_aux, ratio, stage_times_ms

SURFACE_BAND_M = 0.10


def _robot_surface_aux(frame: Frame, stride: int) -> np.ndarray:
    """(M, 3) the robot's true surface points on the cloud's pixel grid, in the aux frame (true extrinsics)."""
    parts = []
    for cam, truth in zip(frame.cameras, frame.truth.cameras, strict=True):
        depth = np.where(truth.robot_mask, truth.depth_ideal_m, np.float32(np.nan))[::stride, ::stride]
        K = np.diag([1.0 / stride, 1.0 / stride, 1.0]) @ cam.K
        parts.append(depth_points_aux(depth, K, truth.T_aux_cam))
    return np.concatenate(parts)


@dataclasses.dataclass
class _Counts:
    tp: int = 0
    fp: int = 0
    fn: int = 0

    def add(self, mask: np.ndarray, truth: np.ndarray) -> None:
        self.tp += int((mask & truth).sum())
        self.fp += int((mask & ~truth).sum())
        self.fn += int((~mask & truth).sum())

    def metrics(self) -> dict[str, float | None]:
        return {"robot_recall": ratio(self.tp, self.tp + self.fn), "robot_precision": ratio(self.tp, self.tp + self.fp)}


def _labelled_workspace_cloud(pipeline: Pipeline, frame: Frame, result: Result, params: PipelineParams):
    """The bilateral-filtered (not self-filtered) depth of every camera as one aux-frame cloud in the workspace, with
    each point's true label (robot or not) and camera index."""
    T_swing = T_swing_aux(pipeline, frame)
    clouds, labels, cams = [], [], []
    for i, (cam, out, truth) in enumerate(zip(frame.cameras, result.cameras, frame.truth.cameras, strict=True)):
        points_cam, pixels = unproject(out.depth_m, out.K_grid)
        points_aux = transform_points(cam.T_aux_cam, points_cam).astype(np.float32)
        robot = truth.robot_mask[:: out.stride, :: out.stride][pixels[:, 0], pixels[:, 1]]
        inside = workspace_filter(points_aux, params.workspace, T_swing)
        clouds.append(points_aux[inside])
        labels.append(robot[inside])
        cams.append(np.full(inside.sum(), i))
    return np.concatenate(clouds), np.concatenate(labels), np.concatenate(cams)


def evaluate(
    frames: Sequence[Frame], make_pipeline, params: PipelineParams, paddings: Sequence[float]
) -> tuple[dict, list[Result]]:
    """Metrics per padding (masks) and at `params`' padding (3D filter); `make_pipeline()` builds a fresh Pipeline."""
    camera_names = [c.name for c in frames[0].cameras]
    pipelines = {p: make_pipeline() for p in paddings}
    default = make_pipeline()
    params = default.effective_params(params)
    padded = {
        p: dataclasses.replace(
            params, self_filter=dataclasses.replace(params.self_filter, link_padding_m=p, cylinder_padding_m=p)
        )
        for p in paddings
    }
    counts = {p: {name: _Counts() for name in camera_names} for p in paddings}
    default_results = []
    robot_total = robot_left = other_total = other_removed = surface_total = surface_left = 0
    per_camera_3d = {name: [0, 0, 0, 0] for name in camera_names}
    sdf_ms, workspace_points = [], []
    for frame in frames:
        for p in paddings:
            result = pipelines[p].step(frame, padded[p])
            for out, truth in zip(result.cameras, frame.truth.cameras, strict=True):
                counts[p][out.name].add(out.robot_mask, truth.robot_mask[:: out.stride, :: out.stride])
        result = default.step(frame, params)
        default_results.append(result)
        cloud, is_robot, cam = _labelled_workspace_cloud(default, frame, result, params)
        t0 = time.perf_counter()
        pins = default.robot.cylinder_pins(frame.q, np.asarray(default.calibration.joint_offsets))
        keep = default.sdf_keep(cloud, result.T_base_links, pins, params)
        sdf_ms.append((time.perf_counter() - t0) * 1e3)
        workspace_points.append(len(cloud))
        for i, name in enumerate(camera_names):
            c = cam == i
            stats = per_camera_3d[name]
            stats[0] += int((is_robot & c).sum())
            stats[1] += int((is_robot & c & keep).sum())
            stats[2] += int((~is_robot & c).sum())
            stats[3] += int((~is_robot & c & ~keep).sum())
        robot_total += int(is_robot.sum())
        robot_left += int((is_robot & keep).sum())
        surface = _robot_surface_aux(frame, result.cameras[0].stride)
        if len(surface):
            d, _ = cKDTree(surface).query(cloud[is_robot], distance_upper_bound=SURFACE_BAND_M)
            on_surface = np.zeros(len(cloud), bool)
            on_surface[np.flatnonzero(is_robot)[np.isfinite(d)]] = True
            surface_total += int(on_surface.sum())
            surface_left += int((on_surface & keep).sum())
        other_total += int((~is_robot).sum())
        other_removed += int((~is_robot & ~keep).sum())

    def pct(a: int, b: int) -> float | None:
        r = ratio(a, b)
        return None if r is None else 100.0 * r

    masks = {}
    for p in paddings:
        overall = _Counts(*(sum(getattr(c, f) for c in counts[p].values()) for f in ("tp", "fp", "fn")))
        masks[f"padding_{p:g}"] = {"overall": overall.metrics(), **{n: c.metrics() for n, c in counts[p].items()}}
    cloud_metrics = {
        "overall": {
            "cloud_robot_points_left_pct": pct(robot_left, robot_total),
            "cloud_nonrobot_removed_pct": pct(other_removed, other_total),
            "cloud_robot_surface_points_left_pct": pct(surface_left, surface_total),
            "robot_points": robot_total,
            "robot_surface_points": surface_total,
            "nonrobot_points": other_total,
        },
        **{
            name: {"cloud_robot_points_left_pct": pct(s[1], s[0]), "cloud_nonrobot_removed_pct": pct(s[3], s[2])}
            for name, s in per_camera_3d.items()
        },
    }
    sdf_times = np.asarray(sdf_ms[2:] or sdf_ms)
    metrics = {
        "masks": masks,
        "sdf_3d": cloud_metrics,
        "times_ms": {
            **stage_times_ms(r.timings_s for r in default_results),
            "sdf_self_filter_workspace_cloud": {
                "median": float(np.median(sdf_times)),
                "p95": float(np.percentile(sdf_times, 95)),
                "workspace_cloud_points_median": int(np.median(workspace_points)),
            },
        },
    }
    return metrics, default_results
