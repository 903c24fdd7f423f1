"""The `workbench eval ...` commands: each runs one suite against the simulator's truth and prints its table."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from pipeline.config import load_machine, to_dict
from workbench.pipelines import make_pipeline, params_or_paper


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
    pipeline_params = params_or_paper(params)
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

    pipeline_params = params_or_paper(params)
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

    pipeline_params = params_or_paper(params)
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
    pipeline_params = params_or_paper(params)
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


def eval_poses(
    rocks: tuple[int, ...] = (1, 2, 3, 5, 7),
    configs: int = 30,
    frames: int = 200,
    seed_base: int = 1000,
    generator: str = "surface",
    params: Path | None = None,
    json: Path | None = None,
) -> int:
    """Rock-breaking poses per rock count: average pose count and |pitch| per source, and their feasibility.

    Args:
        rocks: rock counts N to evaluate (scenario rocks-N, hammer parked).
        configs: rock layouts per count; config c uses seed seed_base + c (held out from the tuning seeds).
        frames: frames per config (same layout, different sensor noise).
        seed_base: seed of config 0.
        generator: "surface" (the paper's generator) or "centroid" (the Centroid baseline).
        params: pipeline parameters file; default: the paper's values.
        json: write the report here too.
    """
    from workbench.eval import poses
    from workbench.eval.report import write_report
    from workbench.sim.source import DEFAULT_MACHINE, nominal_calibration

    pipeline_params = params_or_paper(params)
    if generator not in ("surface", "centroid"):
        print(f"eval poses: --generator must be 'surface' or 'centroid', got {generator!r}", file=sys.stderr)
        return 2
    pipeline_params = dataclasses.replace(
        pipeline_params, pose_generation=dataclasses.replace(pipeline_params.pose_generation, generator=generator)
    )
    desc = load_machine(DEFAULT_MACHINE)
    t0 = time.perf_counter()
    metrics = poses.evaluate(
        rocks,
        configs,
        frames,
        seed_base,
        lambda: make_pipeline(desc, nominal_calibration()),
        pipeline_params,
        log=lambda line: print(line, flush=True),
    )
    wall = time.perf_counter() - t0
    config = {"rocks": list(rocks), "configs": configs, "frames": frames, "seed_base": seed_base}
    write_report(json, "poses", metrics, {**config, "generator": generator, "params": to_dict(pipeline_params)})
    poses.print_table(metrics, generator)
    print(f"wall time: {wall:.1f} s")
    return 0
