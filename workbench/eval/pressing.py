"""`workbench eval pressing`: the paper's pressing trials ("Quality assessment of rock-breaking poses") in MuJoCo,
for this method and the Centroid baseline on the same scenes with the same reaching errors.

Protocol, per configuration c (scene "rocks-N", hammer parked at home, seed seed_base + c) and per method:
1. the method's pipeline runs `frames` frames from the home position; the poses of the last frame are the fixed set;
2. the set is visited in priority order, re-ranked after each visit as the paper's state machine does (the
   prioritisation score of the remaining poses, the distance-to-last-visited criterion now measured from the pose
   just visited; temporal counts and volumes as fixed);
3. the k-th visited pose gets the configuration's k-th reaching error (the same for every method): a position error
   of `position_sigma_m` per axis, its norm clipped to `position_max_m`, and a pitch error (a turn of the strike axis
   in the arm's plane, about the pose's y axis) of `pitch_sigma_rad`, clipped to `pitch_max_rad` (the paper's
   acceptance: a pose reached outside 0.08 m / 0.08 rad is not pressed);
4. the rocks are reset to their settled poses, the chisel is placed `standoff_m` back along its (erroneous) axis
   from the (erroneous) reached position and pushed along that axis with a constant force for `duration_s`, then,
   in the percussive load, hammered with the machine's blows for `hammer_s` more (`workbench.sim.pressing`);
5. the trace is classified (`classify`). The target rock is the true rock whose mesh surface (its exact closest
   point) lies nearest the pose's position; the sphere of the slip criterion is centred at the pose's position.

Outcomes, from a trace sampled every few ms (`classify`):
- contact is *detected* at the first time t at which, over the window [t - detect_window_s, t], the chisel has
  touched the target rock at every sample and the tip has moved slower than `still_speed_m_s`: the machine stalls
  against the rock while its actuator pushes. It stands in for the paper's detector (a learned model's prediction
  diverging from the still machine over a 1.5 s window), which a mere touch does not trigger;
- success: contact detected, the tip inside the sphere of `sphere_radius_m` about the pose from then to the end,
  and still on the target rock at the end (stable contact held);
- post-contact slip: contact detected, but then the tip left the sphere or the chisel lost the target rock;
- no contact: never detected, split into pre-contact slip (the chisel touched the target rock at some point, but it
  moved or the chisel slid off before contact was stable) and true no contact (it never touched the target rock).

Other physics (`evaluate`'s `variants`: load, friction, force) press the same poses in the same order with the same
reaching errors again, for a sensitivity table.

Methods are parameter sets (`METHODS`): the surface generator or the Centroid baseline, over the segmentation sources
named, ranked with a support weight (`ours+support`, beyond the paper: pipeline/support.py); a method whose sources
the pipeline lacks (the image branch not wired) is reported as unavailable. A weight only reorders the same set, so
`ours+support` is compared with `ours:pcl+img` on the strike each rock gets first (`first_per_rock`) as well.
"""

from __future__ import annotations

import dataclasses
import time
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.config import PipelineParams, PrioritisationParams
from pipeline.frames import Result
from pipeline.o3d import o3d
from pipeline.prioritisation import CRITERIA, PoseProcessor, ScoredPose, normalised_criteria, score
from pipeline.rig import Rig
from pipeline.runner import Pipeline
from workbench.eval.distributed import Failure, Unit, run_units
from workbench.eval.report import fmt
from workbench.eval.stats import VERDICTS, paired_difference_pct, trials_to_tell_apart, wilson_pct
from workbench.sim.pressing import PressingParams, PressingScene, PressTrace
from workbench.sim.source import SimSource
from workbench.sim.world import floor_z_base

OUTCOMES = ("success", "post_contact_slip", "no_contact", "true_no_contact", "pre_contact_slip")


@dataclass(frozen=True)
class Method:
    """A pose generator over segmentation sources, ranked with a support weight: one column of the comparison."""

    generator: str  # "surface" | "centroid"
    sources: tuple[str, ...]
    lambda_support: float = 0.0  # the support criterion's weight (pipeline/support.py); 0: the paper's ranking


# The support-aware method's weight: as large as the paper's largest (lambda_4), so that support can outrank the
# other criteria; not tuned.
SUPPORT_WEIGHT = 5.0

