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
from collections.abc import Iterable, Sequence
from typing import Any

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


def padded(params: PipelineParams, padding_m: float) -> PipelineParams:
    """`params` with both the links' and the cylinders' padding set to `padding_m`."""
    self_filter = dataclasses.replace(params.self_filter, link_padding_m=padding_m, cylinder_padding_m=padding_m)
    return dataclasses.replace(params, self_filter=self_filter)


def mask_counts(frames: Iterable[Frame], pipeline: Pipeline, params: PipelineParams) -> dict[str, _Counts]:
    """Per camera, the depth self-filter's mask against the true robot mask over `frames` (one fresh pipeline)."""
    counts: dict[str, _Counts] = {}
    for frame in frames:
        result = pipeline.step(frame, params)
        for out, truth in zip(result.cameras, frame.truth.cameras, strict=True):
            counts.setdefault(out.name, _Counts()).add(out.robot_mask, truth.robot_mask[:: out.stride, :: out.stride])
    return counts


def sdf_sums(frames: Iterable[Frame], pipeline: Pipeline, params: PipelineParams) -> dict:
    """The 3D SDF self-filter's point counts over `frames` (overall and per camera), its times and the stage times
    of the pipeline at `params` (one fresh pipeline)."""
    sums = dict.fromkeys(("robot_total", "robot_left", "other_total", "other_removed"), 0)
    sums |= {"surface_total": 0, "surface_left": 0}
    per_camera: dict[str, list[int]] = {}
    sdf_ms, workspace_points, timings = [], [], []
    for frame in frames:
        result = pipeline.step(frame, params)
        timings.append(result.timings_s)
        cloud, is_robot, cam = _labelled_workspace_cloud(pipeline, frame, result, params)
        t0 = time.perf_counter()
        pins = pipeline.robot.cylinder_pins(frame.q, np.asarray(pipeline.calibration.joint_offsets))
        keep = pipeline.sdf_keep(cloud, result.T_base_links, pins, params)
        sdf_ms.append((time.perf_counter() - t0) * 1e3)
        workspace_points.append(len(cloud))
        for i, camera in enumerate(frame.cameras):
            c = cam == i
            stats = per_camera.setdefault(camera.name, [0, 0, 0, 0])
            stats[0] += int((is_robot & c).sum())
            stats[1] += int((is_robot & c & keep).sum())
            stats[2] += int((~is_robot & c).sum())
            stats[3] += int((~is_robot & c & ~keep).sum())
        sums["robot_total"] += int(is_robot.sum())
        sums["robot_left"] += int((is_robot & keep).sum())
        surface = _robot_surface_aux(frame, result.cameras[0].stride)
        if len(surface):
            d, _ = cKDTree(surface).query(cloud[is_robot], distance_upper_bound=SURFACE_BAND_M)
            on_surface = np.zeros(len(cloud), bool)
            on_surface[np.flatnonzero(is_robot)[np.isfinite(d)]] = True
            sums["surface_total"] += int(on_surface.sum())
            sums["surface_left"] += int((on_surface & keep).sum())
        sums["other_total"] += int((~is_robot).sum())
        sums["other_removed"] += int((~is_robot & ~keep).sum())
    return {
        **sums,
        "per_camera": per_camera,
        "sdf_ms": sdf_ms,
        "workspace_points": workspace_points,
        "timings": timings,
    }


def assemble(counts: dict[float, dict[str, _Counts]], sdf: dict) -> dict:
    """The suite's metrics from each padding's mask counts and the 3D filter's sums."""

    def pct(a: int, b: int) -> float | None:
        r = ratio(a, b)
        return None if r is None else 100.0 * r

    masks = {}
    for p, by_camera in counts.items():
        overall = _Counts(*(sum(getattr(c, f) for c in by_camera.values()) for f in ("tp", "fp", "fn")))
        masks[f"padding_{p:g}"] = {"overall": overall.metrics(), **{n: c.metrics() for n, c in by_camera.items()}}
    cloud_metrics = {
        "overall": {
            "cloud_robot_points_left_pct": pct(sdf["robot_left"], sdf["robot_total"]),
            "cloud_nonrobot_removed_pct": pct(sdf["other_removed"], sdf["other_total"]),
            "cloud_robot_surface_points_left_pct": pct(sdf["surface_left"], sdf["surface_total"]),
            "robot_points": sdf["robot_total"],
            "robot_surface_points": sdf["surface_total"],
            "nonrobot_points": sdf["other_total"],
        },
        **{
            name: {"cloud_robot_points_left_pct": pct(s[1], s[0]), "cloud_nonrobot_removed_pct": pct(s[3], s[2])}
            for name, s in sdf["per_camera"].items()
        },
    }
    sdf_times = np.asarray(sdf["sdf_ms"][2:] or sdf["sdf_ms"])
    return {
        "masks": masks,
        "sdf_3d": cloud_metrics,
        "times_ms": {
            **stage_times_ms(sdf["timings"]),
            "sdf_self_filter_workspace_cloud": {
                "median": float(np.median(sdf_times)),
                "p95": float(np.percentile(sdf_times, 95)),
                "workspace_cloud_points_median": int(np.median(sdf["workspace_points"])),
            },
        },
    }


def evaluate(frames: Sequence[Frame], make_pipeline, params: PipelineParams, paddings: Sequence[float]) -> dict:
    """Metrics per padding (masks) and at `params`' padding (3D filter), here in this process; `make_pipeline()`
    builds a fresh Pipeline for each."""
    params = make_pipeline().effective_params(params)
    counts = {p: mask_counts(frames, make_pipeline(), padded(params, p)) for p in paddings}
    return assemble(counts, sdf_sums(frames, make_pipeline(), params))


def self_filter_unit(source: Any, rig: Any, params: PipelineParams, padding_m: float | None) -> Any:
    """A unit of `eval self-filter`: the mask counts at `padding_m`, or (None) the 3D filter's sums, on the source's
    frames (opened once per process). `params` are effective (the site's filled in)."""
    from workbench.eval.commands import frames_with_truth, sim_pipeline
    from workbench.eval.distributed import per_process, rig_key

    frames = per_process(
        ("self-filter", source, rig_key(rig)), lambda: list(frames_with_truth(source, rig, "self-filter"))
    )
    if padding_m is None:
        return sdf_sums(frames, sim_pipeline(rig), params)
    return mask_counts(frames, sim_pipeline(rig), padded(params, padding_m))
