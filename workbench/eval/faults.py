"""`workbench eval faults`: the pipeline on a recording (or a scenario) with one fault injected at a time, each
scored against the same frames without it: which guard caught it, and what it left in the robot-free cloud.

A fault is input a site sends on a bad day, well-formed but wrong: a joint reading that jumps, intrinsics that are
not finite, depth in millimetres, a stamp out of order, a frame repeated. Per fault:
- detected: a guard (pipeline/plausibility.py) refused a faulty frame or left a camera out; which ones, and at
  which of the fault's frames first (`frames_to_detect`, 0: its first).
- ghost points: points of the robot-free cloud farther than `GHOST_DISTANCE_M` from every point of the clean run's
  cloud of the same frame, the most in one frame while the fault lasts (`during`), in those of its frames from
  the first detected on (`once_detected`), and after it (`after`).
- ghost points beyond dropping: after the fault, against a run whose source dropped the faulty input (the frames,
  or the camera in them): what the fault left in the state beyond the loss of that input. 0: the frames after it
  are as if it never came. (Dropping input alone leaves a few ghosts against the clean run: the background model's
  frame-to-frame difference then spans a longer step, for `lambda_frames` frames.)
- frames to recover: frames after the fault until the cloud equals that of the dropping run, within the ghost
  distance both ways, and stays so.
- false poses: ranked poses farther than `GHOST_DISTANCE_M` from the clean cloud (on rocks that are not there).
Every run is deterministic, so these are exact.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro
from scipy.spatial import cKDTree

from pipeline.config import PipelineParams, to_dict
from pipeline.frames import CameraFrame, Frame, Result
from pipeline.geometry import make_T, rot_z
from pipeline.plausibility import ImplausibleFrame, without_cameras
from pipeline.rig import Rig
from pipeline.runner import Pipeline
from workbench.eval.distributed import Unit, finish, per_process, rig_key, run_units
from workbench.pipelines import resolve_rig
from workbench.sources import SourceArgs

GHOST_DISTANCE_M = 0.05


@dataclass(frozen=True)
class Fault:
    """A fault: its name, what it does, and the frames it touches (from the injection frame `at` on)."""

    name: str
    what: str
    frames: int  # how many frames it lasts (a fault that lasts to the end: a large number)
    apply: Callable[[list[Frame], int], list[Frame]]  # (clean frames, at) -> the frames the pipeline is given
    drop: Callable[[list[Frame], int], list[Frame]]  # (clean frames, at) -> the frames without the faulty input


def _camera(frame: Frame, i: int, **changes) -> Frame:
    cameras = list(frame.cameras)
    cameras[i] = dataclasses.replace(cameras[i], **changes)
    return dataclasses.replace(frame, cameras=tuple(cameras))


def _each(n: int, change: Callable[[Frame], Frame]) -> Callable[[list[Frame], int], list[Frame]]:
    """Frames `at` .. `at + n - 1` changed by `change`."""

    def apply(frames: list[Frame], at: int) -> list[Frame]:
        return [change(f) if at <= k < at + n else f for k, f in enumerate(frames)]

    return apply


def _joint(j: int, delta: float) -> Callable[[Frame], Frame]:
    def change(frame: Frame) -> Frame:
        q = frame.q.copy()
        q[j] += delta
        return dataclasses.replace(frame, q=q)

    return change


def _stuck(j: int, n: int) -> Callable[[list[Frame], int], list[Frame]]:
    """Joint `j` reads the value it had at `at` for `n` frames (an encoder that stopped updating)."""

    def apply(frames: list[Frame], at: int) -> list[Frame]:
        held = frames[at].q[j]
        out = []
        for k, f in enumerate(frames):
            if at <= k < at + n:
                q = f.q.copy()
                q[j] = held
                f = dataclasses.replace(f, q=q)
            out.append(f)
        return out

    return apply


def _scaled_depth(scale: float) -> Callable[[Frame], Frame]:
    return lambda f: _camera(f, 1, depth_m=f.cameras[1].depth_m * np.float32(scale))


def _half_size(frame: Frame) -> Frame:
    c = frame.cameras[1]
    return _camera(frame, 1, rgb=c.rgb[::2, ::2], depth_m=c.depth_m[::2, ::2])


def _bumped(frame: Frame) -> Frame:
    """The second camera moved by 2 cm and turned by 1 deg, while its reported extrinsics stay."""
    c = frame.cameras[1]
    moved = np.linalg.inv(make_T(rot_z(np.deg2rad(1.0)), [0.02, 0.0, 0.0]))
    return _camera(frame, 1, T_aux_cam=c.T_aux_cam @ moved)


def _frozen(n: int) -> Callable[[list[Frame], int], list[Frame]]:
    """The second camera delivers the image and depth it had at `at` in the `n - 1` frames after it."""

    def apply(frames: list[Frame], at: int) -> list[Frame]:
        held: CameraFrame = frames[at].cameras[1]
        return [
            _camera(f, 1, rgb=held.rgb, depth_m=held.depth_m) if at < k < at + n else f for k, f in enumerate(frames)
        ]

    return apply


def _drop_frames(n: int) -> Callable[[list[Frame], int], list[Frame]]:
    return lambda frames, at: [f for k, f in enumerate(frames) if not at <= k < at + n]


def _without_second_camera(frame: Frame) -> Frame:
    return without_cameras(frame, {frame.cameras[1].name})


def _drop_camera(n: int, first: int = 0) -> Callable[[list[Frame], int], list[Frame]]:
    """The second camera left out of frames `at + first` .. `at + n - 1` (their truth too, which follows the
    cameras)."""

    def apply(frames: list[Frame], at: int) -> list[Frame]:
        drop = _each(n - first, _without_second_camera)
        return drop(frames, at + first)

    return apply


def _nothing(frames: list[Frame], at: int) -> list[Frame]:
    return list(frames)


def _every_other(n: int, change: Callable[[list[Frame], int], Frame]) -> Callable[[list[Frame], int], list[Frame]]:
    """Every other frame after `at`, up to `at + n - 1`, replaced by `change(frames, k)`."""

    def apply(frames: list[Frame], at: int) -> list[Frame]:
        out = list(frames)
        for k in range(at + 1, min(at + n, len(frames)), 2):
            out[k] = change(frames, k)
        return out

    return apply


def _half_rate(n: int) -> Callable[[list[Frame], int], list[Frame]]:
    """The second camera's depth at half the rate for `n` frames: each odd frame repeats the depth before it."""
    return _every_other(n, lambda frames, k: _camera(frames[k], 1, depth_m=frames[k - 1].cameras[1].depth_m))