MethodName = Literal["ours:pcl+img", "centroid:img", "centroid:img+pcl", "ours:pcl", "centroid:pcl", "ours+support"]
# The paper's three (ours over both sources; Centroid img and img+pcl), then the same-segmentation controls, then
# ours ranked with the support criterion (beyond the paper).
METHODS: dict[str, Method] = {
    "ours:pcl+img": Method("surface", ("pcl", "img")),
    "centroid:img": Method("centroid", ("img",)),
    "centroid:img+pcl": Method("centroid", ("img", "pcl")),
    "ours:pcl": Method("surface", ("pcl",)),
    "centroid:pcl": Method("centroid", ("pcl",)),
    "ours+support": Method("surface", ("pcl", "img"), SUPPORT_WEIGHT),
}
SUPPORT_BINS_M = (0.0, 0.03)  # the support margins' bins of the success table: < 0, [0, 0.03), >= 0.03
SUPPORT = CRITERIA.index("support")  # the support margin's column in a ScoredPose's criteria
METHOD_NAMES: tuple[MethodName, ...] = typing.get_args(MethodName)


def uses_image_branch(methods: Sequence[str]) -> bool:
    """Whether a method of `methods` takes the image branch's poses."""
    return any("img" in METHODS[m].sources for m in methods)


# The paper's table "Quality assessment of rock-breaking poses" (real world, 111 poses of 11 configurations) [%]:
# outcome -> (quantitative, qualitative); the split of "no contact" is qualitative only.
PAPER = {
    "success": (72.07, 72.07),
    "post_contact_slip": (0.00, 3.60),
    "no_contact": (27.93, 24.32),
    "true_no_contact": (None, 10.81),
    "pre_contact_slip": (None, 13.51),
}


@dataclass(frozen=True)
class ReachingParams:
    """The reaching controller's error: where the chisel actually is when the pose counts as reached."""

    position_sigma_m: float = 0.02
    """Standard deviation of the tip position error, per axis [m]."""
    position_max_m: float = 0.08
    """The error's norm is clipped to this (the paper's acceptance distance) [m]."""
    pitch_sigma_rad: float = 0.02
    """Standard deviation of the pitch error (a turn of the strike axis in the arm's plane) [rad]."""
    pitch_max_rad: float = 0.08
    """The pitch error is clipped to +- this (the paper's acceptance angle) [rad]."""


@dataclass(frozen=True)
class OutcomeParams:
    """How a trace is classified (see the module docstring)."""

    sphere_radius_m: float = 0.20
    """The paper's slip sphere about the target pose [m]."""
    detect_window_s: float = 0.5
    """Contact is detected after the chisel has stalled on the target rock this long [s]."""
    still_speed_m_s: float = 0.02
    """Tip speed below which the chisel counts as stalled [m/s] (a tenth of the unloaded chisel's speed)."""
    off_rock_m: float = 0.03
    """A failed pose farther than this from every rock's surface was not on a rock (on the grate, on a ghost) [m]."""
    rock_moved_m: float = 0.02
    """A failed trial whose target rock's centre moved more than this toppled or slid the rock [m]."""


FAILURE_CAUSES = (
    "pose not on any rock",
    "struck something else first",
    "rock toppled or slid",
    "slid off a steep face",
    "reach error",
    "unexplained",
)


def failure_cause(trial: dict, params: OutcomeParams, friction_deg: float, reaching: ReachingParams) -> str | None:
    """Why a trial failed, the first cause that holds, in the order of `FAILURE_CAUSES`; None for a success.
    `trial` is a record of `run_trials`."""
    if trial["outcome"] == "success":
        return None
    if trial["pose_to_rock_m"] > params.off_rock_m:
        return FAILURE_CAUSES[0]
    if trial["first_touch"] not in (None, "target"):
        return FAILURE_CAUSES[1]
    if trial["max_target_displacement_m"] > params.rock_moved_m:
        return FAILURE_CAUSES[2]
    if trial["incidence_deg"] is not None and trial["incidence_deg"] > friction_deg:
        return FAILURE_CAUSES[3]
    near_limit = 0.75  # an error this close to the acceptance limit puts the chisel beside the pose's face
    if trial["reaching_error_m"] > near_limit * reaching.position_max_m or abs(trial["pitch_error_rad"]) > (
        near_limit * reaching.pitch_max_rad
    ):
        return FAILURE_CAUSES[4]
    return FAILURE_CAUSES[5]


@dataclass(frozen=True)
class Outcome:
    outcome: str  # "success" | "post_contact_slip" | "true_no_contact" | "pre_contact_slip"
    detected_at_s: float | None  # when contact was detected
    touched_target: bool
    max_distance_after_detection_m: float | None  # farthest the tip got from the pose once contact was detected


