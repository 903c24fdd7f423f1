"""`workbench`: the command line. Each subcommand is a function whose documented arguments become its flags."""

from __future__ import annotations

import logging
import signal
import sys
import time
from pathlib import Path

import tyro

from pipeline.config import (
    MachineDescription,
    PipelineParams,
    RobotCalibration,
    load_machine,
    load_params,
    load_robot_calibration,
    to_dict,
)
from pipeline.robot import Robot
from pipeline.runner import Pipeline
from workbench.eval.commands import eval_poses
from workbench.eval.report import write_report
from workbench.files import write_yaml_atomic
from workbench.live import run_loop
from workbench.sources import Source

REPO_ROOT = Path(__file__).resolve().parent.parent
RECORDINGS = REPO_ROOT / "recordings"


def make_pipeline(
    desc: MachineDescription,
    calibration: RobotCalibration,
    grizzly: Path | None = None,
    grizzly_model: Path | None = None,
) -> Pipeline:
    """The pipeline for a machine, its robot slices read from (or written to) the workbench's cache, and the grate
    (`grizzly`, default the simulator's) with its model (`grizzly_model`, from `workbench grizzly build`)."""
    from pipeline.grizzly_model import load_grizzly_description, load_grizzly_model
    from workbench.grizzly_build import DEFAULT_GRIZZLY_MODEL
    from workbench.sim.world import GRIZZLY_FILE
    from workbench.slices_cache import load_or_build_slices

    robot = Robot.from_machine(desc)
    model_path = grizzly_model or DEFAULT_GRIZZLY_MODEL
    model = None
    if Path(model_path).exists():
        model = load_grizzly_model(model_path)
    else:
        logging.getLogger("workbench").warning(
            "no grizzly model at %s: the rocks cloud keeps the grate (run `workbench grizzly build`)", model_path
        )
    description = load_grizzly_description(grizzly or GRIZZLY_FILE)
    return Pipeline(robot, calibration, lambda n: load_or_build_slices(robot, n), description, model)


def _params(path: Path | None) -> PipelineParams:
    """The parameters file at `path`, or the paper's values."""
    return load_params(path) if path else PipelineParams()


def _source(scenario: str, frames: int, seed: int, replay: Path | None, machine: Path) -> Source:
    """The recording at `replay` if given, else the simulator."""
    if replay is not None:
        from workbench.recording import RecordingSource

        return RecordingSource(replay)
    from workbench.sim.source import SimSource

    return SimSource(scenario, frames, seed, machine)


def run(
    scenario: str = "rocks-7",
    frames: int = 20,
    seed: int = 0,
    rrd: Path | None = None,
    serve: bool = False,
    replay: Path | None = None,
    params: Path | None = None,
    machine: Path | None = None,
    calibration: Path | None = None,
) -> int:
    """Run the pipeline on the simulator (or a saved recording) and log every intermediate to Rerun.

    Args:
        scenario: simulator scenario: empty | rocks-N (hammer parked) | sweep[-N] | strike-cycle[-N] | calibration.
        frames: number of frames to simulate.
        seed: simulator seed (same seed, same frames).
        rrd: Rerun recording to write; default recordings/<scenario>-seed<seed>.rrd.
        serve: also serve the Rerun web viewer on 127.0.0.1 and keep serving after the run until Ctrl-C.
        replay: a recording folder written by `workbench record` to use instead of the simulator.
        params: pipeline parameters file (YAML or TOML); default: the paper's values.
        machine: machine description (machine.yaml); default: the simulated excavator.
        calibration: robot calibration file (T_base_aux, joint offsets); default: the simulator's nominal one.
    """
    from workbench.rerun_sink import RerunSink
    from workbench.sim.source import DEFAULT_MACHINE, nominal_calibration

    machine_path = machine or DEFAULT_MACHINE
    desc = load_machine(machine_path)
    robot_calibration = load_robot_calibration(calibration) if calibration else nominal_calibration()
    pipeline_params = _params(params)
    source = _source(scenario, frames, seed, replay, machine_path)
    rrd = rrd or RECORDINGS / f"{Path(replay).name if replay else scenario}-seed{seed}.rrd"
    # Every run writes the parameters it resolved next to its outputs, so a recording can be reproduced.
    write_yaml_atomic(rrd.with_suffix(".params.yaml"), pipeline_params)
    pipeline = make_pipeline(desc, robot_calibration)
    sink = RerunSink(
        "hammer_workbench",
        rrd,
        serve=serve,
        urdf_path=desc.urdf,
        joint_names=desc.joint_names,
        camera_names=[c for c in getattr(source, "camera_names", ("left", "right"))],
        T_base_aux=robot_calibration.T_base_aux,
        t_max=pipeline_params.prioritisation.t_max,
        focus_base=pipeline.grizzly.T_base_grizzly[:3, 3] if pipeline.grizzly is not None else None,
    )
    if sink.viewer_url:
        print(f"Rerun web viewer: {sink.viewer_url}", flush=True)
    # The sink logs on its own thread beside the pipeline (run_loop): the loop's rate is that of the slower one.
    summary = run_loop(source, pipeline, lambda: pipeline_params, [sink.log_frame])
    print(f"source: {source.name}")
    for line in summary.lines():
        print(line)
    if serve:
        print("serving; press Ctrl-C to stop", flush=True)
        try:
            signal.pause()
        except KeyboardInterrupt:
            pass
    sink.close()
    print(f"recording: {rrd}")
    return 0 if summary.frames_ok else 1


