"""`workbench calibrate icp | keypoints | keypoint-dataset` and `workbench gui`: the offline system calibration on the
simulator (or recorded frames), and the viser app.

The simulator's `calibration` scenario perturbs the rig: its frames report the nominal (wrong) camera extrinsics,
aux position and zero joint offsets, while their truth holds the real ones. ICP wants a static scene, so it uses the
same rig with the hammer parked (`static_scenario`: same seed, same rig, rocks and lighting).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from itertools import islice
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from pipeline.calibration import (
    CameraCalibration,
    IcpParams,
    Keypoint,
    KeypointModel,
    calibrate_cameras,
    calibrate_joint_offsets,
    calibrate_p_aux,
    keypoint_arrays,
    keypoints_from_csv,
    keypoints_to_csv,
    load_camera_calibration,
    median_depth,
    refine_jointly,
    reprojection_errors,
    rms,
    standard_errors_text,
    worst_keypoints,
)
from pipeline.config import ConfigError, RobotCalibration, load_robot_calibration
from pipeline.frames import Frame
from pipeline.geometry import invert, project
from pipeline.rig import Rig
from pipeline.robot import Robot
from workbench.files import write_bytes_atomic, write_yaml_atomic
from workbench.pipelines import resolve_rig
from workbench.sources import SourceArgs

REPO_ROOT = Path(__file__).resolve().parent.parent
CALIBRATION_DIR = REPO_ROOT / "recordings" / "calibration"
KEYPOINT_NOISE_PX = 2.0  # standard deviation of a click, per image axis
OCCLUSION_TOLERANCE_M = 0.05  # a keypoint whose pixel sees a surface nearer than this in front of it is hidden


def static_scenario(name: str = "calibration"):
    """The scenario `name` with the hammer parked (a static scene for ICP); same seed, same rig and rocks."""
    from workbench.sim.scenarios import parse_scenario

    scenario = parse_scenario(name)
    return dataclasses.replace(scenario, name=f"{scenario.name}-static", motion="parked")


def select_keypoint_frames(source, model: KeypointModel, n: int, cycle: int = 84) -> np.ndarray:
    """The `n` frames of one pass of the simulator's motion an engineer would store: those where the chisel tip
    (the keypoint step 2 weights most) is seen, then those with the most keypoints seen, in time order.

    Visibility is cheap here: a ray from each camera to each keypoint against the posed robot alone."""
    from pipeline.o3d import o3d

    robot, rig = source.robot, source.rig_truth
    candidates = np.arange(min(cycle, len(source)))
    tips, total = np.zeros(len(candidates)), np.zeros(len(candidates))
    for i in candidates:
        q = source.q_true[i]
        scene = o3d.t.geometry.RaycastingScene()
        for mesh in source.poser.meshes(q):
            scene.add_triangles(
                o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32))
            )
        T_links = robot.fk(q)
        for cam in source.cameras:
            T_base_cam = rig.T_base_aux @ rig.T_aux_cams_true[cam.name]
            for j in range(len(model.names)):
                side = model.facing_side(robot, j, q, np.zeros(4), T_base_cam[:3, 3])
                T = T_links[model.link_index[j]]
                p = T[:3, :3] @ model.offset(j, side) + T[:3, 3]
                uv, z = project(cam.K, invert(T_base_cam), p[None])
                ray = p - T_base_cam[:3, 3]
                dist = float(np.linalg.norm(ray))
                rays = o3d.core.Tensor(np.r_[T_base_cam[:3, 3], ray / dist].astype(np.float32)[None])
                hit = float(scene.cast_rays(rays)["t_hit"].numpy()[0])
                seen = z[0] > 0 and 0 <= uv[0, 0] < cam.width and 0 <= uv[0, 1] < cam.height
                if seen and hit > dist - OCCLUSION_TOLERANCE_M:
                    total[i] += 1
                    tips[i] += j == len(model.names) - 1
    order = np.lexsort((candidates, -total, -tips))  # tip seen first, then most keypoints, then earliest
    return np.sort(candidates[order[:n]])


def keypoints_from_frames(
    frames: Sequence[Frame],
    robot: Robot,
    model: KeypointModel,
    noise_px: float = KEYPOINT_NOISE_PX,
    rng: np.random.Generator | None = None,
    occlusion_tolerance_m: float | None = OCCLUSION_TOLERANCE_M,
) -> list[Keypoint]:
    """What an engineer clicking the simulator's frames would store: every fixed frame's keypoint (on the arm's side
    facing the camera, the tip without offset) at its true pixel plus Gaussian click noise, where it is in the image
    and not hidden (checked against the true depth, `occlusion_tolerance_m`; None skips the check), with the
    frame's measured q. `sample` is the frame's position in `frames`. Needs simulated frames (their truth)."""
    rng = rng or np.random.default_rng(0)
    out = []
    for sample, frame in enumerate(frames):
        truth = frame.truth
        if truth is None:
            raise ValueError(f"frame {frame.index}: keypoints can only be generated from simulated frames (truth)")
        T_links = robot.fk(truth.q_true)  # the nominal model at q_true is the real machine
        for cam, cam_truth in zip(frame.cameras, truth.cameras, strict=True):
            T_base_cam = truth.T_base_aux @ cam_truth.T_aux_cam
            h, w = cam.shape
            for j, name in enumerate(model.names):
                side = model.facing_side(robot, j, truth.q_true, np.zeros(4), T_base_cam[:3, 3])
                T = T_links[model.link_index[j]]
                p_base = T[:3, :3] @ model.offset(j, side) + T[:3, 3]
                uv, z = project(cam.K, invert(T_base_cam), p_base[None])
                u, v = uv[0]
                if not (z[0] > 0 and -0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
                    continue
                if occlusion_tolerance_m is not None:
                    seen = cam_truth.depth_ideal_m[round(v), round(u)]
                    if np.isfinite(seen) and seen < z[0] - occlusion_tolerance_m:
                        continue
                du, dv = rng.normal(0.0, noise_px, 2)
                q = tuple(float(x) for x in frame.q)
                out.append(Keypoint(cam.name, sample, name, side, float(u + du), float(v + dv), q))  # type: ignore[arg-type]
    return out


def read_keypoints(path: Path) -> list[Keypoint]:
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror})") from e
    return keypoints_from_csv(text, str(path))


def write_keypoints(path: Path, keypoints: Sequence[Keypoint]) -> None:
    write_bytes_atomic(path, keypoints_to_csv(keypoints).encode())


def read_cameras_file(path: Path) -> CameraCalibration:
    """The cameras file `calibrate icp` writes; a missing one names the command that makes it."""
    if not Path(path).exists():
        raise ConfigError(
            f"{path}: no cameras file; make it with `./wb calibrate icp --out {path}` (ICP on a static scene; "
            "the app's Run ICP does the same), or give the one you have"
        )
    return load_camera_calibration(path)


def write_camera_calibration(path: Path, calibration: CameraCalibration) -> None:
    write_yaml_atomic(path, calibration)


def cameras_from_frame(frame: Frame) -> CameraCalibration:
    """The extrinsics and intrinsics a frame reports (the first camera fixed): where calibration starts from."""
    return CameraCalibration(
        frame.cameras[0].name, {c.name: c.T_aux_cam for c in frame.cameras}, {c.name: c.K for c in frame.cameras}
    )


def rig_icp_params(rig: Rig, params: IcpParams | None = None) -> IcpParams:
    """`params` (default: the defaults) with their crop box, where they give none, around the rig's grate."""
    T_aux_grizzly = invert(np.asarray(rig.T_base_aux, np.float64)) @ rig.grate.T_base_grizzly
    return (params or IcpParams()).around_grate(T_aux_grizzly, rig.grate.size_m)


