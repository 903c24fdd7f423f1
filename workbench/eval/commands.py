"""The `workbench eval ...` commands: each runs one suite against the simulator's truth and prints its table."""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from functools import partial
from pathlib import Path
from typing import Annotated, Literal

import tyro

from pipeline.config import ConfigError, PipelineParams, to_dict
from pipeline.devices import describe_devices, devices_line, libraries_used
from pipeline.frames import Frame
from pipeline.rig import Rig
from pipeline.runner import Pipeline
from workbench.eval.distributed import finish
from workbench.eval.pressing import METHOD_NAMES, MethodName, OutcomeParams, ReachingParams
from workbench.eval.review import SuiteName
from workbench.pipelines import make_pipeline, resolve_rig
from workbench.sim.pressing import PressingParams
from workbench.sources import SourceArgs, SourceError

# The source's fields as top-level flags (--scenario, --frames, --replay, ...), as in `workbench run`.
Source = Annotated[SourceArgs, tyro.conf.OmitArgPrefixes]


def sim_pipeline(rig: Rig, image_branch: bool = False) -> Pipeline:
    """A fresh pipeline of the rig's machine with the rig's calibration: what every suite evaluates."""
    return make_pipeline(rig, image_branch=image_branch)


def check_devices(pipeline: PipelineParams, image_branch: bool = False) -> None:
    """Print where a suite's pipeline computes on this machine before the suite starts. "cuda" where a library the
    suite uses lacks it stops the command here (a ConfigError naming each), not at its first step. Ray's workers
    take the same choice on their own machines."""
    print(devices_line(describe_devices(pipeline.compute.device, libraries_used(image_branch))))


def frames_with_truth(source: SourceArgs, rig: Rig, suite: str) -> Iterator[Frame]:
    """The source's frames, one at a time, each with the simulator's truth (a scenario or a recording of one);
    SourceError at the first without."""
    if source.bag is not None:
        raise SourceError(f"eval {suite} scores against the simulator's truth, which a bag does not hold")
    opened = source.open(rig, truth_depth_maps=True)
    print(f"source: {opened.name}")
    for frame in opened:
        if frame.truth is None:
            raise SourceError(f"eval {suite}: frame {frame.index} of {opened.name} has no simulator truth")
        yield frame


def _source_config(source: SourceArgs, rig: Rig) -> dict:
    """What a suite's JSON records of its source."""
    if source.replay is not None:
        return {"replay": str(source.replay), "rig": rig.name}
    rocks = {"rock_family": source.rock_family, "rock_meshes": _path_or_none(source.rock_meshes)}
    return {"scenario": source.scenario, "frames": source.frames, "seed": source.seed, "rig": rig.name, **rocks}


def _path_or_none(path: Path | None) -> str | None:
    """A path as a report's JSON holds it."""
    return None if path is None else str(path)