def _drop_camera_every_other(n: int) -> Callable[[list[Frame], int], list[Frame]]:
    """The second camera left out of the frames `_half_rate` repeats its depth in."""
    return _every_other(n, lambda frames, k: _without_second_camera(frames[k]))


def _repeated(frames: list[Frame], at: int) -> list[Frame]:
    return [*frames[: at + 1], frames[at], *frames[at + 1 :]]


def _swapped(frames: list[Frame], at: int) -> list[Frame]:
    return [*frames[:at], frames[at + 1], frames[at], *frames[at + 2 :]]


FOREVER = 1 << 30
FAULTS = (
    Fault("joint_jump", "the boom reads +1 rad for one frame", 1, _each(1, _joint(1, 1.0)), _drop_frames(1)),
    Fault("joint_jump_3", "the boom reads +10 rad for three frames", 3, _each(3, _joint(1, 10.0)), _drop_frames(3)),
    Fault("joint_stuck", "the arm's encoder holds its value for 10 frames", 10, _stuck(2, 10), _drop_frames(10)),
    Fault("intrinsics_nan", "the second camera's K is all NaN for 10 frames", 10,
          _each(10, lambda f: _camera(f, 1, K=np.full((3, 3), np.nan))), _drop_camera(10)),
    Fault("depth_half", "the second camera's depth x0.5 for one frame", 1, _each(1, _scaled_depth(0.5)),
          _drop_camera(1)),
    Fault("depth_millimetres", "the second camera's depth in millimetres from then on", FOREVER,
          _each(FOREVER, _scaled_depth(1000.0)), _drop_camera(FOREVER)),
    Fault("half_size_image", "the second camera's images at half size, with full-size K, for one frame", 1,
          _each(1, _half_size), _drop_camera(1)),
    Fault("stamp_backwards", "a stamp 0.25 s before the one before it", 1,
          _each(1, lambda f: dataclasses.replace(f, stamp=f.stamp - 0.25)), _drop_frames(1)),
    Fault("stamp_nan", "a NaN stamp", 1, _each(1, lambda f: dataclasses.replace(f, stamp=float("nan"))),
          _drop_frames(1)),
    Fault("frame_repeated", "a frame delivered twice", 1, _repeated, _nothing),
    Fault("frames_swapped", "two frames out of order", 2, _swapped, _drop_frames(2)),
    Fault("camera_frozen", "the second camera repeats one image and depth for 10 frames", 10, _frozen(10),
          _drop_camera(10, first=1)),
    Fault("depth_half_rate", "the second camera's depth map sent twice each, for 10 frames", 10, _half_rate(10),
          _drop_camera_every_other(10)),
    Fault("camera_bumped", "the second camera moved 2 cm / 1 deg, its extrinsics not updated, from then on",
          FOREVER, _each(FOREVER, _bumped), _drop_camera(FOREVER)),
)  # fmt: skip
FAULT_NAMES = tuple(f.name for f in FAULTS)