def icp_from_frames(
    frames: Iterable[Frame], initial: CameraCalibration, params: IcpParams
) -> tuple[CameraCalibration, dict]:
    """ICP on the per-pixel median depth of a static scene's frames, from `initial` (fixed camera and guesses)."""
    frames = list(frames)
    names = [c.name for c in frames[0].cameras]
    depths = {n: median_depth([f.cameras[i].depth_m for f in frames]) for i, n in enumerate(names)}
    K = {c.name: c.K for c in frames[0].cameras}
    return calibrate_cameras(depths, K, initial.fixed, initial.T_aux_cams[initial.fixed], initial.T_aux_cams, params)


def solve_keypoints(
    robot: Robot,
    model: KeypointModel,
    keypoints: Sequence[Keypoint],
    cameras: CameraCalibration,
    initial: RobotCalibration,
    lam: float = 0.2,
    log=print,
) -> tuple[RobotCalibration, dict]:
    """Steps 1, 2 and 3 from `initial`; (the calibration, a report of each step's convergence, observability and
    standard errors, and the final per-keypoint residuals). A step that cannot run raises Underdetermined."""
    data = keypoint_arrays(keypoints, model, cameras)
    _, err0 = reprojection_errors(robot, data, initial)
    step1_cal, s1 = calibrate_p_aux(robot, model, data, initial)
    log(f"step 1 (p_aux from {int((data.frame == 0).sum())} {model.names[0]} keypoints, dq = 0): {_solve_line(s1)}")
    step2_cal, s2 = calibrate_joint_offsets(robot, model, data, step1_cal, lam)
    log(f"step 2 (dq from {len(data.q)} keypoints, lambda {lam}): {_solve_line(s2)}")
    final, s3 = refine_jointly(robot, model, data, step2_cal)
    log(f"step 3 (p_aux and dq together, every keypoint weighted 1): {_solve_line(s3)}")
    log(f"  {standard_errors_text(s3)}")
    _, err = reprojection_errors(robot, data, final)
    report = {
        "keypoints": len(data.q),
        "reprojection_rms_px_initial": rms(err0),
        "reprojection_rms_px": rms(err),
        "residuals_px": [
            {"camera": k.camera, "sample": k.sample, "frame": k.frame, "residual_px": float(e)}
            for k, e in zip(keypoints, err, strict=True)
        ],
    }
    for name, s in (("step1", s1), ("step2", s2), ("step3", s3)):
        seen = s.observability
        report[name] = {
            "time_s": s.time_s,
            "iterations": s.iterations,
            "converged": s.converged,
            "loss_initial": s.loss_history[0],
            "loss_final": s.loss_history[-1],
            "loss_history": s.loss_history,
            "gradient_norm": s.gradient_norm,
            "equations": seen.equations,
            "rank": seen.rank,
            "condition": seen.condition,
            "residual_sigma_px": s.residual_sigma,
            "standard_errors_m_rad": dict(zip(seen.unknowns, np.asarray(s.standard_errors).tolist(), strict=True))
            if s.standard_errors is not None
            else None,
        }
    return final, report