def eval_self_filter(
    source: Source = SourceArgs(scenario="sweep", frames=60),
    paddings: tuple[float, ...] = (0.0, 0.02, 0.05, 0.12),
    params: Path | None = None,
    pipeline: PipelineParams = PipelineParams(),
    rig: Path | None = None,
    json: Path | None = None,
    progress: bool = True,
    ray: str | None = None,
) -> int:
    """Depth self-filter masks (recall, precision per padding) and the 3D SDF self-filter against the true robot.

    Args:
        source: a simulator scenario (or a recording of one); the hammer must move in view (sweep, strike-cycle).
        paddings: link and cylinder paddings [m] to sweep for the masks.
        params: pipeline parameters file under the --pipeline flags; its padding is the one the 3D filter uses.
        pipeline: the pipeline's parameters.
        rig: the simulated site's rig file; default: the lab.
        json: write the report here too.
        progress: show a progress bar (over the paddings and the 3D filter).
        ray: run each padding's masks and the 3D filter as Ray tasks on the cluster at this address ("local": one
            started for the run), each worker opening (rendering) the frames once; a recording must be at the same
            path on every node. Default: in-process, no Ray (workbench/eval/distributed.py).
    """
    from workbench.eval import self_filter
    from workbench.eval.distributed import Unit, run_units
    from workbench.eval.report import print_metrics, write_report

    site = resolve_rig(rig)
    pipeline = sim_pipeline(site).effective_params(pipeline)
    check_devices(pipeline)
    t0 = time.perf_counter()
    units = [
        Unit(("masks", k), source.seed, self_filter.self_filter_unit, (source, site, pipeline, p))
        for k, p in enumerate(paddings)
    ]
    units.append(Unit(("sdf", 0), source.seed, self_filter.self_filter_unit, (source, site, pipeline, None)))
    results, failed = run_units(units, ray, "self-filter", progress)
    wall = time.perf_counter() - t0
    if ("sdf", 0) in results:
        counts = {p: results[("masks", k)] for k, p in enumerate(paddings) if ("masks", k) in results}
        metrics = self_filter.assemble(counts, results[("sdf", 0)])
        config = {**_source_config(source, site), "paddings": list(paddings), "failed": [f.report() for f in failed]}
        write_report(json, "self-filter", metrics, {**config, "params": to_dict(pipeline)}, wall)
        print_metrics(metrics)
    return finish(failed, wall)


def stream_unit(
    evaluate: Callable[..., dict],
    suite: str,
    source: SourceArgs,
    rig: Rig,
    params: PipelineParams,
    settings: Mapping[str, object],
) -> dict:
    """A single-stream suite (occlusion, filters) as one unit, `evaluate(frames, pipeline, params, **settings)`: one
    pipeline's history over the source's frames, which no split would keep (the background model carries each frame
    into the next)."""
    return evaluate(frames_with_truth(source, rig, suite), sim_pipeline(rig), params, **settings)


def _single_stream(
    suite: str,
    evaluate: Callable[..., dict],
    print_report: Callable[[dict], None],
    source: SourceArgs,
    rig: Path | None,
    pipeline: PipelineParams,
    json: Path | None,
    ray: str | None,
    **settings: object,
) -> int:
    """A single-stream suite's command: its one unit (`stream_unit`; the suite's own `settings` go to `evaluate` and
    into the report's config), its report written and printed."""
    from workbench.eval.distributed import Unit, run_units
    from workbench.eval.report import write_report

    site = resolve_rig(rig)
    pipeline = sim_pipeline(site).effective_params(pipeline)
    check_devices(pipeline)
    t0 = time.perf_counter()
    unit = Unit(("stream",), source.seed, stream_unit, (evaluate, suite, source, site, pipeline, settings))
    results, failed = run_units([unit], ray, suite, progress=False)
    wall = time.perf_counter() - t0
    if results:
        config = {**_source_config(source, site), **settings, "params": to_dict(pipeline)}
        write_report(json, suite, results[unit.key], config, wall)
        print_report(results[unit.key])
    return finish(failed, wall)


def eval_occlusion(
    source: Source = SourceArgs(scenario="sweep", frames=168),
    warmup: int = 84,
    params: Path | None = None,
    pipeline: PipelineParams = PipelineParams(),
    rig: Path | None = None,
    json: Path | None = None,
    ray: str | None = None,
) -> int:
    """Filled depth inside the robot mask against the robot-free truth, once the arm has swept the grate.

    Args:
        source: a simulator scenario (or a recording of one); sweep: one pass over the grate takes 84 frames.
        warmup: frames before this index build the background model and are not scored.
        params: pipeline parameters file under the --pipeline flags; default: the paper's values.
        pipeline: the pipeline's parameters.
        rig: the simulated site's rig file; default: the lab.
        json: write the report here too.
        ray: run the stream as one Ray task on the cluster at this address ("local": one started for the run);
            default: in-process, no Ray (workbench/eval/distributed.py).
    """
    from workbench.eval import occlusion
    from workbench.eval.report import print_metrics

    return _single_stream(
        "occlusion", occlusion.evaluate, print_metrics, source, rig, pipeline, json, ray, warmup=warmup
    )