def record(scenario: str = "sweep", frames: int = 50, seed: int = 0, out: Path | None = None) -> int:
    """Render a simulator scenario once and save it, so that later runs and benchmarks replay it without rendering.

    Args:
        scenario: simulator scenario (see `workbench run --help`).
        frames: number of frames.
        seed: simulator seed.
        out: recording folder; default recordings/<scenario>-seed<seed>/.
    """
    from workbench.recording import RecordingWriter
    from workbench.sim.source import SimSource

    source = SimSource(scenario, frames, seed)
    out = out or RECORDINGS / f"{scenario}-seed{seed}"
    writer = RecordingWriter(out, {"source": source.name, "camera_names": [c.name for c in source.cameras]})
    for frame in source:
        writer.write(frame)
    print(f"wrote {frames} frames of {source.name} to {out}")
    return 0


def bench(
    scenario: str = "sweep-7",
    frames: int = 200,
    warmup: int = 2,
    seed: int = 0,
    replay: Path | None = None,
    params: Path | None = None,
    machine: Path | None = None,
    json: Path | None = None,
) -> int:
    """Profile the pipeline as the paper does: per output frequency and latency, per stage median and p95.

    The frames are rendered (or read) into memory first, so neither rendering nor reading is timed; they are then
    fed back to back. Windows of the last 20 and 200 frames are reported as in the paper when the run is that long.

    Args:
        scenario: simulator scenario (see `workbench run --help`); the hammer should move (sweep, strike-cycle).
        frames: frames to time, after the warm-up ones.
        warmup: frames run first and not timed (JIT compilation).
        seed: simulator seed.
        replay: a recording folder (from `workbench record`) to take the frames from instead of the simulator.
        params: pipeline parameters file; default: the paper's values.
        machine: machine description (machine.yaml); default: the simulated excavator.
        json: also write the figures to this JSON file.
    """
    import os
    import platform

    from workbench import bench as benchmod
    from workbench.sim.source import DEFAULT_MACHINE, nominal_calibration

    machine_path = machine or DEFAULT_MACHINE
    pipeline_params = _params(params)
    pipeline = make_pipeline(load_machine(machine_path), nominal_calibration())
    source = _source(scenario, frames + warmup, seed, replay, machine_path)
    load_avg = os.getloadavg()[0]  # before the run loads the machine itself
    loaded, load_s = benchmod.preload(source, frames + warmup)
    if len(loaded) <= warmup:
        print(f"bench: {source.name} gave {len(loaded)} frames, no more than the {warmup} warm-up", file=sys.stderr)
        return 1
    verb = "read" if replay else "rendered"
    print(f"source: {source.name}")
    print(f"{len(loaded)} frames {verb} into memory in {load_s:.1f} s ({load_s / len(loaded) * 1e3:.0f} ms/frame)")
    t0 = time.perf_counter()
    metrics = benchmod.bench(loaded, pipeline, pipeline_params, warmup)
    print(f"{metrics['frames']} frames timed after {warmup} warm-up, back to back: {time.perf_counter() - t0:.1f} s")
    print()
    for line in benchmod.table_lines(metrics):
        print(line)
    config = {
        "scenario": None if replay else scenario,
        "replay": str(replay) if replay else None,
        "source": source.name,
        "frames": frames,
        "warmup": warmup,
        "seed": seed,
        "machine": str(machine_path),
        "load_s": load_s,
        # Timings depend on the host, its load and the math libraries' thread counts: keep them with the figures.
        "host": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "load_avg_1min": load_avg,
            "threads_env": {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "XLA_FLAGS")},
        },
        "params": to_dict(pipeline_params),
    }
    write_report(json, "bench", metrics, config)
    return 0


