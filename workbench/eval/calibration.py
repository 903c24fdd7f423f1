"""`workbench eval calibration`: recovered camera extrinsics, aux position and joint offsets against the truth.

On the simulator's `calibration` scenario (perturbed rig):
- ICP: every non-fixed camera registered from initial guesses off the truth by exactly `icp_offset_m` and
  `icp_offset_deg` in random directions (`icp_trials` of them), and from what the source reports.
- Keypoints: a dataset with Gaussian click noise on stored frames spread over the arm's motion, solved in the
  paper's two steps and the joint refinement (pipeline/calibration.py) from the nominal calibration, with the
  cameras as ICP (from the reported guess) left them.
- Or a given dataset (`--dataset`, e.g. one clicked in the app on the scenario's captures) and cameras file
  (`--cameras`), scored as they are against the same truth.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.calibration import CameraCalibration, IcpParams, Keypoint, KeypointModel, perturb, pose_error
from pipeline.config import to_dict
from pipeline.rig import Rig
from workbench.calibrate import (
    cameras_from_frame,
    icp_from_frames,
    keypoints_from_frames,
    read_cameras_file,
    read_keypoints,
    rig_icp_params,
    select_keypoint_frames,
    solve_keypoints,
    static_scenario,
)
from workbench.eval.distributed import Unit, failure_lines, per_process, rig_key, run_units
from workbench.pipelines import resolve_rig


def _static_frames(rig: Rig, seed: int, n_frames: int) -> tuple[list, float]:
    """The static scene's frames ICP registers, rendered once per process, and the seconds that took (0 after)."""

    def render() -> list:
        from workbench.sim.source import SimSource

        return list(SimSource(static_scenario("calibration"), n_frames, seed, rig))

    return _timed_once(("calibration static", rig_key(rig), seed, n_frames), render)


def _keypoint_scene(rig: Rig, seed: int, n_frames: int | None) -> tuple[tuple, float]:
    """(the moving scenario's source, the `n_frames` frames stored for clicking, or none) once per process, and the
    seconds that took (0 after)."""

    def render() -> tuple:
        from workbench.sim.source import SimSource

        source = SimSource("calibration", max(n_frames or 0, 84), seed, rig)
        if n_frames is None:
            return source, []
        model = KeypointModel.from_robot(source.robot)
        return source, [source.frame(int(i)) for i in select_keypoint_frames(source, model, n_frames)]

    return _timed_once(("calibration keypoints", rig_key(rig), seed, n_frames), render)


def _timed_once(key: tuple, make: Callable[[], Any]) -> tuple[Any, float]:
    """`per_process(key, make)` and the seconds `make` took here (0 where the value was made before)."""
    made = []

    def timed():
        t0 = time.perf_counter()
        value = make()
        made.append(time.perf_counter() - t0)
        return value

    value = per_process(key, timed)
    return value, (made[0] if made else 0.0)


def icp_unit(
    rig: Rig, seed: int, icp_frames: int, params: IcpParams, guess: int | None, offset_m: float, offset_deg: float
) -> dict:
    """ICP from guess number `guess` (every non-fixed camera off its true pose by `offset_m` and `offset_deg` in
    directions drawn for (seed, guess)), or from the reported extrinsics (None): each camera's errors, and for the
    reported run the cameras it leaves, which the keypoint draws solve with. A unit of the suite."""
    frames, render_s = _static_frames(rig, seed, icp_frames)
    reported = cameras_from_frame(frames[0])
    truth = {c.name: t.T_aux_cam for c, t in zip(frames[0].cameras, frames[0].truth.cameras, strict=True)}
    if guess is None:
        initial = reported
    else:
        rng = np.random.default_rng([seed, guess])
        guesses = {n: T if n == reported.fixed else perturb(T, offset_m, offset_deg, rng) for n, T in truth.items()}
        initial = CameraCalibration(reported.fixed, guesses, reported.K)
    cameras, results = icp_from_frames(frames, initial, params)
    per_camera = {}
    for name, r in results.items():
        t_err, r_err = pose_error(r.T_aux_cam, truth[name])
        t_init, r_init = pose_error(initial.T_aux_cams[name], truth[name])
        per_camera[name] = {
            "trans_err_m": t_err,
            "rot_err_deg": r_err,
            "initial_trans_err_m": t_init,
            "initial_rot_err_deg": r_init,
            "fitness": r.fitness,
            "time_s": r.time_s,
        }
    return {"per_camera": per_camera, "cameras": cameras if guess is None else None, "render_s": render_s}