def _solve_line(s) -> str:
    seen = s.observability
    return (
        f"loss {s.loss_history[0]:.1f} -> {s.loss_history[-1]:.1f} px^2 in {s.iterations} iterations, "
        f"{s.time_s:.2f} s, converged {s.converged}; {seen.equations} equations, {len(seen.unknowns)} unknowns, "
        f"condition number {seen.condition:.1f}"
    )


# ---------------------------------------------------------------------------------------------------------------
# Commands


def calibrate_icp(
    source: Annotated[SourceArgs, tyro.conf.OmitArgPrefixes] = SourceArgs(scenario="calibration", frames=8),
    rig: Path | None = None,
    initial: Path | None = None,
    out: Path = CALIBRATION_DIR / "cameras.yaml",
) -> int:
    """Camera extrinsics by point-to-point ICP of each camera's cloud to the fixed camera's (paper, "ICP calibration").

    The scene must be static: the per-pixel median depth of the frames is registered. The fixed camera's pose in
    the aux frame is the inspected one; the other cameras start from their reported (or given) poses.

    Args:
        source: frames of a static scene (--frames: how many; their median depth is registered, fewer: noisier). A
            simulator scenario's hammer is parked for ICP (calibration: the perturbed rig of `workbench run
            --scenario calibration` with the same seed); a recording or a bag gives its first frames.
        rig: the site's rig file (its cameras; a bag's joint names are its machine's); default: the simulated lab.
        initial: a cameras file to start from: its `fixed` camera and pose (set by inspection) and the others'
            initial guesses; default: what the frames report, the first camera fixed.
        out: cameras file to write (load it in runs with the cameras calibration option).
    """
    run_icp(source, resolve_rig(rig), initial, out)
    return 0