def classify(
    t: np.ndarray,
    tip_base: np.ndarray,
    target_contact: np.ndarray,
    pose_position_base: np.ndarray,
    params: OutcomeParams | None = None,
) -> Outcome:
    """The outcome of a trial from its trace: times (T,), tip positions (T, 3), contact with the target (T,) bool."""
    params = params or OutcomeParams()
    t = np.asarray(t, np.float64)
    tip = np.asarray(tip_base, np.float64).reshape(-1, 3)
    touching = np.asarray(target_contact, bool)
    if not (len(t) == len(tip) == len(touching)) or len(t) < 2:
        raise ValueError(
            f"classify: expected matching traces of >= 2 samples, got {len(t)}, {len(tip)}, {len(touching)}"
        )
    # Tip speed over each sample interval, assigned to the interval's end; sample 0 counts as still.
    speed = np.r_[0.0, np.linalg.norm(np.diff(tip, axis=0), axis=1) / np.maximum(np.diff(t), 1e-12)]
    stalled = touching & (speed < params.still_speed_m_s)
    touched = bool(touching.any())
    # Index of the first sample ending a run of stalled samples that spans detect_window_s.
    detected = None
    run_start = None
    for k in range(len(t)):
        if not stalled[k]:
            run_start = None
            continue
        run_start = k if run_start is None else run_start
        if t[k] - t[run_start] >= params.detect_window_s - 1e-9:
            detected = k
            break
    if detected is None:
        return Outcome("pre_contact_slip" if touched else "true_no_contact", None, touched, None)
    distance = np.linalg.norm(tip[detected:] - np.asarray(pose_position_base, np.float64), axis=1)
    held = bool(distance.max() <= params.sphere_radius_m and touching[-1])
    return Outcome("success" if held else "post_contact_slip", float(t[detected]), touched, float(distance.max()))


def classify_trace(trace: PressTrace, pose_position_base: np.ndarray, params: OutcomeParams | None = None) -> Outcome:
    return classify(trace.t, trace.tip_base, trace.target_contact, pose_position_base, params)


def reaching_errors(seed: int, n: int, params: ReachingParams) -> tuple[np.ndarray, np.ndarray]:
    """((n, 3) position errors [m], (n,) pitch errors [rad]) for the visits of one configuration (deterministic)."""
    # One stream each, so the first k errors are the same whatever n: every method gets the same k-th error.
    dp = np.random.default_rng([seed, 0x5E55, 0]).normal(0.0, params.position_sigma_m, (n, 3))
    norm = np.linalg.norm(dp, axis=1, keepdims=True)
    dp = np.where(norm > params.position_max_m, dp * params.position_max_m / np.maximum(norm, 1e-12), dp)
    dpitch = np.random.default_rng([seed, 0x5E55, 1]).normal(0.0, params.pitch_sigma_rad, n)
    dpitch = np.clip(dpitch, -params.pitch_max_rad, params.pitch_max_rad)
    return dp, dpitch


def reached_pose(
    position_base: np.ndarray, R_base_pose: np.ndarray, dp: np.ndarray, dpitch: float
) -> tuple[np.ndarray, np.ndarray]:
    """(reached tip position (3,), reached strike axis (3,)): the pose with a reaching error.

    The pitch error turns the strike axis (the pose's z) about the pose's y axis, the normal of the arm's plane.
    """
    turn = Rotation.from_rotvec(dpitch * R_base_pose[:, 1]).as_matrix()
    return np.asarray(position_base, np.float64) + dp, turn @ R_base_pose[:, 2]


def visit_order(poses: Sequence[ScoredPose], eef_base: np.ndarray, params: PrioritisationParams) -> list[ScoredPose]:
    """The fixed set in the order the paper's state machine visits it: the best-scored pose first, then the set
    re-scored without it, its distance-to-last-visited criterion now measured from the pose just visited."""
    remaining = list(poses)
    order: list[ScoredPose] = []
    last = None
    while remaining:
        positions = np.array([p.pose.position_base for p in remaining]).reshape(-1, 3)
        d_eef = np.linalg.norm(positions - eef_base, axis=1)
        d_last = np.zeros(len(remaining)) if last is None else np.linalg.norm(positions - last, axis=1)
        # The temporal counts, volumes and supports as fixed; the distances from where the chisel is now.
        temporal = [p.temporal for p in remaining]
        volume = [p.pose.proto.rock_volume_m3 for p in remaining]
        raw = np.column_stack([d_eef, temporal, volume, d_last, [p.raw_criteria[SUPPORT] for p in remaining]])
        best = int(
            np.argmax(score(normalised_criteria(raw, params), params))
        )  # first of equals: the pipeline's rank breaks ties
        order.append(remaining.pop(best))
        last = order[-1].pose.position_base
    return order


def visit_orders(
    fixed: Mapping[str, tuple[Sequence[ScoredPose], np.ndarray]], params: Mapping[str, PipelineParams]
) -> dict[str, list[ScoredPose]]:
    """Each method's fixed set (`fixed_poses`) in its visit order, under that method's own prioritisation (its
    support weight among it)."""
    return {m: visit_order(poses, eef, params[m].prioritisation) for m, (poses, eef) in fixed.items()}