def keypoint_unit(
    rig: Rig,
    seed: int,
    keypoint_frames: int,
    noise_px: float,
    lam: float,
    cameras: CameraCalibration,
    draw: int,
    given: list[Keypoint] | None = None,
) -> dict:
    """The keypoint calibration from a dataset clicked with noise draw `draw` on the stored frames (or the `given`
    keypoints), solved with `cameras`: its errors against the truth, the solver's report and log. A unit."""
    (source, stored), render_s = _keypoint_scene(rig, seed, None if given is not None else keypoint_frames)
    robot, model = source.robot, KeypointModel.from_robot(source.robot)
    if given is None:
        keypoints = keypoints_from_frames(stored, robot, model, noise_px, np.random.default_rng([seed, draw]))
    else:
        keypoints = given
    actual, nominal = source.rig_truth, rig.robot_calibration()
    lines: list[str] = []
    final, report = solve_keypoints(robot, model, keypoints, cameras, nominal, lam, log=lines.append)
    dq_err = np.rad2deg(np.abs(np.asarray(final.joint_offsets) - actual.dq))
    return {
        "p_aux_err_m": float(np.linalg.norm(final.T_base_aux[:3, 3] - actual.T_base_aux[:3, 3])),
        "p_aux_err_m_initial": float(np.linalg.norm(nominal.T_base_aux[:3, 3] - actual.T_base_aux[:3, 3])),
        "dq_err_deg": dict(zip(robot.joint_names, dq_err.tolist(), strict=True)),
        "dq_err_deg_max": float(dq_err.max()),
        "dq_true_deg": dict(zip(robot.joint_names, np.rad2deg(actual.dq).tolist(), strict=True)),
        "stored_frame_indices": [f.index for f in stored],
        "report": report,
        "log": lines,
        "render_s": render_s,
    }