def run_icp(source: SourceArgs, site: Rig, initial: Path | None, out: Path, log=print) -> CameraCalibration:
    """`calibrate icp`'s work: ICP on the source's first frames (a simulator scenario parked), the cameras file
    written to `out`; the app's Run ICP calls it too."""
    frames = source.frames
    if source.replay is None and source.bag is None:
        source = dataclasses.replace(source, scenario=static_scenario(source.scenario))
    opened = source.open(site)
    loaded = list(islice(iter(opened), frames))
    start = load_camera_calibration(initial) if initial else cameras_from_frame(loaded[0])
    cameras, results = icp_from_frames(loaded, start, rig_icp_params(site))
    log(f"source: {opened.name}, {len(loaded)} frames (median depth), fixed camera {start.fixed!r}")
    for name, r in results.items():
        moved = np.linalg.norm(r.T_aux_cam[:3, 3] - start.T_aux_cams[name][:3, 3])
        log(
            f"{name}: fitness {r.fitness:.3f}, inlier RMS {r.inlier_rmse_m * 1e3:.1f} mm, moved {moved * 1e3:.1f} mm "
            f"from the initial guess, {r.time_s:.2f} s"
        )
    write_camera_calibration(out, cameras)
    log(f"wrote {out}")
    return cameras


def calibrate_keypoint_dataset(
    scenario: str = "calibration",
    seed: int = 0,
    frames: int = 30,
    noise_px: float = KEYPOINT_NOISE_PX,
    out: Path = CALIBRATION_DIR / "keypoints.csv",
    captures: Path | None = None,
    rig: Path | None = None,
) -> int:
    """Make the keypoint dataset an engineer would click on the simulator's frames (true pixels + click noise).

    Args:
        scenario: simulator scenario (calibration: perturbed joint offsets, aux position and extrinsics).
        seed: simulator seed.
        frames: stored frames (spread over the arm's motion) the keypoints are clicked on.
        noise_px: standard deviation of a click [px], per image axis.
        out: keypoint dataset file (CSV, documented in its header) to write.
        captures: also save the stored frames as a recording folder here (for `workbench gui --captures`).
        rig: the simulated site's rig file; default: the lab.
    """
    from workbench.sim.source import SimSource

    t0 = time.perf_counter()
    source = SimSource(scenario, max(frames, 84), seed, resolve_rig(rig))
    model = KeypointModel.from_robot(source.robot)
    stored = [source.frame(int(i)) for i in select_keypoint_frames(source, model, frames)]
    keypoints = keypoints_from_frames(stored, source.robot, model, noise_px, np.random.default_rng(seed))
    write_keypoints(out, keypoints)
    if captures is not None:
        from workbench.sources.recording import RecordingWriter

        writer = RecordingWriter(captures, {"source": source.name, "camera_names": [c.name for c in source.cameras]})
        for frame in stored:
            writer.write(frame)
    per_frame = {n: sum(k.frame == n for k in keypoints) for n in model.names}
    print(f"source: {source.name}, {len(stored)} stored frames, {time.perf_counter() - t0:.1f} s")
    print(f"{len(keypoints)} keypoints ({', '.join(f'{n}: {c}' for n, c in per_frame.items())}), noise {noise_px} px")
    print(f"wrote {out}" + (f" and the frames to {captures}" if captures else ""))
    return 0