def eval_filters(
    source: Source = SourceArgs(scenario="sweep", frames=200),
    params: Path | None = None,
    pipeline: PipelineParams = PipelineParams(),
    rig: Path | None = None,
    json: Path | None = None,
    ray: str | None = None,
) -> int:
    """Points removed (absolute and relative %) and time per point-cloud filter, both stacks (paper's appendix).

    Args:
        source: a simulator scenario (or a recording of one); the hammer should move in view (sweep, strike-cycle).
            The first two frames are left out of the times (JIT).
        params: pipeline parameters file under the --pipeline flags; default: the paper's values.
        pipeline: the pipeline's parameters.
        rig: the simulated site's rig file; default: the lab.
        json: write the report here too.
        ray: run the stream as one Ray task on the cluster at this address ("local": one started for the run);
            default: in-process, no Ray (workbench/eval/distributed.py).
    """
    from workbench.eval import filters

    return _single_stream("filters", filters.evaluate, filters.print_table, source, rig, pipeline, json, ray)


def eval_segmentation(
    branch: Literal["pcl", "img", "all"] = "pcl",
    rocks: tuple[int, ...] = (1, 2, 3, 5, 7),
    configs: int = 30,
    frames: int = 200,
    seed_base: int = 1000,
    rock_family: str = "rounded",
    rock_meshes: Path | None = None,
    params: Path | None = None,
    pipeline: PipelineParams = PipelineParams(),
    rig: Path | None = None,
    json: Path | None = None,
    progress: bool = True,
    ray: str | None = None,
) -> int:
    """Rock segmentation against the simulator's rocks: counts (avg, MAE, consistent %), instance F1, merges; for
    the image branch also mask AP per camera and the inference time per image.

    Args:
        branch: "pcl" (the point-cloud segmentation), "img" (the image branch, each frame on its own images) or
            "all" (both, from the same pipeline steps).
        rocks: rock counts N to evaluate (scenario rocks-N, hammer parked).
        configs: rock layouts per count; config c uses seed seed_base + c (held out from the tuning seeds and
            from the image segmenter's training seeds, which are all below 1000).
        frames: frames per config (same layout, different sensor noise).
        seed_base: seed of config 0.
        rock_family: the simulated rocks' shape family: rounded, blocky (angular, flat-faced) or slab (flat plates).
        rock_meshes: a folder of STL/OBJ/PLY rock meshes dropped instead of procedural rocks (then `rock_family` is
            unused); each is scaled to the drawn rock size, larger where the grate's openings need it.
        params: pipeline parameters file under the --pipeline flags; default: the paper's values.
        pipeline: the pipeline's parameters.
        rig: the simulated site's rig file; default: the lab.
        json: write the report here too.
        progress: show a progress bar (over rock counts x configs, with the time left).
        ray: run each rock count x config as a Ray task on the cluster at this address ("local": one started for
            the run); default: in-process, no Ray (workbench/eval/distributed.py).
    """
    from workbench.eval import image_segmentation, segmentation
    from workbench.eval.report import write_report

    image = branch != "pcl"
    check_devices(pipeline, image)
    t0 = time.perf_counter()
    site = resolve_rig(rig)
    make = partial(sim_pipeline, site, image)
    scene = {"rig": site, "rock_family": rock_family, "rock_meshes": rock_meshes}
    if image:
        metrics, failed = image_segmentation.evaluate(
            rocks, configs, frames, seed_base, make, pipeline, branch == "all", **scene, ray=ray, progress=progress
        )
    else:
        metrics, failed = segmentation.evaluate(
            rocks, configs, frames, seed_base, make, pipeline, **scene, ray=ray, progress=progress
        )
    wall = time.perf_counter() - t0
    config = {"branch": branch, "rocks": list(rocks), "configs": configs, "frames": frames, "seed_base": seed_base}
    config |= {"rig": site.name, "rock_family": rock_family, "rock_meshes": _path_or_none(rock_meshes)}
    write_report(json, "segmentation", metrics, {**config, "params": to_dict(pipeline)}, wall, failed)
    if "pcl" in metrics:
        segmentation.print_table(metrics)
    if "img" in metrics:
        image_segmentation.print_table(metrics)
    return finish(failed, wall)