def evaluate(
    seed: int = 0,
    icp_frames: int = 8,
    icp_trials: int = 5,
    icp_offset_m: float = 0.10,
    icp_offset_deg: float = 5.0,
    keypoint_frames: int = 30,
    noise_px: float = 2.0,
    lam: float = 0.2,
    noise_draws: int = 1,
    log=print,
    rig: Rig | None = None,
    dataset: Path | None = None,
    cameras_file: Path | None = None,
    ray: str | None = None,
    progress: bool = True,
) -> dict:
    """The suite's metrics: the ICP guesses and the keypoint noise draws are units (in-process, or Ray tasks on the
    cluster at `ray`), the ICP's before the draws', since every draw solves with the cameras the ICP from the
    reported extrinsics leaves. A failed unit is named in "failed"; without that ICP or any draw there are no
    figures."""
    from workbench.sim.source import default_rig

    rig = rig or default_rig()
    params = rig_icp_params(rig)
    failed = []
    icp_units = [
        Unit(("icp guess", k), seed, icp_unit, (rig, seed, icp_frames, params, k, icp_offset_m, icp_offset_deg))
        for k in range(icp_trials if cameras_file is None else 0)
    ]
    if cameras_file is None:
        icp_units.append(
            Unit(
                ("icp reported", 0), seed, icp_unit, (rig, seed, icp_frames, params, None, icp_offset_m, icp_offset_deg)
            )
        )
    icp_results, icp_failed = run_units(icp_units, ray, "calibration ICP", progress)
    failed += icp_failed
    render_s = sum(r["render_s"] for r in icp_results.values())
    trials = [icp_results[u.key]["per_camera"] for u in icp_units if u.key in icp_results and u.key[0] == "icp guess"]
    if cameras_file is None:
        if ("icp reported", 0) not in icp_results:
            raise RuntimeError(
                f"eval calibration: the ICP from the reported extrinsics failed: {failure_lines(failed)}"
            )
        cameras = icp_results[("icp reported", 0)]["cameras"]
        from_reported = icp_results[("icp reported", 0)]["per_camera"]
        started_from = f"{icp_trials} guesses off by {icp_offset_m * 100:.0f} cm / {icp_offset_deg:.0f} deg"
        started_from = started_from if icp_trials else "from the reported extrinsics"
    else:
        frames, _ = _static_frames(rig, seed, 1)
        truth = {c.name: t.T_aux_cam for c, t in zip(frames[0].cameras, frames[0].truth.cameras, strict=True)}
        cameras = read_cameras_file(cameras_file)
        from_reported = {
            name: dict(zip(("trans_err_m", "rot_err_deg"), pose_error(T, truth[name]), strict=True), time_s=0.0)
            for name, T in cameras.T_aux_cams.items()
            if name != cameras.fixed
        }
        started_from = f"the cameras file {cameras_file}"
    icp = icp_summary(trials, from_reported)
    log(
        f"ICP: {started_from} -> worst "
        f"{icp['trans_err_m'] * 1e3:.1f} mm / {icp['rot_err_deg']:.3f} deg, {icp['time_s_max']:.2f} s max"
    )

    given = None if dataset is None else read_keypoints(dataset)
    noise_draws = 1 if dataset is not None else noise_draws
    keypoint_units = [
        Unit(("keypoints", d), seed, keypoint_unit, (rig, seed, keypoint_frames, noise_px, lam, cameras, d, given))
        for d in range(noise_draws)
    ]
    solved, keypoints_failed = run_units(keypoint_units, ray, "calibration keypoint draws", progress)
    failed += keypoints_failed
    if not solved:
        raise RuntimeError(f"eval calibration: every keypoint draw failed: {failure_lines(failed)}")
    draws = list(solved.values())  # key order
    render_s += sum(d["render_s"] for d in draws)
    first = draws[0]
    for line in first["log"]:
        log(line)
    report = first["report"]
    keypoint_metrics = {
        **{k: first[k] for k in ("p_aux_err_m", "p_aux_err_m_initial", "dq_err_deg_max", "dq_err_deg", "dq_true_deg")},
        "within_1cm_0.3deg": first["p_aux_err_m"] <= 0.01 and first["dq_err_deg_max"] <= 0.3,
        "dataset": None if dataset is None else str(dataset),
        "stored_frames": len(first["stored_frame_indices"]) if dataset is None else len({k.sample for k in given}),
        "stored_frame_indices": first["stored_frame_indices"],
        "noise_px": noise_px if dataset is None else None,
        "lambda": lam,
        **report,
    }
    for step in ("step1", "step2", "step3"):
        keypoint_metrics[step].pop("loss_history")
    # The click noise decides how close a single dataset comes: the same frames clicked again with fresh noise.
    within = [d["p_aux_err_m"] <= 0.01 and d["dq_err_deg_max"] <= 0.3 for d in draws]
    keypoint_metrics["noise_draws"] = (
        None
        if dataset is not None
        else {
            "draws": len(draws),
            "within_1cm_0.3deg_pct": 100.0 * float(np.mean(within)),
            "p_aux_err_m_max": max(d["p_aux_err_m"] for d in draws),
            "p_aux_err_m_median": float(np.median([d["p_aux_err_m"] for d in draws])),
            "dq_err_deg_max_max": max(d["dq_err_deg_max"] for d in draws),
            "dq_err_deg_max_median": float(np.median([d["dq_err_deg_max"] for d in draws])),
            "reprojection_rms_px_median": float(np.median([d["report"]["reprojection_rms_px"] for d in draws])),
        }
    )
    over = (
        f"{report['keypoints']} keypoints of {dataset}"
        if dataset is not None
        else f"{report['keypoints']} keypoints on {keypoint_metrics['stored_frames']} frames"
    )
    log(
        f"keypoints: {over}: p_aux error {keypoint_metrics['p_aux_err_m'] * 1e3:.1f} mm, worst dq error "
        f"{keypoint_metrics['dq_err_deg_max']:.3f} deg, reprojection RMS {report['reprojection_rms_px']:.2f} px"
        + (
            ""
            if dataset is not None
            else f"; over {len(draws)} noise draws "
            f"{keypoint_metrics['noise_draws']['within_1cm_0.3deg_pct']:.0f} % within 1 cm and 0.3 deg"
        )
    )
    for line in failure_lines(failed):
        log(line)
    return {
        "icp": icp,
        "keypoints": keypoint_metrics,
        "reprojection_rms_px": report["reprojection_rms_px"],
        "render_s": render_s,
        "failed": [f.report() for f in failed],
    }