class TruthRocks:
    """The settled rocks' meshes: which rock a pose lies on, how far from its surface, and the true surface normal
    there, all from the exact closest point on the meshes (Open3D's ray-casting scene), not from a sample of them:
    a coarse mesh's facets are decimetres across."""

    def __init__(self, rocks: Sequence) -> None:
        self._scene = o3d.t.geometry.RaycastingScene()
        self._rock_of_geometry: dict[int, int] = {}
        self._triangles: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # per rock: centroids, normals, areas
        for i, rock in enumerate(rocks):
            v = np.asarray(rock.vertices_base(), np.float64)
            triangles = np.asarray(rock.triangles, np.int64)
            a, b, c = (v[triangles[:, k]] for k in range(3))
            cross = np.cross(b - a, c - a)
            area = 0.5 * np.linalg.norm(cross, axis=1)
            self._triangles.append(((a + b + c) / 3.0, cross / np.maximum(2 * area[:, None], 1e-12), area))
            geometry = self._scene.add_triangles(
                o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32))
            )
            self._rock_of_geometry[int(geometry)] = i

    def closest(self, position_base: np.ndarray) -> tuple[int, float, np.ndarray | None]:
        """(index of the rock whose surface is nearest, distance to it [m], the closest point (3,)); (-1, inf,
        None) without rocks."""
        if not self._rock_of_geometry:
            return -1, float("inf"), None
        query = o3d.core.Tensor(np.asarray(position_base, np.float32).reshape(1, 3))
        answer = self._scene.compute_closest_points(query)
        point = answer["points"].numpy()[0].astype(np.float64)
        rock = self._rock_of_geometry[int(answer["geometry_ids"].numpy()[0])]
        return rock, float(np.linalg.norm(point - np.asarray(position_base, np.float64))), point

    def surface_normal(self, rock: int, point_base: np.ndarray, radius_m: float = 0.03) -> np.ndarray:
        """(3,) area-weighted mean outward normal of `rock`'s facets whose centroids lie within `radius_m` of its
        surface point `point_base` (and at least the facet nearest it): the face the chisel point meets, at about
        the point's size."""
        centroids, normals, areas = self._triangles[rock]
        distance = np.linalg.norm(centroids - point_base, axis=1)
        near = (distance <= radius_m) | (distance == distance.min())
        n = (normals[near] * areas[near, None]).sum(axis=0)
        return n / max(float(np.linalg.norm(n)), 1e-12)


def fixed_poses(
    frames: Sequence, pipeline: Pipeline, params: dict[str, PipelineParams]
) -> dict[str, tuple[tuple[ScoredPose, ...], np.ndarray]]:
    """Per method: the ranked poses of the last of `frames`, and the chisel tip at home then (base frame). The
    methods differ only in stage 4 (`params[m]`: generator and sources), so stages 1-3 run once a frame, under the
    first method's parameters, and stage 4 once per method with its own PoseProcessor, as if each had its own
    pipeline."""
    if not params:
        return {}
    processors = {m: PoseProcessor() for m in params}
    first = next(iter(params.values()))
    results: dict[str, Result] = {}
    for frame in frames:
        rocks = pipeline.step_rocks(frame, first)
        results = {m: pipeline.step_poses(rocks, p, processors[m]) for m, p in params.items()}
    tip_link = pipeline.robot.link_names[pipeline.robot.tip_index]
    return {m: (r.poses, r.T_base_links[tip_link][:3, 3].copy()) for m, r in results.items()}