def _step(pipeline: Pipeline, frame: Frame, params: PipelineParams) -> tuple[Result | None, list[str]]:
    """(the result, or None when refused; the guards that fired)."""
    try:
        result = pipeline.step(frame, params)
    except ImplausibleFrame as e:
        return None, [f.guard for f in e.findings]
    return result, [f.guard for f in result.guards]


def _ghosts(points: np.ndarray, clean: cKDTree) -> int:
    if not len(points):
        return 0
    distance, _ = clean.query(np.asarray(points, np.float64), distance_upper_bound=GHOST_DISTANCE_M)
    return int(np.sum(~np.isfinite(distance)))


def _run(
    pipeline: Pipeline, frames: Sequence[Frame], params: PipelineParams
) -> list[tuple[Frame, Result | None, list[str]]]:
    return [(frame, *_step(pipeline, frame, params)) for frame in frames]


def _clouds_by_frame(run) -> dict[int, np.ndarray]:
    return {frame.index: np.asarray(result.cloud_scene_aux, np.float64) for frame, result, _ in run if result}


def clean_clouds(frames: Sequence[Frame], make_pipeline: Callable[[], Pipeline], params: PipelineParams) -> dict:
    """Frame index -> KD-tree of the fault-free run's robot-free cloud: what every fault is scored against."""
    clean_run = _run(make_pipeline(), frames, params)
    refused = [frame.index for frame, result, _ in clean_run if result is None]
    if refused:
        raise ValueError(f"frames {refused} of the clean frames are refused by the guards: not a clean run")
    return {i: cKDTree(points) for i, points in _clouds_by_frame(clean_run).items()}