def eval_self_filter(
    scenario: str = "sweep",
    frames: int = 60,
    seed: int = 0,
    paddings: tuple[float, ...] = (0.0, 0.02, 0.05, 0.12),
    params: Path | None = None,
    json: Path | None = None,
) -> int:
    """Depth self-filter masks (recall, precision per padding) and the 3D SDF self-filter against the true robot.

    Args:
        scenario: simulator scenario; the hammer must move in view (sweep, strike-cycle).
        frames: frames to evaluate.
        seed: simulator seed.
        paddings: link and cylinder paddings [m] to sweep for the masks.
        params: pipeline parameters file; its padding is the one the 3D filter uses. Default: the paper's values.
        json: write the report here too.
    """
    from workbench.eval import self_filter
    from workbench.eval.report import print_metrics, write_report
    from workbench.sim.source import DEFAULT_MACHINE, SimSource, nominal_calibration

    desc = load_machine(DEFAULT_MACHINE)
    pipeline_params = _params(params)
    source = SimSource(scenario, frames, seed)
    metrics, _ = self_filter.evaluate(
        list(source), lambda: make_pipeline(desc, nominal_calibration()), pipeline_params, paddings
    )
    config = {"scenario": scenario, "frames": frames, "seed": seed, "paddings": list(paddings)}
    write_report(json, "self-filter", metrics, {**config, "params": to_dict(pipeline_params)})
    print(f"source: {source.name}")
    print_metrics(metrics)
    return 0


def eval_occlusion(
    scenario: str = "sweep",
    frames: int = 168,
    seed: int = 0,
    warmup: int = 84,
    params: Path | None = None,
    json: Path | None = None,
) -> int:
    """Filled depth inside the robot mask against the robot-free truth, once the arm has swept the grate.

    Args:
        scenario: simulator scenario (sweep: one pass over the grate takes 84 frames).
        frames: frames to run.
        seed: simulator seed.
        warmup: frames before this index build the background model and are not scored.
        params: pipeline parameters file; default: the paper's values.
        json: write the report here too.
    """
    from workbench.eval import occlusion
    from workbench.eval.report import print_metrics, write_report
    from workbench.sim.source import DEFAULT_MACHINE, SimSource, nominal_calibration

    pipeline_params = _params(params)
    source = SimSource(scenario, frames, seed)
    pipeline = make_pipeline(load_machine(DEFAULT_MACHINE), nominal_calibration())
    metrics = occlusion.evaluate(source, pipeline, pipeline_params, warmup)
    config = {"scenario": scenario, "frames": frames, "seed": seed, "warmup": warmup}
    write_report(json, "occlusion", metrics, {**config, "params": to_dict(pipeline_params)})
    print(f"source: {source.name}")
    print_metrics(metrics)
    return 0


def eval_filters(
    scenario: str = "sweep",
    frames: int = 200,
    seed: int = 0,
    params: Path | None = None,
    json: Path | None = None,
) -> int:
    """Points removed (absolute and relative %) and time per point-cloud filter, both stacks (paper's appendix).

    Args:
        scenario: simulator scenario; the hammer should move in view (sweep, strike-cycle).
        frames: frames to evaluate (the first two are left out of the times: JIT).
        seed: simulator seed.
        params: pipeline parameters file; default: the paper's values.
        json: write the report here too.
    """
    from workbench.eval import filters
    from workbench.eval.report import write_report
    from workbench.sim.source import DEFAULT_MACHINE, SimSource, nominal_calibration

    pipeline_params = _params(params)
    source = SimSource(scenario, frames, seed)
    pipeline = make_pipeline(load_machine(DEFAULT_MACHINE), nominal_calibration())
    t0 = time.perf_counter()
    metrics = filters.evaluate(source, pipeline, pipeline_params)
    wall = time.perf_counter() - t0
    config = {"scenario": scenario, "frames": frames, "seed": seed}
    write_report(json, "filters", metrics, {**config, "params": to_dict(pipeline_params)})
    print(f"source: {source.name}")
    filters.print_table(metrics)
    print(f"wall time: {wall:.1f} s")
    return 0