def run_trials(
    scene: PressingScene,
    truth: TruthRocks,
    ordered: Sequence[ScoredPose],
    errors: tuple[np.ndarray, np.ndarray],
    outcome_params: OutcomeParams,
) -> list[dict]:
    """Press each pose of the visit order with its reaching error; one record per trial."""
    dps, dpitches = errors
    records = []
    for k, scored in enumerate(ordered):
        pose = scored.pose
        rock, distance, point = truth.closest(pose.position_base)
        tip, axis = reached_pose(pose.position_base, pose.R_base_pose, dps[k], float(dpitches[k]))
        start = tip - scene.params.standoff_m * axis
        trace = scene.press(start, axis, rock)
        outcome = classify_trace(trace, pose.position_base, outcome_params)
        normal = None if point is None else truth.surface_normal(rock, point)
        incidence = None if normal is None else float(np.degrees(np.arccos(np.clip(-axis @ normal, -1.0, 1.0))))
        touching = np.flatnonzero(trace.target_contact | trace.other_contact)
        first = int(touching[0]) if len(touching) else None
        first_touch = None if first is None else ("target" if trace.target_contact[first] else "other")
        records.append(
            {
                "visit": k,
                "rank": scored.rank,
                "source": pose.proto.source,
                "target_rock_id": scene.rocks[rock].rock_id if rock >= 0 else None,
                "support_m": float(scored.raw_criteria[SUPPORT]),
                "ends_on": scored.ends_on,
                "pose_base": pose.position_base.tolist(),
                "strike_axis_base": axis.tolist(),
                "pose_to_rock_m": distance,
                "tilt_deg": float(np.degrees(pose.tilt_rad)),
                "incidence_deg": incidence,
                "reaching_error_m": float(np.linalg.norm(dps[k])),
                "pitch_error_rad": float(dpitches[k]),
                "outcome": outcome.outcome,
                "detected_at_s": outcome.detected_at_s,
                "touched_target": outcome.touched_target,
                "max_distance_after_detection_m": outcome.max_distance_after_detection_m,
                "max_target_displacement_m": float(trace.target_displacement_m.max()),
                "touched_other": bool(trace.other_contact.any()),
                "first_touch": first_touch,
                "first_touch_base": None if first is None else trace.tip_base[first].tolist(),
                "start_penetration_m": trace.start_penetration_m,
                "blows": trace.blows,
            }
        )
    return records


def friction_angle_deg(friction: float) -> float:
    """The friction cone's half-angle [deg]: a chisel meeting a face more obliquely than this slides."""
    return float(np.degrees(np.arctan(friction)))


def summarise(trials: Sequence[dict], friction: float) -> dict:
    """Outcome rates [%] over the trials, and what explains them (pose tilt, incidence on the true surface)."""
    n = len(trials)
    counts = {o: sum(t["outcome"] == o for t in trials) for o in OUTCOMES}
    counts["no_contact"] = counts["true_no_contact"] + counts["pre_contact_slip"]
    pct = {o: (100.0 * counts[o] / n if n else None) for o in OUTCOMES}
    incidence = np.array([t["incidence_deg"] for t in trials if t["incidence_deg"] is not None])
    friction_deg = friction_angle_deg(friction)
    by_outcome = {}
    for o in ("success", "post_contact_slip", "true_no_contact", "pre_contact_slip"):
        inc = [t["incidence_deg"] for t in trials if t["outcome"] == o and t["incidence_deg"] is not None]
        by_outcome[o] = float(np.mean(inc)) if inc else None
    return {
        "trials": n,
        "counts": counts,
        "pct": pct,
        "ci95_pct": {o: wilson_pct(counts[o], n) for o in OUTCOMES},
        "poses_per_config": None,
        "mean_tilt_deg": float(np.mean([t["tilt_deg"] for t in trials])) if n else None,
        "mean_incidence_deg": float(incidence.mean()) if len(incidence) else None,
        "incidence_above_friction_angle_pct": float(100.0 * np.mean(incidence > friction_deg))
        if len(incidence)
        else None,
        "friction_angle_deg": friction_deg,
        "mean_incidence_deg_by_outcome": by_outcome,
        "mean_pose_to_rock_m": float(np.mean([t["pose_to_rock_m"] for t in trials])) if n else None,
        "failures_by_cause": {c: sum(t.get("cause") == c for t in trials) for c in FAILURE_CAUSES},
        "started_penetrating": sum(t["start_penetration_m"] > 1e-3 for t in trials),
        "first_per_rock": _success(first_per_rock(trials)),
        "success_by_support": {label: _success(group) for label, group in by_support(trials).items()},
    }


def _success(trials: Sequence[dict]) -> dict:
    n, k = len(trials), sum(t["outcome"] == "success" for t in trials)
    return {"trials": n, "successes": k, "pct": 100.0 * k / n if n else None, "ci95_pct": wilson_pct(k, n)}


def first_per_rock(trials: Sequence[dict]) -> list[dict]:
    """The first visited trial of each target rock per scene: the strike a machine makes first on each rock, the
    one its ranking chooses (the later ones it would make only if that one failed)."""
    seen: set = set()
    first = []
    for t in sorted(trials, key=lambda t: (t["config"], t["visit"])):
        key = (t["config"], t["target_rock_id"])
        if t["target_rock_id"] is not None and key not in seen:
            seen.add(key)
            first.append(t)
    return first


def by_support(trials: Sequence[dict]) -> dict[str, list[dict]]:
    """The trials grouped by their pose's support margin (`SUPPORT_BINS_M`); those without one (not computed: no
    grate model, or a support weight of 0) left out."""
    low, high = SUPPORT_BINS_M
    groups: dict[str, list[dict]] = {f"< {low:g} m": [], f"{low:g}-{high:g} m": [], f">= {high:g} m": []}
    labels = list(groups)
    for t in trials:
        if t.get("ends_on"):
            groups[labels[int(t["support_m"] >= low) + int(t["support_m"] >= high)]].append(t)
    return groups


