"""`workbench eval poses`: the rock-breaking poses per rock count (paper, table "Performance metrics ...", the
"Rock-breaking pose generation" columns), and an independent check that every output pose is feasible.

Protocol: as `eval segmentation` (for each rock count N, `configs` scenes "rocks-N" with seeds seed_base + c, each
`frames` steps of one fresh Pipeline), per segmentation source (pcl, img and pcl+img; the image branch runs
synchronously, each frame on its own images, and only where a source needs it):
- avg_count (and std): output poses per frame; per_rock: avg_count / N;
- avg_abs_pitch_deg (and std): over all output poses, the strike's deviation from the base z axis, the paper's
  |theta_pitch| w.r.t. z (0 for a vertical strike);
- feasible_pct: % of output poses that, checked here from the pose and its joint solution alone, satisfy the soft
  constraint (mean normal within theta_soft of z), the hard one (projected normal within theta_hard) and are
  reachable (FK at q + dq puts the chisel tip within the position tolerance of the pose and the chisel axis within
  the axis tolerance of its strike axis, with q + dq inside the joint limits);
- the stage's pipeline counts per frame: proto poses, soft and hard rejections, redundant and unreachable poses;
- upward_area_within_soft_pct / _hard_pct: of the true rocks' surface that faces up (its normal has a positive
  component along the base z axis), the share of the area whose normal lies within theta_soft / theta_hard of that
  axis, which the angle filters measure against. Poses come only from such faces, so this ties the pose counts to
  the rocks' shapes: a scene of rounded or steep-faced rocks gives fewer poses whatever the pipeline does. For
  reference, a sphere gives 1 - cos(theta): 15.4 % within theta_soft and 6.5 % within theta_hard; a block lying on
  a face 100 %.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path

import numpy as np

from pipeline.config import PipelineParams
from pipeline.frames import Result, RockTruth
from pipeline.geometry import transform_points
from pipeline.prioritisation import PoseProcessor
from pipeline.rig import Rig
from pipeline.runner import Pipeline
from workbench.eval.distributed import Failure, config_units, run_units
from workbench.eval.report import fmt

SOURCES = {"pcl": ("pcl",), "img": ("img",), "pcl+img": ("pcl", "img")}  # label -> the sources whose poses merge

# The paper's table, "Rock-breaking pose generation" columns: source -> N -> (avg pose count, avg |pitch| deg).
PAPER = {
    "pcl": {1: (1.70, 9.01), 2: (2.44, 8.44), 3: (4.04, 9.64), 5: (6.74, 9.09), 7: (9.34, 9.24)},
    "img": {1: (2.62, 9.67), 2: (3.55, 9.65), 3: (5.68, 9.86), 5: (9.40, 9.38), 7: (12.39, 9.65)},
    "pcl+img": {1: (3.16, 9.56), 2: (4.96, 9.22), 3: (8.52, 9.77), 5: (14.30, 9.58), 7: (18.20, 9.98)},
}
COUNTS = ("proto", "soft_rejected", "hard_rejected", "redundant", "obstructed", "unreachable", "output")


def feasible(result: Result, pipeline: Pipeline, params: PipelineParams) -> np.ndarray:
    """(P,) bool per output pose: both angle constraints hold and FK at its joint solution reaches it."""
    pg, reach = params.pose_generation, params.reachability
    robot, dq = pipeline.robot, np.asarray(pipeline.calibration.joint_offsets, np.float64)
    ok = np.zeros(len(result.poses), bool)
    hammer_link = robot.link_names[robot.chisel_index]
    for i, scored in enumerate(result.poses):
        pose = scored.pose
        soft = np.arccos(np.clip(pose.proto.normal_base[2], -1, 1)) <= pg.theta_soft_rad + 1e-9
        hard = np.arccos(np.clip(pose.normal_projected_base[2], -1, 1)) <= pg.theta_hard_rad + 1e-9
        joints = scored.q + dq
        in_limits = np.all(joints >= robot.joint_limits[:, 0] - 1e-9) and np.all(
            joints <= robot.joint_limits[:, 1] + 1e-9
        )
        T = robot.link_poses(scored.q, dq)
        tip = T[robot.link_names[robot.tip_index]][:3, 3]
        chisel = tip - T[hammer_link][:3, 3]
        chisel /= np.linalg.norm(chisel)
        reached = np.linalg.norm(tip - pose.position_base) <= reach.position_tolerance_m
        aligned = np.arccos(np.clip(chisel @ pose.strike_axis_base, -1, 1)) <= reach.axis_tolerance_rad
        ok[i] = soft and hard and in_limits and reached and aligned
    return ok


def upward_area_within(rocks: Sequence[RockTruth], up: np.ndarray, angles_rad: Sequence[float]) -> np.ndarray:
    """The true rocks' upward-facing surface (triangles whose normal n has n . up > 0, all rocks together) ->
    (len(angles_rad),) the share [%] of its area with n within each angle of `up` (NaN without such a surface)."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    areas, cosines = [], []
    for rock in rocks:
        vertices = transform_points(rock.T_base_rock, rock.vertices_rock)
        a, b, c = (vertices[rock.triangles[:, k]] for k in range(3))
        cross = np.cross(b - a, c - a)  # outward for the simulator's outward-oriented meshes
        double_area = np.linalg.norm(cross, axis=1)
        facing = double_area > 0
        areas.append(double_area[facing] / 2)
        cosines.append(cross[facing] @ up / double_area[facing])
    area, cosine = (np.concatenate(x) if x else np.zeros(0) for x in (areas, cosines))
    upward = cosine > 0
    total = area[upward].sum()
    if total <= 0:
        return np.full(len(angles_rad), np.nan)
    return np.array([100.0 * area[upward & (cosine >= np.cos(angle))].sum() / total for angle in angles_rad])