def eval_poses(
    rocks: tuple[int, ...] = (1, 2, 3, 5, 7),
    configs: int = 30,
    frames: int = 200,
    seed_base: int = 1000,
    generator: Literal["surface", "centroid"] = "surface",
    sources: tuple[Literal["pcl", "img", "pcl+img"], ...] = ("pcl", "img", "pcl+img"),
    rock_family: str = "rounded",
    rock_meshes: Path | None = None,
    params: Path | None = None,
    pipeline: PipelineParams = PipelineParams(),
    rig: Path | None = None,
    json: Path | None = None,
    progress: bool = True,
    ray: str | None = None,
) -> int:
    """Rock-breaking poses per rock count: average pose count and |pitch| per source, and their feasibility.

    Args:
        rocks: rock counts N to evaluate (scenario rocks-N, hammer parked).
        configs: rock layouts per count; config c uses seed seed_base + c (held out from the tuning seeds).
        frames: frames per config (same layout, different sensor noise).
        seed_base: seed of config 0.
        generator: "surface" (the paper's generator) or "centroid" (the Centroid baseline); overrides
            --pipeline.pose-generation.generator.
        sources: segmentation sources to evaluate, each a column of the paper's table: pcl, img, pcl+img.
        rock_family: the simulated rocks' shape family: rounded, blocky (angular, flat-faced) or slab (flat plates).
        rock_meshes: a folder of STL/OBJ/PLY rock meshes dropped instead of procedural rocks (then `rock_family` is
            unused); each is scaled to the drawn rock size, larger where the grate's openings need it.
        params: pipeline parameters file under the --pipeline flags; default: the paper's values.
        pipeline: the pipeline's parameters.
        rig: the simulated site's rig file; default: the lab.
        json: write the report here too.
        progress: show a progress bar (over rock counts x configs, with the time left).
        ray: run each rock count x config as a Ray task on the cluster at this address ("local": one started for
            the run); default: in-process, no Ray (workbench/eval/distributed.py).
    """
    import dataclasses

    from workbench.eval import poses
    from workbench.eval.report import write_report

    pipeline = dataclasses.replace(
        pipeline, pose_generation=dataclasses.replace(pipeline.pose_generation, generator=generator)
    )
    check_devices(pipeline, poses.uses_image_branch(sources))
    t0 = time.perf_counter()
    site = resolve_rig(rig)
    make = partial(sim_pipeline, site)
    scene = {"rig": site, "rock_family": rock_family, "rock_meshes": rock_meshes, "ray": ray, "progress": progress}
    metrics, failed = poses.evaluate(rocks, configs, frames, seed_base, make, pipeline, labels=sources, **scene)
    wall = time.perf_counter() - t0
    config = {"rocks": list(rocks), "configs": configs, "frames": frames, "seed_base": seed_base, "rig": site.name}
    config |= {"rock_family": rock_family, "rock_meshes": _path_or_none(rock_meshes)}
    write_report(json, "poses", metrics, {**config, "generator": generator, "params": to_dict(pipeline)}, wall, failed)
    poses.print_table(metrics, generator)
    return finish(failed, wall)