def evaluate(
    methods: Sequence[str],
    n_rocks: int,
    configs: int,
    frames: int,
    seed_base: int,
    make_pipeline: Callable[[bool], Pipeline],
    params: PipelineParams,
    pressing: PressingParams,
    reaching: ReachingParams,
    outcome: OutcomeParams,
    progress: bool = True,
    rig: Rig | None = None,
    rock_family: str = "rounded",
    rock_meshes: Path | None = None,
    variants: Sequence[PressingParams] = (),
    reposition_frames: int = 0,
    on_end_rocks: int = 0,
    ray: str | None = None,
) -> tuple[dict, list[Failure]]:
    """(metrics, the units that failed): metrics[method] = summary (with per-trial records under "trials_detail");
    unavailable methods listed apart.
    The scenes are `rig`'s (default: the lab), their rocks of `rock_family` (or from the files of `rock_meshes`),
    pressed with its machine's chisel (and its blows, in the percussive load); the last `on_end_rocks` of each
    scene's rocks are stood on their ends (`workbench.sim.physics.settle_rocks`).

    Each of `variants` (other physics: load, friction, force) presses the same poses in the same order with the
    same reaching errors; its results are under "variants", in the same form as the main run's.

    With `reposition_frames` > 0 the reposition trial (`workbench.eval.reposition`) runs on the same scenes under
    `params`, under the main physics; its summary and records are under "reposition".

    Each scene is a unit, in-process or on the Ray cluster at `ray` (`workbench.eval.distributed`)."""
    from workbench.eval.reposition import summarise_reposition

    probe = make_pipeline(uses_image_branch(methods))
    have = {"pcl", *(s.name for s in probe.segmenters)}
    available = [m for m in methods if set(METHODS[m].sources) <= have]
    unavailable = {m: sorted(set(METHODS[m].sources) - have) for m in methods if m not in available}
    method_params = {
        m: dataclasses.replace(
            params,
            pose_generation=dataclasses.replace(
                params.pose_generation, generator=METHODS[m].generator, sources=METHODS[m].sources
            ),
            prioritisation=dataclasses.replace(params.prioritisation, lambda_support=METHODS[m].lambda_support),
        )
        for m in available
    }
    physics = [pressing, *variants]
    t0 = time.perf_counter()
    scene = SceneArgs(n_rocks, frames, rig, rock_family, rock_meshes, on_end_rocks)
    units = [
        Unit((c,), seed_base + c, pressing_config,
             (c, seed_base + c, scene, make_pipeline, method_params, params, physics, reaching, outcome,
              reposition_frames))
        for c in range(configs)
    ]  # fmt: skip
    results, failures = run_units(units, ray, "pressing", progress)
    done = [results[key] for key in sorted(results)]
    trials = [{m: [r for d in done for r in d["trials"][k][m]] for m in available} for k in range(len(physics))]
    poses_per_config = {m: [d["poses"][m] for d in done] for m in available}
    pushed = [r for d in done for r in d["reposition"]]
    runs = [_summaries(by_method, press, poses_per_config) for press, by_method in zip(physics, trials, strict=True)]
    reposition = {**summarise_reposition(pushed), "records": pushed} if reposition_frames > 0 else None
    metrics = {
        **runs[0],
        "variants": runs[1:],
        "reposition": reposition,
        "unavailable": unavailable,
        "wall_s": time.perf_counter() - t0,
    }
    return metrics, failures


@dataclass(frozen=True)
class SceneArgs:
    """What makes a pressing scene of a seed: its rock count, the frames the pipeline runs, the rig, the rocks and how
    many of them stand on their ends."""

    n_rocks: int
    frames: int
    rig: Rig | None
    rock_family: str
    rock_meshes: Path | None
    on_end: int = 0


