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
from pathlib import Path

import numpy as np

from pipeline.calibration import CameraCalibration, KeypointModel, perturb, pose_error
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
from workbench.pipelines import resolve_rig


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
) -> dict:
    from workbench.sim.source import SimSource, default_rig

    rig = rig or default_rig()

    rng = np.random.default_rng(seed)
    params = rig_icp_params(rig)
    t0 = time.perf_counter()
    static = SimSource(static_scenario("calibration"), icp_frames if cameras_file is None else 1, seed, rig)
    frames = list(static)
    render_s = time.perf_counter() - t0
    reported = cameras_from_frame(frames[0])
    truth = {c.name: t.T_aux_cam for c, t in zip(frames[0].cameras, frames[0].truth.cameras, strict=True)}
    fixed = reported.fixed

    def icp_errors(initial: CameraCalibration) -> tuple[CameraCalibration, dict]:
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
        return cameras, per_camera

    trials = []
    for _ in range(icp_trials if cameras_file is None else 0):
        guesses = {n: (truth[n] if n == fixed else perturb(truth[n], icp_offset_m, icp_offset_deg, rng)) for n in truth}
        _, per_camera = icp_errors(CameraCalibration(fixed, guesses, reported.K))
        trials.append(per_camera)
    if cameras_file is None:
        cameras, from_reported = icp_errors(reported)
        started_from = f"{icp_trials} guesses off by {icp_offset_m * 100:.0f} cm / {icp_offset_deg:.0f} deg"
        started_from = started_from if icp_trials else "from the reported extrinsics"
    else:
        cameras = read_cameras_file(cameras_file)
        from_reported = {
            name: dict(zip(("trans_err_m", "rot_err_deg"), pose_error(T, truth[name]), strict=True), time_s=0.0)
            for name, T in cameras.T_aux_cams.items()
            if name != fixed
        }
        started_from = f"the cameras file {cameras_file}"
    icp = icp_summary(trials, from_reported)
    log(
        f"ICP: {started_from} -> worst "
        f"{icp['trans_err_m'] * 1e3:.1f} mm / {icp['rot_err_deg']:.3f} deg, {icp['time_s_max']:.2f} s max"
    )

    t0 = time.perf_counter()
    source = SimSource("calibration", max(keypoint_frames, 84), seed, rig)
    robot = source.robot
    model = KeypointModel.from_robot(robot)
    if dataset is None:
        stored = [source.frame(int(i)) for i in select_keypoint_frames(source, model, keypoint_frames)]
    else:
        stored, given = [], read_keypoints(dataset)
        noise_draws = 1
    render_s += time.perf_counter() - t0
    actual = source.rig_truth
    nominal = rig.robot_calibration()

    def solve(draw: int) -> tuple[dict, dict]:
        if dataset is None:
            keypoints = keypoints_from_frames(stored, robot, model, noise_px, np.random.default_rng([seed, draw]))
        else:
            keypoints = given
        quiet = log if draw == 0 else (lambda line: None)
        final, report = solve_keypoints(robot, model, keypoints, cameras, nominal, lam, log=quiet)
        dq_err = np.rad2deg(np.abs(np.asarray(final.joint_offsets) - actual.dq))
        p_err = float(np.linalg.norm(final.T_base_aux[:3, 3] - actual.T_base_aux[:3, 3]))
        return {"p_aux_err_m": p_err, "dq_err_deg": dq_err.tolist(), "dq_err_deg_max": float(dq_err.max())}, report

    draws = [solve(d) for d in range(noise_draws)]
    first, report = draws[0]
    keypoint_metrics = {
        "p_aux_err_m": first["p_aux_err_m"],
        "p_aux_err_m_initial": float(np.linalg.norm(nominal.T_base_aux[:3, 3] - actual.T_base_aux[:3, 3])),
        "dq_err_deg_max": first["dq_err_deg_max"],
        "dq_err_deg": dict(zip(robot.joint_names, first["dq_err_deg"], strict=True)),
        "dq_true_deg": dict(zip(robot.joint_names, np.rad2deg(actual.dq).tolist(), strict=True)),
        "within_1cm_0.3deg": first["p_aux_err_m"] <= 0.01 and first["dq_err_deg_max"] <= 0.3,
        "dataset": None if dataset is None else str(dataset),
        "stored_frames": len(stored) if dataset is None else len({k.sample for k in given}),
        "stored_frame_indices": [f.index for f in stored],
        "noise_px": noise_px if dataset is None else None,
        "lambda": lam,
        **report,
    }
    for step in ("step1", "step2", "step3"):
        keypoint_metrics[step].pop("loss_history")
    # The click noise decides how close a single dataset comes: the same frames clicked again with fresh noise.
    within = [d["p_aux_err_m"] <= 0.01 and d["dq_err_deg_max"] <= 0.3 for d, _ in draws]
    keypoint_metrics["noise_draws"] = (
        None
        if dataset is not None
        else {
            "draws": noise_draws,
            "within_1cm_0.3deg_pct": 100.0 * float(np.mean(within)),
            "p_aux_err_m_max": max(d["p_aux_err_m"] for d, _ in draws),
            "p_aux_err_m_median": float(np.median([d["p_aux_err_m"] for d, _ in draws])),
            "dq_err_deg_max_max": max(d["dq_err_deg_max"] for d, _ in draws),
            "dq_err_deg_max_median": float(np.median([d["dq_err_deg_max"] for d, _ in draws])),
            "reprojection_rms_px_median": float(np.median([r["reprojection_rms_px"] for _, r in draws])),
        }
    )
    over = (
        f"{report['keypoints']} keypoints of {dataset}"
        if dataset is not None
        else f"{report['keypoints']} keypoints on {len(stored)} frames"
    )
    log(
        f"keypoints: {over}: p_aux error {keypoint_metrics['p_aux_err_m'] * 1e3:.1f} mm, worst dq error "
        f"{keypoint_metrics['dq_err_deg_max']:.3f} deg, reprojection RMS {report['reprojection_rms_px']:.2f} px"
        + (
            ""
            if dataset is not None
            else f"; over {noise_draws} noise draws "
            f"{keypoint_metrics['noise_draws']['within_1cm_0.3deg_pct']:.0f} % within 1 cm and 0.3 deg"
        )
    )
    return {
        "icp": icp,
        "keypoints": keypoint_metrics,
        "reprojection_rms_px": report["reprojection_rms_px"],
        "render_s": render_s,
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
    return 0