def eval_pressing(
    methods: tuple[MethodName, ...] = METHOD_NAMES,
    rocks: int = 6,
    configs: int = 11,
    frames: int = 20,
    seed_base: int = 1000,
    rock_family: str = "rounded",
    rock_meshes: Path | None = None,
    press: PressingParams = PressingParams(),
    sweep_load: tuple[Literal["constant", "percussive"], ...] = (),
    sweep_friction: tuple[float, ...] = (),
    sweep_force_n: tuple[float, ...] = (),
    reach: ReachingParams = ReachingParams(),
    outcome: OutcomeParams = OutcomeParams(),
    reposition_frames: int = 0,
    on_end_rocks: int = 0,
    params: Path | None = None,
    pipeline: PipelineParams = PipelineParams(),
    rig: Path | None = None,
    json: Path | None = None,
    progress: bool = True,
    ray: str | None = None,
) -> int:
    """Pressing trials in MuJoCo (the paper's "Quality assessment of rock-breaking poses"), this method against the
    Centroid baseline on the same scenes with the same reaching errors.

    Per config, each method's pipeline runs `frames` frames with the hammer at home; its last poses are visited in
    priority order, each pressed from the settled layout (rocks reset every trial) and classified as success,
    post-contact slip, or no contact (true no contact / pre-contact slip). See workbench/eval/pressing.py.

    Args:
        methods: which to run: ours:pcl+img, centroid:img, centroid:img+pcl (the paper's), ours:pcl, centroid:pcl
            (both generators on the same point-cloud segmentation), ours+support (ours:pcl+img ranked with the
            support criterion, beyond the paper). Those needing a missing source are skipped.
        rocks: rocks per scene (the paper: 6).
        configs: scenes; config c uses seed seed_base + c (held out from the tuning seeds).
        frames: pipeline frames from home before the pose set is fixed.
        seed_base: seed of config 0.
        rock_family: the simulated rocks' shape family: rounded, blocky (angular, flat-faced) or slab (flat plates).
        rock_meshes: a folder of STL/OBJ/PLY rock meshes dropped instead of procedural rocks (then `rock_family` is
            unused); each is scaled to the drawn rock size, larger where the grate's openings need it.
        press: the trial's physics.
        sweep_load: loads to press the same poses under again, beside --press's (a sensitivity table).
        sweep_friction: chisel friction coefficients for the sensitivity table (crossed with the other sweeps).
        sweep_force_n: pushing forces [N] for the sensitivity table (crossed with the other sweeps).
        reach: the reaching controller's error.
        outcome: how a trial's trace is classified.
        reposition_frames: also run the reposition trial (beyond the paper): each rock with no feasible pose is
            pushed in MuJoCo by the pipeline's suggestion and by the baseline push toward the grate's centre, and the
            pipeline runs this many frames on the new layout; 0: no trial.
        on_end_rocks: of each scene's rocks, the last this many are stood on their ends beside the pile, where they
            stay upright or lean on a neighbour: layouts a dump rarely makes.
        params: pipeline parameters file under the --pipeline flags; default: the paper's values.
        pipeline: the pipeline's parameters.
        rig: the simulated site's rig file; default: the lab.
        json: write the report (with every trial) here too.
        progress: show a progress bar.
        ray: run each scene as a Ray task on the cluster at this address ("local": one started for the run);
            default: in-process, no Ray (workbench/eval/distributed.py).
    """
    from workbench.eval import pressing
    from workbench.eval.report import write_report

    site = resolve_rig(rig)
    chisel = site.machine_description().chisel
    if chisel is None:
        raise ConfigError(f"{site.machine}: machine.chisel: the pressing trials need the chisel's shape")
    variants = [
        dataclasses.replace(press, load=load, friction=friction, force_n=force)
        for load in sweep_load or (press.load,)
        for friction in sweep_friction or (press.friction,)
        for force in sweep_force_n or (press.force_n,)
    ]
    variants = [v for v in variants if v != press]
    percussive = press.load == "percussive" or any(v.load == "percussive" for v in variants)
    if percussive and site.machine_description().percussion is None:
        raise ConfigError(
            f"{site.machine}: machine.percussion: the percussive load needs the hammer's blow rate and energy"
        )
    if not 0 <= on_end_rocks <= rocks:
        raise ConfigError(f"--on-end-rocks: between 0 and --rocks ({rocks}), got {on_end_rocks}")
    check_devices(pipeline, pressing.uses_image_branch(methods))
    make = partial(sim_pipeline, site)
    scene = {"rig": site, "rock_family": rock_family, "rock_meshes": rock_meshes, "variants": variants}
    scene |= {"reposition_frames": reposition_frames, "on_end_rocks": on_end_rocks}
    metrics, failed = pressing.evaluate(
        methods, rocks, configs, frames, seed_base, make, pipeline, press, reach, outcome, progress, **scene, ray=ray
    )
    config = {
        "methods": list(methods),
        "rocks": rocks,
        "configs": configs,
        "frames": frames,
        "seed_base": seed_base,
        "rock_family": rock_family,
        "rock_meshes": _path_or_none(rock_meshes),
        "pressing": to_dict(press),
        "rig": site.name,
        "chisel": to_dict(chisel),
        "percussion": to_dict(site.machine_description().percussion),
        "reaching": to_dict(reach),
        "outcome": to_dict(outcome),
        "reposition_frames": reposition_frames,
        "on_end_rocks": on_end_rocks,
        "params": to_dict(pipeline),
    }
    write_report(json, "pressing", metrics, config, metrics["wall_s"], failed)
    on_end = f", {on_end_rocks} on end" if on_end_rocks else ""
    seeds = f"seeds {seed_base}..{seed_base + configs - 1}"
    print(f"scenes: {configs} x rocks-{rocks}{on_end} ({seeds}), {frames} frames each")
    pressing.print_table(metrics)
    return finish(failed, metrics["wall_s"])