@dataclasses.dataclass(frozen=True, eq=False)
class FramePoses:
    """One frame's output poses: their count, tilts, feasibility and the stage's counts, and the scene's upward
    rock area within theta_soft and theta_hard of the base z axis [%] (`upward_area_within`)."""

    n_poses: int
    abs_pitch_deg: np.ndarray  # (P,)
    feasible: np.ndarray  # (P,) bool
    counts: dict[str, int]
    upward_area_within_pct: tuple[float, float] = (float("nan"), float("nan"))


def evaluate_config(
    n_rocks: int,
    seed: int,
    frames: int,
    pipeline: Pipeline,
    params: dict[str, PipelineParams],
    rig: Rig | None = None,
    rock_family: str = "rounded",
    rock_meshes: Path | None = None,
) -> dict[str, list[FramePoses]]:
    """One config: scene "rocks-N" of `seed` (its rocks of `rock_family`, or from the files of `rock_meshes`),
    `frames` frames, per label its `params[label]` (they differ in the pose sources only). Stages 1 to 3 run once a
    frame, under the first label's parameters; stage 4 runs once per label, each with its own PoseProcessor (its
    tracks), as if each label had its own pipeline."""
    from workbench.sim.source import SimSource

    source = SimSource(f"rocks-{n_rocks}", frames, seed, rig, rock_family, rock_meshes)
    processors = {label: PoseProcessor() for label in params}
    out: dict[str, list[FramePoses]] = {label: [] for label in params}
    first = next(iter(params.values()))
    angles = (first.pose_generation.theta_soft_rad, first.pose_generation.theta_hard_rad)
    for index in range(frames):
        frame = source.frame(index)
        rocks = pipeline.step_rocks(frame, first)
        within = tuple(float(v) for v in upward_area_within(frame.truth.rocks, np.array([0.0, 0.0, 1.0]), angles))
        for label, label_params in params.items():
            result = pipeline.step_poses(rocks, label_params, processors[label])
            tilts = np.array([np.rad2deg(p.pose.tilt_rad) for p in result.poses])
            ok = feasible(result, pipeline, label_params)
            out[label].append(FramePoses(len(result.poses), tilts, ok, dict(result.pose_counts), within))
    return out


def _mean_or_none(values: Sequence[float]) -> float | None:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def summarise(n_rocks: int, frames: Sequence[FramePoses]) -> dict:
    counts = np.array([f.n_poses for f in frames], np.float64)
    pitch = np.concatenate([f.abs_pitch_deg for f in frames]) if frames else np.zeros(0)
    ok = np.concatenate([f.feasible for f in frames]) if frames else np.zeros(0, bool)
    return {
        "avg_count": float(counts.mean()),
        "avg_count_std": float(counts.std()),
        "per_rock": float(counts.mean() / n_rocks),
        "avg_abs_pitch_deg": float(pitch.mean()) if len(pitch) else None,
        "avg_abs_pitch_deg_std": float(pitch.std()) if len(pitch) else None,
        "feasible_pct": float(100.0 * ok.mean()) if len(ok) else None,
        "poses": len(ok),
        "stage_counts_per_frame": {k: float(np.mean([f.counts.get(k, 0) for f in frames])) for k in COUNTS},
        **{
            f"upward_area_within_{name}_pct": _mean_or_none([f.upward_area_within_pct[k] for f in frames])
            for k, name in enumerate(("soft", "hard"))
        },
        "frames": len(frames),
    }