def pressing_config(
    c: int,
    seed: int,
    scene_args: SceneArgs,
    make_pipeline: Callable[[bool], Pipeline],
    method_params: Mapping[str, PipelineParams],
    params: PipelineParams,
    physics: Sequence[PressingParams],
    reaching: ReachingParams,
    outcome: OutcomeParams,
    reposition_frames: int,
) -> dict:
    """One unit of the suite (`workbench.eval.distributed`): config c's scene, its methods' fixed poses pressed under
    each physics ("trials": per physics, per method, the records), the poses per method, the reposition trial's
    records."""
    from workbench.eval.reposition import reposition_trials

    a = scene_args
    source = SimSource(f"rocks-{a.n_rocks}", a.frames, seed, a.rig, a.rock_family, a.rock_meshes, on_end=a.on_end)
    rendered = [source.frame(i) for i in range(a.frames)]
    needed = {s for p in method_params.values() for s in p.pose_generation.sources}
    fixed = fixed_poses(rendered, make_pipeline("img" in needed), dict(method_params)) if method_params else {}
    truth = TruthRocks(source.rocks)
    errors = reaching_errors(seed, max((len(p) for p, _ in fixed.values()), default=0), reaching)
    orders = visit_orders(fixed, method_params)
    out = {"trials": [], "poses": {m: len(poses) for m, (poses, _) in fixed.items()}, "reposition": []}
    for index, press in enumerate(physics):
        grate, machine = source.rig.grate, source.machine
        scene = PressingScene(source.rocks, grate, machine.chisel, press, floor_z_base(source.rig), machine.percussion)
        if index == 0 and reposition_frames > 0:
            found = reposition_trials(
                source, rendered, partial(make_pipeline, "img" in params.pose_generation.sources), params, scene,
                truth, reposition_frames, outcome.off_rock_m,
            )  # fmt: skip
            out["reposition"] = [r | {"config": c, "seed": seed} for r in found]
        friction_deg = friction_angle_deg(press.friction)
        by_method = {}
        for m in method_params:
            records = run_trials(scene, truth, orders[m], errors, outcome)
            for r in records:
                r.update(config=c, seed=seed, cause=failure_cause(r, outcome, friction_deg, reaching))
            by_method[m] = records
        out["trials"].append(by_method)
    return out


def _summaries(trials: Mapping[str, list[dict]], press: PressingParams, poses_per_config: Mapping) -> dict:
    """One physics' results: per method its summary and trials, the paired comparisons, and the physics."""
    out: dict[str, dict] = {}
    for m, records in trials.items():
        summary = summarise(records, press.friction)
        summary["poses_per_config"] = poses_per_config[m]
        summary["method"] = dataclasses.asdict(METHODS[m])
        summary["trials_detail"] = records
        out[m] = summary
    return {"methods": out, "paired": paired_comparisons(trials), "press": dataclasses.asdict(press)}


def paired_comparisons(trials: Mapping[str, Sequence[dict]]) -> dict[str, dict]:
    """Each of our methods against each Centroid variant on the same scenes: the success rates' difference in
    points, its 95 % interval over scenes (`stats.paired_difference_pct`), and the trials per method a 10-point
    difference at their rates would need to show."""
    out = {}
    ours = [m for m in trials if METHODS[m].generator == "surface" and not METHODS[m].lambda_support]
    centroid = [m for m in trials if METHODS[m].generator == "centroid"]
    supported = [m for m in trials if METHODS[m].lambda_support]
    pairs = [(a, b, "") for a in ours for b in centroid]
    # The support weight changes the order only, so its effect is on the strike each rock gets first.
    pairs += [(a, b, suffix) for a in supported for b in ours for suffix in ("", ", first strike per rock")]
    for a, b, suffix in pairs:
        chosen = {m: first_per_rock(trials[m]) if suffix else trials[m] for m in (a, b)}
        comparison = paired_difference_pct(*(_successes_by_scene(chosen[m]) for m in (a, b)))
        if comparison is None:
            continue
        mean = sum(comparison["rates_pct"]) / 200.0
        comparison["trials_for_10_points"] = trials_to_tell_apart(min(mean + 0.05, 1.0), max(mean - 0.05, 0.0))
        comparison["trials"] = [len(chosen[a]), len(chosen[b])]
        out[f"{a} - {b}{suffix}"] = comparison
    return out


def _successes_by_scene(trials: Sequence[dict]) -> dict[int, tuple[int, int]]:
    by: dict[int, list[int]] = {}
    for t in trials:
        by.setdefault(t["config"], []).append(t["outcome"] == "success")
    return {c: (sum(v), len(v)) for c, v in by.items()}


LABELS = {
    "success": "Success rate",
    "post_contact_slip": "Post-contact slip",
    "no_contact": "No contact detected",
    "true_no_contact": "  -> True no contact",
    "pre_contact_slip": "  -> Pre-contact slip",
}


def _interval(ci: tuple[float, float] | None) -> str:
    return "-" if ci is None else f"[{ci[0]:.1f}, {ci[1]:.1f}]"