def calibrate_keypoints(
    dataset: tyro.conf.Positional[Path],
    cameras: Path = CALIBRATION_DIR / "cameras.yaml",
    rig: Path | None = None,
    calibration: Path | None = None,
    lam: float = 0.2,
    out: Path = CALIBRATION_DIR / "robot.yaml",
) -> int:
    """Aux position and joint zero offsets by reprojection-error minimisation (the paper's two steps, L_aux and
    L_offsets, then both refined together).

    Args:
        dataset: keypoint dataset file (CSV: camera, sample, frame, side, u_px, v_px, q0..q3).
        cameras: cameras file (from `workbench calibrate icp`): extrinsics and intrinsics.
        rig: the site's rig file (its machine); default: the simulated lab.
        calibration: robot calibration to start from (its aux rotation is kept); default: the rig's.
        lam: weight lambda of the joint frames against the tip in step 2 (paper: 0.2).
        out: robot calibration file to write (T_base_aux, joint_offsets), as `workbench run --calibration` loads.
    """
    try:
        site = resolve_rig(rig)
        robot = Robot.from_machine(site.machine_description())
        keypoints = read_keypoints(dataset)
        camera_calibration = read_cameras_file(cameras)
        initial = load_robot_calibration(calibration) if calibration else site.robot_calibration()
        model = KeypointModel.from_robot(robot)
        final, report = solve_keypoints(robot, model, keypoints, camera_calibration, initial, lam)
    except (ConfigError, ValueError) as e:
        print(f"calibrate keypoints: {e}", file=sys.stderr)
        return 2
    print(f"reprojection RMS: {report['reprojection_rms_px_initial']:.2f} px -> {report['reprojection_rms_px']:.2f} px")
    print(f"p_aux: {np.round(final.T_base_aux[:3, 3], 4).tolist()} m")
    print(f"joint offsets: {np.round(np.rad2deg(final.joint_offsets), 3).tolist()} deg")
    err = np.array([r["residual_px"] for r in report["residuals_px"]])
    print("largest residuals (camera, capture, frame):")
    for k, e, suspect in worst_keypoints(keypoints, err, 5):
        print(f"  {k.camera} {k.sample} {k.frame}: {e:.2f} px" + ("  <- check this click" if suspect else ""))
    write_yaml_atomic(out, final)
    print(f"wrote {out}")
    return 0


# ---------------------------------------------------------------------------------------------------------------
# The viser app


def captures_from_frames(frames: Iterable[Frame]):
    """Stored captures (images and measured q) for the Keypoints tab."""
    from calibration_gui import Capture

    return [Capture(f.q.copy(), {c.name: c.rgb for c in f.cameras}) for f in frames]


def start_gui(
    robot: Robot,
    urdf_path: Path | None,
    cameras: CameraCalibration,
    calibration: RobotCalibration,
    store,
    captures: Sequence = (),
    keypoints: Sequence[Keypoint] = (),
    dataset: Path | None = None,
    results: Path | None = None,
    params: Path | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    cameras_missing: str | None = None,
    run_icp: Callable[[], CameraCalibration] | None = None,
):
    """Start the viser app on host:port with what it drives; saves go through the workbench's atomic writer.
    `cameras_missing` says why `cameras` are only those the frames report (the steps then refuse to run) and
    `run_icp` makes the cameras file (the Run ICP button).

    `store` is a `calibration_gui.ParamStore`: pass `store.get` to `run_loop` as its params and `app.observe` as
    an observer, and the Tuning and ROI tabs change the running pipeline from its next frame on."""
    import calibration_gui

    session = calibration_gui.KeypointSession(
        robot, KeypointModel.from_robot(robot), cameras, calibration, list(captures), keypoints,
        cameras_missing=cameras_missing,
    )  # fmt: skip
    files = calibration_gui.AppFiles(dataset, results, params, write_bytes_atomic, run_icp)
    return calibration_gui.start(session, store, files, urdf_path, host, port)


def calibrated_frames(frames: Iterable[Frame], cameras: CameraCalibration) -> Iterable[Frame]:
    """The frames with the cameras file's extrinsics in place of those the source reports."""
    from pipeline.calibration import apply_camera_calibration

    for frame in frames:
        yield apply_camera_calibration(frame, cameras)


def start_gui_for_run(
    source,
    robot: Robot,
    urdf_path: Path | None,
    calibration: RobotCalibration,
    store,
    params: Path | None = None,
    cameras: Path | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
):
    """The app beside a live run (`workbench run --serve`): ROI and Tuning act on the running pipeline, the scene
    shows the robot and the fused cloud; the image plane shows the newest live images (no stored captures)."""
    camera_calibration = load_camera_calibration(cameras) if cameras else cameras_from_frame(next(iter(source)))
    return start_gui(robot, urdf_path, camera_calibration, calibration, store, params=params, host=host, port=port)