def icp_summary(trials: list[dict], from_reported: dict) -> dict:
    """The ICP figures: the worst and mean errors over every perturbed guess's cameras (`trials`), or over the run
    from the reported extrinsics where there were no guesses (`--icp-trials 0`)."""
    flat = [c for t in trials for c in t.values()] or list(from_reported.values())
    return {
        "trans_err_m": max(c["trans_err_m"] for c in flat),
        "rot_err_deg": max(c["rot_err_deg"] for c in flat),
        "trans_err_m_mean": float(np.mean([c["trans_err_m"] for c in flat])),
        "rot_err_deg_mean": float(np.mean([c["rot_err_deg"] for c in flat])),
        "time_s_max": max(c["time_s"] for c in flat),
        "trials": trials,
        "from_reported": from_reported,
    }


def eval_calibration(
    seed: int = 0,
    icp_frames: int = 8,
    icp_trials: int = 5,
    keypoint_frames: int = 30,
    noise_px: float = 2.0,
    noise_draws: int = 10,
    rig: Path | None = None,
    dataset: Path | None = None,
    cameras: Path | None = None,
    json: Path | None = None,
    progress: bool = True,
    ray: str | None = None,
) -> int:
    """Calibration on the simulator's perturbed rig: ICP extrinsics, aux position and joint offsets vs. the truth.

    Args:
        seed: simulator seed of the calibration scenario.
        icp_frames: frames of the static scene whose median depth ICP registers.
        icp_trials: initial guesses, each off the true extrinsics by 10 cm and 5 deg in random directions.
        keypoint_frames: stored frames the keypoint dataset is clicked on.
        noise_px: click noise [px], standard deviation per image axis.
        noise_draws: datasets clicked on the same frames with fresh noise; the first gives the headline figures,
            all of them the share within 1 cm and 0.3 deg.
        rig: the simulated site's rig file; default: the lab.
        dataset: score this keypoint dataset (clicked in the app on the scenario's captures with this seed, or
            made by `calibrate keypoint-dataset`) instead of generated ones; --keypoint-frames, --noise-px and
            --noise-draws then do not apply.
        cameras: solve with this cameras file (from `calibrate icp`), scored as it is, instead of running ICP.
        json: write the report here too.
        progress: show progress bars (over the ICP guesses, over the noise draws).
        ray: run each ICP guess and each noise draw as a Ray task on the cluster at this address ("local": one
            started for the run); default: in-process, no Ray (workbench/eval/distributed.py).
    """
    from workbench.eval.report import print_metrics, write_report

    t0 = time.perf_counter()
    site = resolve_rig(rig)
    metrics = evaluate(
        seed,
        icp_frames,
        icp_trials,
        keypoint_frames=keypoint_frames,
        noise_px=noise_px,
        noise_draws=noise_draws,
        rig=site,
        dataset=dataset,
        cameras_file=cameras,
        ray=ray,
        progress=progress,
    )
    config = {
        "scenario": "calibration",
        "rig": site.name,
        "seed": seed,
        "icp_frames": icp_frames,
        "icp_trials": icp_trials,
        "icp_offset": {"m": 0.10, "deg": 5.0},
        "keypoint_frames": keypoint_frames,
        "noise_px": noise_px,
        "noise_draws": noise_draws,
        "dataset": None if dataset is None else str(dataset),
        "cameras": None if cameras is None else str(cameras),
        "icp_params": to_dict(rig_icp_params(site)),
    }
    wall = time.perf_counter() - t0
    write_report(json, "calibration", metrics, config, wall)
    summary = {k: v for k, v in metrics.items() if k != "icp"}
    summary["keypoints"] = {k: v for k, v in metrics["keypoints"].items() if k != "residuals_px"}
    summary["icp"] = {k: v for k, v in metrics["icp"].items() if k not in ("trials",)}
    print_metrics(summary)
    print(f"wall time: {wall:.1f} s")
    return 1 if metrics["failed"] else 0