def uses_image_branch(labels: Sequence[str]) -> bool:
    """Whether a source label of `labels` takes the image branch's poses."""
    return any("img" in SOURCES[label] for label in labels)


def evaluate(
    rock_counts: Sequence[int],
    configs: int,
    frames: int,
    seed_base: int,
    make_pipeline: Callable[[bool], Pipeline],
    params: PipelineParams,
    labels: Sequence[str] = tuple(SOURCES),
    rig: Rig | None = None,
    rock_family: str = "rounded",
    rock_meshes: Path | None = None,
    ray: str | None = None,
    progress: bool = True,
) -> tuple[dict, list[Failure]]:
    """(metrics[source]["rocks_<N>"] for each source label and rock count, the units that failed);
    make_pipeline(image_branch), with the image branch only where a label's sources need it. The labels share each
    frame's render and stages 1 to 3. The scenes' rocks are of `rock_family`, or from the
    files of `rock_meshes`. Each rock count x config is a unit, in-process or on the Ray cluster at `ray`
    (`workbench.eval.distributed`)."""
    label_params = {
        label: dataclasses.replace(
            params, pose_generation=dataclasses.replace(params.pose_generation, sources=SOURCES[label])
        )
        for label in labels
    }
    make = partial(make_pipeline, uses_image_branch(labels))
    units = config_units(
        evaluate_config, rock_counts, configs, seed_base, frames, make, label_params, rig, rock_family, rock_meshes
    )
    results, failures = run_units(units, ray, "poses", progress)
    out: dict[str, dict] = {label: {} for label in labels}
    for n in rock_counts:
        for label in labels:
            frames_of = [f for c in range(configs) for f in results.get((n, c), {}).get(label, [])]
            if frames_of:  # a count whose units all failed has no row
                out[label][f"rocks_{n}"] = summarise(n, frames_of)
    return out, failures


def print_table(metrics: dict, generator: str) -> None:
    """Per source and rock count: ours beside the paper's (avg pose count, avg |pitch|), then feasibility."""
    header = (
        f"{'source':>8s}{'# rocks':>8s}{'avg poses':>17s}{'paper':>7s}{'/rock':>7s}{'avg |pitch| deg':>19s}"
        f"{'paper':>7s}{'feasible %':>11s}{'proto':>7s}{'soft x':>7s}{'hard x':>7s}{'redund.':>8s}{'unreach.':>9s}"
        f"{'up<=soft %':>11s}{'up<=hard %':>11s}"
    )
    print(f"generator: {generator}")
    print(header)
    print("-" * len(header))
    for label, rows in metrics.items():
        for key, m in rows.items():
            n = int(key.split("_")[1])
            paper = PAPER.get(label, {}).get(n, (None, None)) if generator == "surface" else (None, None)
            c = m["stage_counts_per_frame"]
            pitch = "      --" if m["avg_abs_pitch_deg"] is None else (
                f"{m['avg_abs_pitch_deg']:7.2f} ± {m['avg_abs_pitch_deg_std']:5.2f}")  # fmt: skip
            print(
                f"{label:>8s}{n:8d}{m['avg_count']:8.2f} ± {m['avg_count_std']:5.2f}{fmt(paper[0])}"
                f"{m['per_rock']:7.2f}{pitch:>19s}{fmt(paper[1])}{fmt(m['feasible_pct'], 11)}"
                f"{c['proto']:7.2f}{c['soft_rejected']:7.2f}{c['hard_rejected']:7.2f}{c['redundant']:8.2f}"
                f"{c['unreachable']:9.2f}{fmt(m['upward_area_within_soft_pct'], 11)}"
                f"{fmt(m['upward_area_within_hard_pct'], 11)}"
            )
    print("avg |pitch|: the strike's deviation from the base z axis; stage counts are per frame")
    print("up<=soft / up<=hard: share of the true rocks' upward-facing area within theta_soft / theta_hard of z")