def eval_report(
    out: Path | None = None,
    preset: Literal["quick", "standard", "full"] = "full",
    render_only: bool = False,
    suites: tuple[SuiteName, ...] = (),
    rig: Path | None = None,
    ray: str | None = None,
) -> int:
    """Run every suite (self-filter, occlusion, filters, segmentation, poses and the Centroid's, pressing,
    calibration, bench) and write a Markdown review of their JSON reports: the paper's tables with its figures beside
    ours, the other suites' headline metrics, and PNG plots (report.md in --out; see workbench/eval/review.py).

    The default sizes are the paper's protocol (segmentation and poses 30 configs x 200 frames per rock count,
    pressing 11 scenes, the other suites their commands' defaults): many hours on a small machine. Each suite
    writes OUT/SUITE.json as it finishes, and its wall time and exit status go to OUT/runs.json; a suite that fails
    is reported and the next one runs.

    Args:
        out: folder for the suites' JSON files, runs.json, report.md and the plots; default recordings/eval-report/.
        preset: the suites' sizes: "full" the paper's protocol, "standard" fewer layouts and frames (under an hour on
            2 cores: docs/report/ is made so), "quick" tiny ones (a smoke test in a few minutes; the figures mean
            nothing).
        render_only: run nothing: rebuild report.md and the plots from the JSON files already in --out.
        suites: run only these (self-filter, occlusion, filters, segmentation, poses, poses-centroid, pressing,
            calibration, bench); the report still shows every JSON in --out.
        rig: the simulated site's rig file every suite runs on; default: the lab.
        ray: run every suite's units but the bench's (which times this machine) as Ray tasks on the cluster at this
            address ("local": one started for the report).
    """
    from workbench.eval import review
    from workbench.eval.distributed import ray_cluster

    out = out or Path(__file__).resolve().parents[2] / "recordings" / "eval-report"
    failed = []
    if not render_only:
        sizes = {"quick": review.QUICK_SIZES, "standard": review.STANDARD_SIZES, "full": review.FULL_SIZES}[preset]
        t0 = time.perf_counter()
        common = {"rig": rig} if rig is not None else {}
        with ray_cluster(ray):  # one connection for every suite
            runs = review.run_suites(
                out, sizes, suites or review.SUITE_NAMES, preset, lambda s: print(s, flush=True), common, ray
            )
        failed = [name for name, run in runs.items() if run["rc"] != 0 or run["error"]]
        print(f"suites: {len(runs) - len(failed)} of {len(runs)} ok in {time.perf_counter() - t0:.1f} s")
    path = review.render(out)
    print(f"report: {path}")
    if failed:
        print(f"eval report: failed suites: {', '.join(failed)} (see {path})", file=sys.stderr)
    return 1 if failed else 0