def _print_methods(methods: Mapping[str, dict]) -> None:
    names = list(methods)
    header = f"{'Performance metrics [%]':24s}{'paper qn.':>10s}{'paper ql.':>10s}" + "".join(
        f"{n:>18s}" for n in names
    )
    print(header)
    print("-" * len(header))
    for o in ("success", "post_contact_slip", "no_contact", "true_no_contact", "pre_contact_slip"):
        quant, qual = PAPER[o]
        row = f"{LABELS[o]:24s}{fmt(quant, 10)}{fmt(qual, 10)}"
        row += "".join(f"{fmt(methods[n]['pct'][o], 18)}" for n in names)
        print(row)
        ci = "".join(f"{_interval(methods[n]['ci95_pct'][o]):>18s}" for n in names)
        print(f"{'    95 % (Wilson)':24s}{'':20s}{ci}")
    print("-" * len(header))
    extra = [
        ("trials (poses)", lambda m: f"{m['trials']:18d}"),
        (
            "poses per config",
            lambda m: fmt(float(np.mean(m["poses_per_config"])) if m["poses_per_config"] else None, 18),
        ),
        ("mean |pitch| deg", lambda m: fmt(m["mean_tilt_deg"], 18)),
        ("mean incidence deg", lambda m: fmt(m["mean_incidence_deg"], 18)),
        ("incidence > friction %", lambda m: fmt(m["incidence_above_friction_angle_pct"], 18)),
        (
            "pose to rock mm",
            lambda m: fmt(None if m["mean_pose_to_rock_m"] is None else 1e3 * m["mean_pose_to_rock_m"], 18),
        ),
    ]
    extra += [
        ("first strike per rock %", lambda m: fmt(m["first_per_rock"]["pct"], 18)),
        ("    of trials", lambda m: f"{m['first_per_rock']['trials']:18d}"),
        *(
            (f"success, support {label} %", lambda m, label=label: fmt(m["success_by_support"][label]["pct"], 18))
            for label in by_support([])
        ),
    ]
    for label, cell in extra:
        print(f"{label:24s}{'':10s}{'':10s}" + "".join(cell(methods[n]) for n in names))
    print(
        "paper: real world, 111 poses, quantitative (qn.) and observer's qualitative (ql.) assessment; incidence: "
        "angle between the chisel axis and the true rock surface normal where the pose lies (friction angle "
        f"{next(iter(methods.values()))['friction_angle_deg']:.1f} deg)"
    )


def print_table(metrics: dict) -> None:
    """The paper's table laid out per method, its real-world figures beside ours, then the explanatory columns."""
    methods = metrics["methods"]
    names = list(methods)
    if methods:
        _print_methods(methods)
    else:
        print("no method ran")
    for name in names:
        causes = {c: k for c, k in methods[name].get("failures_by_cause", {}).items() if k}
        print(f"{name} failures by cause: " + (", ".join(f"{c} {k}" for c, k in causes.items()) or "none"))
    for pair, c in metrics.get("paired", {}).items():
        lo, hi = c["ci95_pct"]
        verdict = VERDICTS[c["established"]]
        print(
            f"success {pair}: {c['difference_pct']:+.1f} points, 95 % [{lo:+.1f}, {hi:+.1f}] over {c['scenes']} "
            f"scenes ({verdict}); a 10-point difference at these rates needs ~{c['trials_for_10_points']} trials "
            f"per method, this run has {c['trials'][0]} and {c['trials'][1]}"
        )
    for m, missing in metrics["unavailable"].items():
        print(f"{m}: not run, the pipeline has no {'/'.join(missing)} segmentation source")
    if metrics.get("variants"):
        print_sensitivity(metrics)
    if metrics.get("reposition"):
        from workbench.eval.reposition import print_reposition

        print_reposition(metrics["reposition"])


def physics_label(press: Mapping) -> str:
    """A physics setting in a few words: load, chisel friction, force."""
    return f"{press['load']}, friction {press['friction']:g}, {press['force_n']:g} N"


def print_sensitivity(metrics: dict) -> None:
    """Success and slip rates [%] per physics setting (the main run's first) and method, on the same poses."""
    runs = [metrics, *metrics["variants"]]
    names = list(metrics["methods"])
    header = f"{'physics':38s}" + "".join(f"{n:>22s}" for n in names)
    print("\nsensitivity: success % [95 %] / post-contact slip % / pre-contact slip %, same poses and reaching errors")
    print(header)
    print("-" * len(header))
    for run in runs:
        cells = []
        for n in names:
            m = run["methods"][n]
            if not m["trials"]:
                cells.append("--")
                continue
            lo, hi = m["ci95_pct"]["success"]
            pct = m["pct"]
            cells.append(
                f"{pct['success']:.1f} [{lo:.0f},{hi:.0f}] {pct['post_contact_slip']:.0f}/{pct['pre_contact_slip']:.0f}"
            )
        print(f"{physics_label(run['press']):38s}" + "".join(f"{c:>22s}" for c in cells))