def eval_segmentation(
    branch: str = "pcl",
    rocks: tuple[int, ...] = (1, 2, 3, 5, 7),
    configs: int = 30,
    frames: int = 200,
    seed_base: int = 1000,
    params: Path | None = None,
    json: Path | None = None,
) -> int:
    """Rock segmentation against the simulator's rocks: counts (avg, MAE, consistent %), instance F1, merges.

    Args:
        branch: segmentation branch to evaluate; only "pcl" (the point-cloud segmentation) for now.
        rocks: rock counts N to evaluate (scenario rocks-N, hammer parked).
        configs: rock layouts per count; config c uses seed seed_base + c (held out from the tuning seeds).
        frames: frames per config (same layout, different sensor noise).
        seed_base: seed of config 0.
        params: pipeline parameters file; default: the paper's values.
        json: write the report here too.
    """
    from workbench.eval import segmentation
    from workbench.eval.report import write_report
    from workbench.sim.source import DEFAULT_MACHINE, nominal_calibration

    if branch not in segmentation.BRANCHES:
        print(
            f"eval segmentation: --branch {branch!r} is not available; branches: {', '.join(segmentation.BRANCHES)}"
            " (the image branch is not implemented yet)",
            file=sys.stderr,
        )
        return 2
    pipeline_params = _params(params)
    desc = load_machine(DEFAULT_MACHINE)
    t0 = time.perf_counter()
    metrics = segmentation.evaluate(
        rocks,
        configs,
        frames,
        seed_base,
        lambda: make_pipeline(desc, nominal_calibration()),
        pipeline_params,
        log=lambda line: print(line, flush=True),
    )
    wall = time.perf_counter() - t0
    config = {"branch": branch, "rocks": list(rocks), "configs": configs, "frames": frames, "seed_base": seed_base}
    write_report(json, "segmentation", metrics, {**config, "params": to_dict(pipeline_params)})
    segmentation.print_table(metrics)
    print(f"wall time: {wall:.1f} s")
    return 0


def grizzly_build(
    source_scenario: str = "empty",
    snapshots: int = 10,
    seed: int = 0,
    replay: Path | None = None,
    out: Path | None = None,
    grizzly: Path | None = None,
    calibration: Path | None = None,
    params: Path | None = None,
) -> int:
    """Build the grate model from snapshots of the empty grate and write it as an .npz file (paper, grizzly filter).

    Args:
        source_scenario: simulator scenario to take the snapshots from; it should have no rocks (empty).
        snapshots: number of frames fused into the model.
        seed: simulator seed.
        replay: a recording folder of the empty grate to use instead of the simulator (its first frames are used).
        out: model file to write; default workbench/sim/assets/grizzly_model.npz (the one the pipeline loads).
        grizzly: grizzly description (T_base_grizzly, box filter); default: the simulated grate's.
        calibration: robot calibration file (T_base_aux); default: the simulator's nominal one.
        params: pipeline parameters file (grizzly.voxel_m, grizzly.n_boxes among them); default: the paper's values.
    """
    from itertools import islice

    from pipeline.grizzly_model import build_grizzly_model, load_grizzly_description
    from workbench.grizzly_build import DEFAULT_GRIZZLY_MODEL, snapshot_clouds_grizzly, write_grizzly_model
    from workbench.sim.source import DEFAULT_MACHINE, nominal_calibration
    from workbench.sim.world import GRIZZLY_FILE

    out = out or DEFAULT_GRIZZLY_MODEL
    description = load_grizzly_description(grizzly or GRIZZLY_FILE)
    robot_calibration = load_robot_calibration(calibration) if calibration else nominal_calibration()
    pipeline_params = _params(params)
    source = _source(source_scenario, snapshots, seed, replay, DEFAULT_MACHINE)
    pipeline = make_pipeline(load_machine(DEFAULT_MACHINE), robot_calibration)
    t0 = time.perf_counter()
    frames = islice(iter(source), snapshots)
    clouds = snapshot_clouds_grizzly(frames, pipeline, robot_calibration, description, pipeline_params)
    model = build_grizzly_model(
        clouds, description.T_grizzly_box, description.box_half_extents, pipeline_params.grizzly
    )
    size = write_grizzly_model(out, model)
    wall = time.perf_counter() - t0
    print(f"source: {source.name}, {len(clouds)} snapshots")
    print(
        f"model: {len(model.points_grizzly)} points (voxel {model.voxel_m} m), {len(model.box_centres)} boxes, "
        f"{size / 1e6:.2f} MB"
    )
    print(f"wall time: {wall:.1f} s")
    print(f"wrote {out}")
    return 0


COMMANDS = {"run": run, "record": record, "bench": bench}
GROUPS = {
    "eval": {
        "self-filter": eval_self_filter,
        "occlusion": eval_occlusion,
        "filters": eval_filters,
        "segmentation": eval_segmentation,
        "poses": eval_poses,
    },
    "grizzly": {"build": grizzly_build},
}


def main(argv: list[str] | None = None) -> None:
    """`workbench COMMAND ...` or `workbench GROUP COMMAND ...` (e.g. `workbench eval occlusion`)."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("workbench").setLevel(logging.INFO)
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in GROUPS:
        group = argv[0]
        sys.exit(tyro.extras.subcommand_cli_from_dict(GROUPS[group], prog=f"workbench {group}", args=argv[1:]))
    commands = {**COMMANDS, **{f"{g} {c}": f for g, cmds in GROUPS.items() for c, f in cmds.items()}}
    sys.exit(tyro.extras.subcommand_cli_from_dict(commands, prog="workbench", args=argv))