def gui(
    captures: Path | None = None,
    dataset: Path = CALIBRATION_DIR / "keypoints.csv",
    cameras: Path = CALIBRATION_DIR / "cameras.yaml",
    calibration: Path | None = None,
    results: Path = CALIBRATION_DIR / "robot.yaml",
    params: Path = CALIBRATION_DIR / "params.yaml",
    rig: Path | None = None,
    live: bool = True,
    scenario: str = "calibration",
    seed: int = 0,
    frames: int = 100_000,
    host: str = "127.0.0.1",
    port: int = 8080,
) -> int:
    """The calibration and tuning web app (viser): keypoint clicking, ROI editing, live parameter sliders.

    Args:
        captures: a recording folder of stored captures to click keypoints on (`workbench calibrate
            keypoint-dataset --captures DIR` writes one); default: the calibration scenario's 30 stored frames.
        dataset: keypoint dataset file: loaded if it exists, written by "Save dataset".
        cameras: cameras file (from `workbench calibrate icp`, or the app's Run ICP, which writes it), as
            `calibrate keypoints` reads it; until it exists the app draws with the extrinsics the frames report.
        calibration: robot calibration to start from; default: the rig's.
        results: robot calibration file "Save results" writes and "Load results" reads.
        params: pipeline parameters file: loaded if it exists, written by "Save parameters file".
        rig: the site's rig file (its machine, cameras and calibration); default: the simulated lab.
        live: also run the pipeline on the simulator, so the scene shows the robot and the fused cloud and the
            Tuning tab acts on a running pipeline.
        scenario: simulator scenario of the live pipeline.
        seed: simulator seed (of the live pipeline and of the default captures).
        frames: frames the live pipeline runs for.
        host: address to serve on (127.0.0.1: this machine only). Another one serves the app through a token
            proxy: open the URL it prints, which carries the token; a request without it is refused.
        port: port to serve on; taken: an error (0 picks a free one).
    """
    import signal

    from calibration_gui import ParamStore
    from pipeline.config import PipelineParams, load_params
    from workbench.sim.source import SimSource

    site = resolve_rig(rig)
    desc = site.machine_description()
    robot = Robot.from_machine(desc)
    if captures is not None:
        from workbench.sources.recording import RecordingSource

        stored = list(RecordingSource(captures))
    else:
        print("rendering the calibration scenario's stored frames ...", flush=True)
        source = SimSource("calibration", 84, seed, site)
        picks = select_keypoint_frames(source, KeypointModel.from_robot(robot), 30)
        stored = [source.frame(int(i)) for i in picks]
    try:
        camera_calibration, cameras_missing = read_cameras_file(cameras), None
    except ConfigError as e:
        camera_calibration, cameras_missing = cameras_from_frame(stored[0]), str(e)

    def icp() -> CameraCalibration:
        return run_icp(SourceArgs(scenario="calibration", frames=8, seed=seed), site, None, cameras)

    robot_calibration = load_robot_calibration(calibration) if calibration else site.robot_calibration()
    keypoints = read_keypoints(dataset) if Path(dataset).exists() else []
    from workbench.pipelines import make_pipeline

    pipeline = make_pipeline(site, robot_calibration)
    # The app edits the parameters the pipeline steps with: the file's, the rig's workspace and ROIs where it has none.
    store = ParamStore(pipeline.effective_params(load_params(params) if Path(params).exists() else PipelineParams()))
    app = start_gui(
        robot,
        desc.urdf,
        camera_calibration,
        robot_calibration,
        store,
        captures_from_frames(stored),
        keypoints,
        dataset,
        results,
        params,
        host,
        port,
        cameras_missing,
        icp if captures is None else None,
    )
    print(f"calibration app: {app.url}", flush=True)
    try:
        if live:
            from workbench.live.loop import run_loop

            source = SimSource(scenario, frames, seed, site)
            summary = run_loop(source, pipeline, store.get, [app.observe])
            print(f"live pipeline on {source.name}:", flush=True)
            for line in summary.lines():
                print(f"  {line}", flush=True)
        print("serving; press Ctrl-C to stop", flush=True)
        signal.pause()
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    return 0