def score_fault(
    frames: Sequence[Frame],
    clean: dict,
    make_pipeline: Callable[[], Pipeline],
    params: PipelineParams,
    fault: Fault,
    at: int,
) -> dict:
    """The figures of the module's docstring for `fault` injected at frame `at`, against the `clean` clouds."""
    dropped = _clouds_by_frame(_run(make_pipeline(), fault.drop(frames, at), params))
    dropped_trees = {i: cKDTree(points) for i, points in dropped.items()}
    guards: list[str] = []
    failed, during, once_detected, after, beyond, false_poses, last_off = 0, 0, 0, 0, 0, 0, None
    first_detected = None
    end = at + min(fault.frames, len(frames))
    for k, (frame, result, fired) in enumerate(_run(make_pipeline(), fault.apply(frames, at), params)):
        guards += fired
        if fired and first_detected is None and k >= at:
            first_detected = k
        if result is None:
            failed += 1
            continue
        cloud = np.asarray(result.cloud_scene_aux, np.float64)
        ghosts = _ghosts(cloud, clean[frame.index])
        T_aux_base = np.linalg.inv(result.T_base_aux)
        positions = np.array([T_aux_base[:3, :3] @ p.pose.position_base + T_aux_base[:3, 3] for p in result.poses])
        false_poses += _ghosts(positions.reshape(-1, 3), clean[frame.index])
        if k < end:
            during = max(during, ghosts)
            if first_detected is not None:
                once_detected = max(once_detected, ghosts)
            continue
        after = max(after, ghosts)
        reference = dropped.get(frame.index)
        if reference is None:
            continue
        off = _ghosts(cloud, dropped_trees[frame.index])
        missing = _ghosts(reference, cKDTree(cloud)) if len(cloud) else len(reference)
        beyond = max(beyond, off)
        if off or missing:
            last_off = k
    lasts = end >= len(frames)
    return {
        "what": fault.what,
        "detected": bool(guards),
        "guard": sorted(set(guards)),
        "frames_to_detect": None if first_detected is None else first_detected - at,
        "frames_failed": failed,
        "ghost_points_during": during,
        "ghost_points_once_detected": None if first_detected is None else once_detected,
        "ghost_points_after": None if lasts else after,
        "ghost_points_beyond_dropping": None if lasts else beyond,
        "frames_to_recover": None if lasts else (0 if last_off is None else last_off - end + 1),
        "false_poses": false_poses,
    }


def row_line(name: str, row: dict) -> str:
    """A fault's row as the suite prints it."""
    return (
        f"{name}: detected {row['detected']} {row['guard']} at its frame {row['frames_to_detect']}, "
        f"{row['frames_failed']} refused, ghost points {row['ghost_points_during']} during "
        f"({row['ghost_points_once_detected']} once detected), {row['ghost_points_after']} after "
        f"({row['ghost_points_beyond_dropping']} beyond dropping the input), {row['frames_to_recover']} frames to "
        f"recover, {row['false_poses']} false poses"
    )


def evaluate(
    frames: Sequence[Frame],
    make_pipeline: Callable[[], Pipeline],
    params: PipelineParams,
    faults: Sequence[Fault],
    at: int,
    log=print,
) -> dict:
    """Per fault, injected at frame `at` of `frames`, the figures of the module's docstring, here in this process."""
    frames = list(frames)
    clean = clean_clouds(frames, make_pipeline, params)
    out = {}
    for fault in faults:
        out[fault.name] = score_fault(frames, clean, make_pipeline, params, fault, at)
        log(row_line(fault.name, out[fault.name]))
    return out


def fault_unit(source: SourceArgs, rig: Rig, params: PipelineParams, name: str, at: int) -> dict:
    """Fault `name` scored on the source's frames (opened, and its clean run made, once per process): its row and the
    number of frames. A unit of `eval faults`."""
    from workbench.eval.commands import sim_pipeline

    def frames_and_clean() -> tuple[list[Frame], dict]:
        frames = list(source.open(rig))
        if not 0 <= at < len(frames) - 2:
            raise ValueError(f"eval faults: --at {at} must leave frames after it ({len(frames)} frames)")
        return frames, clean_clouds(frames, lambda: sim_pipeline(rig), params)

    key = ("faults", source, rig_key(rig), json.dumps(to_dict(params), sort_keys=True))
    frames, clean = per_process(key, frames_and_clean)
    fault = next(f for f in FAULTS if f.name == name)
    return {"row": score_fault(frames, clean, lambda: sim_pipeline(rig), params, fault, at), "frames": len(frames)}


