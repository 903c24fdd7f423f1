"""The `workbench eval ...` commands: each runs one suite against the simulator's truth and prints its table."""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import partial
from pathlib import Path

from pipeline.config import load_machine, to_dict
from pipeline.runner import Pipeline
from workbench.pipelines import make_pipeline, params_or_paper


def sim_pipeline(image_branch: bool = False) -> Pipeline:
    """A fresh pipeline of the simulated machine with its nominal calibration: what every suite evaluates."""
    from workbench.sim.source import DEFAULT_MACHINE, nominal_calibration

    return make_pipeline(load_machine(DEFAULT_MACHINE), nominal_calibration(), image_branch=image_branch)


@contextmanager
def _config_bar(name: str, total: int, enabled: bool) -> Iterator[Callable[[str], None]]:
    """A progress bar over an eval's configs, and the `log` its evaluate calls once per config: the config's line is
    printed above the bar, which then moves on by one. Without the bar the lines are printed alone."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc=name, unit="config", disable=not enabled)

    def log(line: str) -> None:
        if enabled:
            bar.write(line)
        else:
            print(line, flush=True)
        bar.update()

    try:
        yield log
    finally:
        bar.close()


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
    from workbench.sim.source import SimSource

    pipeline_params = params_or_paper(params)
    t0 = time.perf_counter()
    source = SimSource(scenario, frames, seed)
    metrics, _ = self_filter.evaluate(list(source), sim_pipeline, pipeline_params, paddings)
    wall = time.perf_counter() - t0
    config = {"scenario": scenario, "frames": frames, "seed": seed, "paddings": list(paddings)}
    write_report(json, "self-filter", metrics, {**config, "params": to_dict(pipeline_params)}, wall)
    print(f"source: {source.name}")
    print_metrics(metrics)
    print(f"wall time: {wall:.1f} s")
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
    from workbench.sim.source import SimSource

    pipeline_params = params_or_paper(params)
    t0 = time.perf_counter()
    source = SimSource(scenario, frames, seed)
    pipeline = sim_pipeline()
    metrics = occlusion.evaluate(source, pipeline, pipeline_params, warmup)
    wall = time.perf_counter() - t0
    config = {"scenario": scenario, "frames": frames, "seed": seed, "warmup": warmup}
    write_report(json, "occlusion", metrics, {**config, "params": to_dict(pipeline_params)}, wall)
    print(f"source: {source.name}")
    print_metrics(metrics)
    print(f"wall time: {wall:.1f} s")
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
    from workbench.sim.source import SimSource

    pipeline_params = params_or_paper(params)
    source = SimSource(scenario, frames, seed)
    pipeline = sim_pipeline()
    t0 = time.perf_counter()
    metrics = filters.evaluate(source, pipeline, pipeline_params)
    wall = time.perf_counter() - t0
    config = {"scenario": scenario, "frames": frames, "seed": seed}
    write_report(json, "filters", metrics, {**config, "params": to_dict(pipeline_params)}, wall)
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
    progress: bool = True,
) -> int:
    """Rock segmentation against the simulator's rocks: counts (avg, MAE, consistent %), instance F1, merges; for
    the image branch also mask AP50 per camera and the inference time per image.

    Args:
        branch: "pcl" (the point-cloud segmentation), "img" (the image branch, run synchronously: each frame on its
            own images) or "all" (both, from the same pipeline steps).
        rocks: rock counts N to evaluate (scenario rocks-N, hammer parked).
        configs: rock layouts per count; config c uses seed seed_base + c (held out from the tuning seeds and
            from the image segmenter's training seeds, which are all below 1000).
        frames: frames per config (same layout, different sensor noise).
        seed_base: seed of config 0.
        params: pipeline parameters file; default: the paper's values.
        json: write the report here too.
        progress: show a progress bar (over rock counts x configs, with the time left).
    """
    from workbench.eval import image_segmentation, segmentation
    from workbench.eval.report import write_report

    if branch not in segmentation.BRANCHES:
        print(
            f"eval segmentation: --branch {branch!r} is not available; branches: {', '.join(segmentation.BRANCHES)}",
            file=sys.stderr,
        )
        return 2
    pipeline_params = params_or_paper(params)
    image = branch != "pcl"
    t0 = time.perf_counter()
    evaluate = image_segmentation.evaluate if image else segmentation.evaluate
    kwargs = {"with_pcl": branch == "all"} if image else {}
    with _config_bar("segmentation", len(rocks) * configs, progress) as log:
        make_pipeline = partial(sim_pipeline, image)
        metrics = evaluate(rocks, configs, frames, seed_base, make_pipeline, pipeline_params, log, **kwargs)
    wall = time.perf_counter() - t0
    config = {"branch": branch, "rocks": list(rocks), "configs": configs, "frames": frames, "seed_base": seed_base}
    write_report(json, "segmentation", metrics, {**config, "params": to_dict(pipeline_params)}, wall)
    if "pcl" in metrics:
        segmentation.print_table(metrics)
    if "img" in metrics:
        image_segmentation.print_table(metrics)
    print(f"wall time: {wall:.1f} s")
    return 0


def eval_poses(
    rocks: tuple[int, ...] = (1, 2, 3, 5, 7),
    configs: int = 30,
    frames: int = 200,
    seed_base: int = 1000,
    generator: str = "surface",
    sources: tuple[str, ...] = ("pcl", "img", "pcl+img"),
    params: Path | None = None,
    json: Path | None = None,
    progress: bool = True,
) -> int:
    """Rock-breaking poses per rock count: average pose count and |pitch| per source, and their feasibility.

    Args:
        rocks: rock counts N to evaluate (scenario rocks-N, hammer parked).
        configs: rock layouts per count; config c uses seed seed_base + c (held out from the tuning seeds).
        frames: frames per config (same layout, different sensor noise).
        seed_base: seed of config 0.
        generator: "surface" (the paper's generator) or "centroid" (the Centroid baseline).
        sources: segmentation sources to evaluate, each a column of the paper's table: pcl, img, pcl+img.
        params: pipeline parameters file; default: the paper's values.
        json: write the report here too.
        progress: show a progress bar (over rock counts x configs, with the time left).
    """
    from workbench.eval import poses
    from workbench.eval.report import write_report

    pipeline_params = params_or_paper(params)
    if generator not in ("surface", "centroid"):
        print(f"eval poses: --generator must be 'surface' or 'centroid', got {generator!r}", file=sys.stderr)
        return 2
    unknown = [s for s in sources if s not in poses.SOURCES]
    if unknown:
        print(f"eval poses: --sources: unknown {unknown}, expected some of {list(poses.SOURCES)}", file=sys.stderr)
        return 2
    pipeline_params = dataclasses.replace(
        pipeline_params, pose_generation=dataclasses.replace(pipeline_params.pose_generation, generator=generator)
    )
    t0 = time.perf_counter()
    with _config_bar("poses", len(rocks) * configs, progress) as log:
        metrics = poses.evaluate(
            rocks, configs, frames, seed_base, sim_pipeline, pipeline_params, log=log, labels=sources
        )
    wall = time.perf_counter() - t0
    config = {"rocks": list(rocks), "configs": configs, "frames": frames, "seed_base": seed_base}
    write_report(json, "poses", metrics, {**config, "generator": generator, "params": to_dict(pipeline_params)}, wall)
    poses.print_table(metrics, generator)
    print(f"wall time: {wall:.1f} s")
    return 0


def eval_pressing(
    methods: tuple[str, ...] = ("ours:pcl+img", "centroid:img", "centroid:img+pcl", "ours:pcl", "centroid:pcl"),
    rocks: int = 6,
    configs: int = 11,
    frames: int = 20,
    seed_base: int = 1000,
    force_n: float = 2000.0,
    friction: float = 0.5,
    duration_s: float = 5.0,
    standoff_m: float = 0.10,
    free_speed_m_s: float = 0.2,
    lateral_stiffness_n_m: float = 1.0e6,
    cone: str = "elliptic",
    impratio: float = 10.0,
    noslip_iterations: int = 0,
    position_sigma_m: float = 0.02,
    pitch_sigma_rad: float = 0.02,
    sphere_radius_m: float = 0.20,
    detect_window_s: float = 0.5,
    still_speed_m_s: float = 0.02,
    params: Path | None = None,
    json: Path | None = None,
    progress: bool = True,
) -> int:
    """Pressing trials in MuJoCo (the paper's "Quality assessment of rock-breaking poses"), this method against the
    Centroid baseline on the same scenes with the same reaching errors.

    Per config, each method's pipeline runs `frames` frames with the hammer at home; its last poses are visited in
    priority order, each pressed from the settled layout (rocks reset every trial) and classified as success,
    post-contact slip, or no contact (true no contact / pre-contact slip). See workbench/eval/pressing.py.

    Args:
        methods: which to run: ours:pcl+img, centroid:img, centroid:img+pcl (the paper's), ours:pcl, centroid:pcl
            (both generators on the same point-cloud segmentation). Those needing a missing source are skipped.
        rocks: rocks per scene (the paper: 6).
        configs: scenes; config c uses seed seed_base + c (held out from the tuning seeds).
        frames: pipeline frames from home before the pose set is fixed.
        seed_base: seed of config 0.
        force_n: constant force along the chisel axis [N].
        friction: chisel-rock sliding friction.
        duration_s: how long the force is applied [s].
        standoff_m: the chisel starts this far back along its axis from the reached pose [m].
        free_speed_m_s: speed of the unloaded chisel under the force (the arm's viscous resistance) [m/s].
        lateral_stiffness_n_m: stiffness holding the chisel across its axis [N/m] (the arm's other joints hold
            their positions: 1e6 yields 2 mm under the full force); 0 lets it slide freely across.
        cone: MuJoCo friction cone, "elliptic" (Coulomb's) or "pyramidal" (MuJoCo's default approximation).
        impratio: MuJoCo's frictional-to-normal impedance ratio (1: MuJoCo's default, whose soft friction lets
            loaded rocks creep).
        noslip_iterations: MuJoCo's no-slip solver passes (0: off).
        position_sigma_m: reaching error per axis [m], its norm clipped to 0.08 m.
        pitch_sigma_rad: pitch reaching error [rad], clipped to 0.08 rad.
        sphere_radius_m: slip sphere about the pose [m].
        detect_window_s: contact is detected once the chisel has stalled on the target this long [s].
        still_speed_m_s: tip speed below which the chisel counts as stalled [m/s].
        params: pipeline parameters file; default: the paper's values.
        json: write the report (with every trial) here too.
        progress: show a progress bar.
    """
    from workbench.eval import pressing
    from workbench.eval.report import write_report
    from workbench.sim.pressing import CHISEL, PressingParams

    unknown = [m for m in methods if m not in pressing.METHODS]
    if unknown:
        print(f"eval pressing: unknown methods {unknown}; valid: {', '.join(pressing.METHODS)}", file=sys.stderr)
        return 2
    pipeline_params = params_or_paper(params)
    press = PressingParams(
        force_n=force_n,
        friction=friction,
        duration_s=duration_s,
        standoff_m=standoff_m,
        free_speed_m_s=free_speed_m_s,
        lateral_stiffness_n_m=lateral_stiffness_n_m,
        cone=cone,
        impratio=impratio,
        noslip_iterations=noslip_iterations,
    )
    reach = pressing.ReachingParams(position_sigma_m=position_sigma_m, pitch_sigma_rad=pitch_sigma_rad)
    outcome = pressing.OutcomeParams(sphere_radius_m, detect_window_s, still_speed_m_s)
    metrics = pressing.evaluate(
        methods,
        rocks,
        configs,
        frames,
        seed_base,
        sim_pipeline,
        pipeline_params,
        press,
        reach,
        outcome,
        progress,
    )
    config = {
        "methods": list(methods),
        "rocks": rocks,
        "configs": configs,
        "frames": frames,
        "seed_base": seed_base,
        "pressing": to_dict(press),
        "chisel": CHISEL,
        "reaching": to_dict(reach),
        "outcome": to_dict(outcome),
        "params": to_dict(pipeline_params),
    }
    write_report(json, "pressing", metrics, config, metrics["wall_s"])
    print(f"scenes: {configs} x rocks-{rocks} (seeds {seed_base}..{seed_base + configs - 1}), {frames} frames each")
    pressing.print_table(metrics)
    print(f"wall time: {metrics['wall_s']:.1f} s")
    return 0


def eval_report(
    out: Path | None = None,
    quick: bool = False,
    render_only: bool = False,
    suites: tuple[str, ...] = (),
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
        quick: tiny sizes for every suite (a smoke test of the whole report in a few minutes; the figures mean nothing).
        render_only: run nothing: rebuild report.md and the plots from the JSON files already in --out.
        suites: run only these (self-filter, occlusion, filters, segmentation, poses, poses-centroid, pressing,
            calibration, bench); the report still shows every JSON in --out.
    """
    from workbench.eval import review

    out = out or Path(__file__).resolve().parents[2] / "recordings" / "eval-report"
    unknown = [s for s in suites if s not in review.SUITE_NAMES]
    if unknown:
        print(f"eval report: unknown suites {unknown}; known: {', '.join(review.SUITE_NAMES)}", file=sys.stderr)
        return 2
    failed = []
    if not render_only:
        sizes, preset = (review.QUICK_SIZES, "quick") if quick else (review.FULL_SIZES, "full")
        t0 = time.perf_counter()
        runs = review.run_suites(out, sizes, suites or review.SUITE_NAMES, preset, log=lambda s: print(s, flush=True))
        failed = [name for name, run in runs.items() if run["rc"] != 0 or run["error"]]
        print(f"suites: {len(runs) - len(failed)} of {len(runs)} ok in {time.perf_counter() - t0:.1f} s")
    path = review.render(out)
    print(f"report: {path}")
    if failed:
        print(f"eval report: failed suites: {', '.join(failed)} (see {path})", file=sys.stderr)
    return 1 if failed else 0