def fault_table(metrics: dict) -> str:
    """The report as a Markdown table, a row per fault."""
    head = "| fault | detected | guard | at frame | refused | ghost points during | once detected | after |"
    rows = [head + " beyond dropping | frames to recover | false poses |", "|:--|:--|:--|" + "--:|" * 8]
    for name, m in metrics.items():
        at, detected, after, beyond, recover = (
            "-" if m[k] is None else m[k]
            for k in (
                "frames_to_detect",
                "ghost_points_once_detected",
                "ghost_points_after",
                "ghost_points_beyond_dropping",
                "frames_to_recover",
            )
        )
        rows.append(
            f"| {name} | {'yes' if m['detected'] else 'no'} | {', '.join(m['guard']) or '-'} | {at} "
            f"| {m['frames_failed']} | {m['ghost_points_during']} | {detected} | {after} | {beyond} | {recover} "
            f"| {m['false_poses']} |"
        )
    return "\n".join(rows)


def eval_faults(
    source: Annotated[SourceArgs, tyro.conf.OmitArgPrefixes] = SourceArgs(scenario="sweep-7", frames=30),
    at: int = 10,
    faults: tuple[str, ...] = FAULT_NAMES,
    guards: bool = True,
    params: Path | None = None,
    pipeline: PipelineParams = PipelineParams(),
    rig: Path | None = None,
    json: Path | None = None,
    progress: bool = True,
    ray: str | None = None,
) -> int:
    """Inject each fault into the same frames and score what it leaves: detected by which guard, frames refused,
    ghost points in the robot-free cloud during and after it, frames to recover, poses on rocks that are not there.

    Args:
        source: the frames (a scenario or a recording); the fault-free run of the same frames is the reference.
        at: the frame index (in the source's order) where each fault starts.
        faults: which faults (all by default).
        guards: the entry guards on (`--no-guards`: the pipeline as it was without them, for the before/after).
        params: pipeline parameters file under the --pipeline flags; default: the paper's values.
        pipeline: the pipeline's parameters.
        rig: the site's rig file; default: the simulated lab.
        json: write the report here too.
        progress: show a progress bar (over the faults, with the time left).
        ray: run each fault as a Ray task on the cluster at this address ("local": one started for the run), its
            frames opened (rendered, for a scenario) and its clean run made there once per worker; a recording
            must be at the same path on every node. Default: in-process, no Ray (workbench/eval/distributed.py).
    """
    from workbench.eval.commands import check_devices, sim_pipeline
    from workbench.eval.report import write_report

    unknown = sorted(set(faults) - set(FAULT_NAMES))
    if unknown:
        raise SystemExit(f"eval faults: unknown faults {unknown}; the faults are {', '.join(FAULT_NAMES)}")
    if source.replay is None and source.bag is None and not 0 <= at < source.frames - 2:
        raise SystemExit(f"eval faults: --at {at} must leave frames after it ({source.frames} frames)")
    site = resolve_rig(rig)
    params = dataclasses.replace(pipeline, plausibility=dataclasses.replace(pipeline.plausibility, enabled=guards))
    params = sim_pipeline(site).effective_params(params)
    check_devices(params)
    t0 = time.perf_counter()
    chosen = [f.name for f in FAULTS if f.name in faults]
    units = [Unit((k,), source.seed, fault_unit, (source, site, params, name, at)) for k, name in enumerate(chosen)]
    results, failed = run_units(units, ray, "faults", progress)
    metrics = {chosen[key[0]]: result["row"] for key, result in results.items()}
    for name, row in metrics.items():
        print(row_line(name, row))
    wall = time.perf_counter() - t0
    frames = next((r["frames"] for r in results.values()), None)
    config = {"source": source.scenario if source.replay is None else str(source.replay), "frames": frames}
    config |= {"at": at, "guards": guards, "ghost_distance_m": GHOST_DISTANCE_M, "params": to_dict(params)}
    config["failed"] = [f.report() for f in failed]
    write_report(json, "faults", metrics, config, wall)
    print(fault_table(metrics))
    return finish(failed, wall)
