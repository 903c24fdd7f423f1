"""`workbench bench`: the paper's profiling tables (System profiling, Detailed system profiling) for this system.

Frames are loaded into memory before the clock starts, so only the pipeline is timed, and fed back to back in one
process. Per output (`Result.output_latency_s`): frequency and latency, over all timed frames and over the last 20
and 200 like the paper's sliding windows. Per stage (`Result.timings_s`, whatever stages the runner times): median
and p95. The paper's Jetson AGX Orin figures are printed beside ours.
"""

from __future__ import annotations

import dataclasses
import sys
import textwrap
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from itertools import islice
from pathlib import Path

import numpy as np

from pipeline.config import PipelineParams
from pipeline.devices import LIBRARIES, Device, describe_devices, devices_line, libraries_used
from pipeline.frames import Frame
from pipeline.rig import Rig
from pipeline.runner import Pipeline
from workbench.live.loop import freeze_long_lived_objects
from workbench.live.segmenters import MaskUse, mask_use, mask_use_line, mask_use_stats, run_segmenters_asynchronously
from workbench.sources import SourceArgs

WINDOWS = (20, 200)  # the paper's sliding-window sizes

# Table tab:profiling_gnral (Jetson AGX Orin): window -> output -> (frequency [Hz], latency [ms]).
PAPER_OUTPUTS: dict[int, dict[str, tuple[float, float]]] = {
    20: {"poses": (9.875, 672.83), "cloud": (10.068, 379.83)},
    200: {"poses": (10.153, 675.64), "cloud": (10.169, 384.43)},
}


@dataclass(frozen=True)
class PaperNode:
    """A node of the paper's table tab:profiling and the stages of ours that do its work."""

    name: str
    stages: tuple[str, ...]  # our `Result.timings_s` names; empty where ours has no such stage timed yet
    latency_ms: tuple[float, float]  # the paper's latency at windows 20 and 200


# The mapping rests on the paper's text: the rocks node holds the box, self and grizzly filters, the scene node the
# workspace and self filters (appendix "Point cloud filters characterization"); the pose nodes are named after the
# generator and the processor. The output latencies are sums along critical paths (cloud: zedx + preprocessing +
# processing + collision_aware = 379.7 ms; poses: the same without collision_aware, plus rocks_filter,
# rocks_segmentator, breaking_pose_gen and breaking_pose_processing = 672.8 ms). The text does not say which stage-2
# steps run in pcl_preprocessing and which in pcl_processing, so the two are compared together.
PAPER_NODES = (
    PaperNode("pcl_initialize_zedx", (), (82.73, 89.55)),
    PaperNode(
        "pcl_preprocessing + pcl_processing",
        (
            "forward_kinematics",
            "bilateral",
            "flying_pixels",
            "depth_self_filter",
            "robot_model_check",
            "background",
            "unproject",
        ),
        (98.52 + 99.16, 98.27 + 98.28),
    ),
    PaperNode("pcl_collision_aware", ("workspace_filter", "sdf_self_filter_scene"), (99.32, 98.33)),
    PaperNode("pcl_rocks_filter", ("box_filter", "sdf_self_filter_rocks", "grizzly_filter"), (98.75, 98.31)),
    PaperNode("pcl_rocks_segmentator", ("rock_segmentation",), (99.17, 98.49)),
    PaperNode("pcl_breaking_pose_gen", ("pose_generation",), (101.26, 98.42)),
    PaperNode("pcl_breaking_pose_processing", ("pose_processing",), (93.24, 94.32)),
)

FOOTNOTE = (
    "The paper's node latencies are measured between ROS messages, so each holds about one 10 Hz period (~100 ms "
    "per node whatever its compute), and its output latencies sum them along each output's critical path; ours are "
    "in-process compute times with no camera and no period. pcl_initialize_zedx is the camera driver: here frames "
    "come from memory, untimed."
)


@dataclass(frozen=True)
class Step:
    """What the benchmark keeps of one timed `Pipeline.step`: its wall-clock span and the Result's timings."""

    start_s: float
    end_s: float
    timings_s: dict[str, float]
    output_latency_s: dict[str, float]
    masks: MaskUse | None = None  # how it used the image branch's masks; None without them


def preload(source: Iterable[Frame], n: int) -> tuple[list[Frame], float]:
    """The first `n` frames of `source` in memory, without ground truth (the pipeline never reads it and it is half
    a simulated frame's size), and the seconds the rendering or reading took."""
    t0 = time.perf_counter()
    frames = [dataclasses.replace(f, truth=None) for f in islice(source, n)]
    return frames, time.perf_counter() - t0


def run_steps(
    frames: Iterable[Frame],
    pipeline: Pipeline,
    params: PipelineParams,
    warmup: int = 2,
    clock: Callable[[], float] = time.perf_counter,
) -> list[Step]:
    """Step the pipeline on every frame, back to back; the first `warmup` steps (JIT compilation) are not kept. As
    in the live loop, the objects alive after the first step are frozen out of the garbage collector's reach."""
    steps = []
    for index, frame in enumerate(frames):
        start = clock()
        result = pipeline.step(frame, params)
        end = clock()
        if index == 0:
            freeze_long_lived_objects()
        if index >= warmup:
            timings = dict(result.timings_s)
            steps.append(Step(start, end, timings, dict(result.output_latency_s), mask_use(result)))
    return steps


def _p50_p95_ms(seconds: Sequence[float]) -> tuple[float, float]:
    a = np.asarray(seconds) * 1e3
    return float(np.median(a)), float(np.percentile(a, 95))


def output_stats(steps: Sequence[Step]) -> dict[str, dict[str, float]]:
    """Per output: latency median and p95 [ms], and frequency [Hz] two ways.

    `hz` is outputs per second of wall time from the first step's start to the last one's end (steps run back to
    back, so this is the throughput); `hz_median_step` is 1 / the median step, which a few slow steps do not move.
    """
    wall_s = steps[-1].end_s - steps[0].start_s
    median_step_s = float(np.median([s.end_s - s.start_s for s in steps]))
    names = dict.fromkeys(name for s in steps for name in s.output_latency_s)
    stats = {}
    for name in names:
        latencies = [s.output_latency_s[name] for s in steps if name in s.output_latency_s]
        p50, p95 = _p50_p95_ms(latencies)
        stats[name] = {
            "latency_ms_p50": p50,
            "latency_ms_p95": p95,
            "hz": len(latencies) / wall_s,
            "hz_median_step": 1.0 / median_step_s,
            "frames": len(latencies),
        }
    return stats


def stage_stats(steps: Sequence[Step]) -> dict[str, dict[str, float]]:
    """Per stage in the runner's order: median and p95 [ms] over the steps that ran it."""
    names = dict.fromkeys(name for s in steps for name in s.timings_s)
    stats = {}
    for name in names:
        p50, p95 = _p50_p95_ms([s.timings_s[name] for s in steps if name in s.timings_s])
        stats[name] = {"ms_p50": p50, "ms_p95": p95}
    return stats


def node_stats(steps: Sequence[Step]) -> dict[str, dict]:
    """Per paper node with stages of ours: median and p95 [ms] of the per-step sum of its stages."""
    stats = {}
    for node in PAPER_NODES:
        ran = [s for s in steps if any(n in s.timings_s for n in node.stages)]
        if not ran:
            continue
        p50, p95 = _p50_p95_ms([sum(s.timings_s.get(n, 0.0) for n in node.stages) for s in ran])
        stats[node.name] = {"stages": list(node.stages), "ms_p50": p50, "ms_p95": p95}
    return stats


def profile(steps: Sequence[Step], windows: Sequence[int] = WINDOWS) -> dict:
    """The metrics of the `bench` report from the timed steps: outputs over all steps and over the last `w` steps
    for each window `w` that the run is long enough for, stages, paper nodes, and the whole step."""
    if not steps:
        raise ValueError("bench: no timed steps (no more frames than warm-up ones)")
    step_p50, step_p95 = _p50_p95_ms([s.end_s - s.start_s for s in steps])
    untimed_p50, untimed_p95 = _p50_p95_ms([s.end_s - s.start_s - sum(s.timings_s.values()) for s in steps])
    metrics = {
        "frames": len(steps),
        "outputs": output_stats(steps),
        "windows": {str(w): output_stats(steps[-w:]) for w in windows if w <= len(steps)},
        "stages": stage_stats(steps),
        "nodes": node_stats(steps),
        "step": {"ms_p50": step_p50, "ms_p95": step_p95},
        "untimed": {"ms_p50": untimed_p50, "ms_p95": untimed_p95},
    }
    # The asynchronous image branch trades the masks' age for the poses' rate.
    if (masks := mask_use_stats(s.masks for s in steps)) is not None:
        metrics["image_masks"] = masks
    return metrics


def bench(
    frames: Iterable[Frame],
    pipeline: Pipeline,
    params: PipelineParams,
    warmup: int = 2,
    windows: Sequence[int] = WINDOWS,
    clock: Callable[[], float] = time.perf_counter,
) -> dict:
    """Run the pipeline on `frames` (already in memory: only the steps are timed) and profile the steps."""
    return profile(run_steps(frames, pipeline, params, warmup, clock), windows)


def _paper(window: int | None, output: str) -> str:
    paper = PAPER_OUTPUTS.get(window, {}).get(output) if window is not None else None
    return f"{paper[0]:8.3f} {paper[1]:10.2f}" if paper else f"{'':8s} {'':10s}"


def table_lines(metrics: dict) -> list[str]:
    """The printed tables: outputs (with the paper's beside), stages, and our stages grouped as the paper's nodes."""
    n = metrics["frames"]
    rows: list[tuple[str, int | None, dict]] = [("all", None, metrics["outputs"])]
    rows += [(w, int(w), stats) for w, stats in metrics["windows"].items()]
    if any(w == n for _, w, _ in rows[1:]):
        rows = rows[1:]  # the widest window is the whole run: one row, beside the paper's
    lines = [
        f"{'output':7s} {'window':>6s} {'Hz':>7s} {'1/med':>7s} {'p50 ms':>8s} {'p95 ms':>8s} | "
        f"{'paper Hz':>8s} {'paper ms':>10s}  (Jetson AGX Orin)"
    ]
    for output in metrics["outputs"]:
        for label, window, stats in rows:
            if output not in stats:
                continue
            s = stats[output]
            lines.append(
                f"{output:7s} {label:>6s} {s['hz']:7.2f} {s['hz_median_step']:7.2f} {s['latency_ms_p50']:8.1f} "
                f"{s['latency_ms_p95']:8.1f} | {_paper(window, output)}"
            )
    lines += ["", f"{'stage':32s} {'p50 ms':>8s} {'p95 ms':>8s}"]
    for name, s in metrics["stages"].items():
        lines.append(f"{name:32s} {s['ms_p50']:8.1f} {s['ms_p95']:8.1f}")
    for name in ("untimed", "step"):
        label = "untimed (step - stages)" if name == "untimed" else "step (whole)"
        lines.append(f"{label:32s} {metrics[name]['ms_p50']:8.1f} {metrics[name]['ms_p95']:8.1f}")
    if "image_masks" in metrics:
        lines.append(mask_use_line(metrics["image_masks"], n))
    lines += ["", f"{'paper node':36s} {'p50 ms':>8s} {'p95 ms':>8s} | {'paper ms w20':>12s} {'w200':>8s}"]
    for node in PAPER_NODES:
        ours = metrics["nodes"].get(node.name)
        figures = f"{ours['ms_p50']:8.1f} {ours['ms_p95']:8.1f}" if ours else f"{'-':>8s} {'-':>8s}"
        lines.append(f"{node.name:36s} {figures} | {node.latency_ms[0]:12.2f} {node.latency_ms[1]:8.2f}")
    mapped = {name for node in PAPER_NODES for name in node.stages}
    unmapped = [name for name in metrics["stages"] if name not in mapped]
    if unmapped:
        lines.append(f"stages with no paper node here: {', '.join(unmapped)}")
    lines += textwrap.wrap(f"note: {FOOTNOTE}", 118)
    return lines


def time_decoding(source: Iterable[Frame], frames: int, warmup: int = 1) -> dict:
    """Per frame, the wall and CPU time the source takes to produce it (a bag: read, deserialise, decode every
    camera, synchronise), over passes through the source until `frames` are timed after `warmup` untimed ones.

    CPU time is the process's, all threads together, so it does not count time lost to other jobs on a shared host
    the way wall time does."""
    wall_s: list[float] = []
    cpu_s: list[float] = []
    shapes: set[tuple[tuple[int, int], ...]] = set()
    skip = warmup
    while len(wall_s) < frames:
        got = 0
        passing = iter(source)
        try:
            t, c = time.perf_counter(), time.process_time()
            for frame in passing:
                if skip > 0:
                    skip -= 1
                else:
                    wall_s.append(time.perf_counter() - t)
                    cpu_s.append(time.process_time() - c)
                    shapes.add(tuple(cam.shape for cam in frame.cameras))
                got += 1
                if len(wall_s) == frames:
                    break
                t, c = time.perf_counter(), time.process_time()
        finally:
            getattr(passing, "close", lambda: None)()  # a generator left part way closes its reader now
        if got == 0:
            raise ValueError("bench: the source gave no frames")
    wall_p50, wall_p95 = _p50_p95_ms(wall_s)
    cpu_p50, cpu_p95 = _p50_p95_ms(cpu_s)
    return {
        "frames": len(wall_s),
        "image_sizes": sorted(shapes),
        "wall_ms_p50": wall_p50,
        "wall_ms_p95": wall_p95,
        "cpu_ms_p50": cpu_p50,
        "cpu_ms_p95": cpu_p95,
    }


def host_description(device: Device = "auto", libraries: Sequence[str] = LIBRARIES) -> dict:
    """The host the figures were measured on: timings depend on it, its load, the math libraries' threads and the
    devices `libraries` run on (for the pipeline's `compute.device`)."""
    import os
    import platform

    return {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],  # before the run loads the machine itself
        "threads_env": {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "XLA_FLAGS")},
        "devices": describe_devices(device, libraries),
    }


def run_bench(
    source_args: SourceArgs,
    pipeline_params: PipelineParams,
    rig: Rig,
    warmup: int = 2,
    json: Path | None = None,
    decode_only: bool = False,
    image_branch: bool = False,
) -> int:
    """`workbench bench` (see its --help): print the tables and write the JSON report."""
    from pipeline.config import to_dict
    from pipeline.image_segmentation import ImageSegmenter
    from workbench.eval.report import write_report
    from workbench.live.host import cpu_ticks, steal_pct, steal_phrase
    from workbench.pipelines import make_pipeline

    frames = source_args.frames
    frame_source = source_args.open(rig, frames=frames + warmup)
    host = host_description(pipeline_params.compute.device, libraries_used(image_branch))
    if decode_only:
        decoding = time_decoding(frame_source, frames, warmup)
        print(f"source: {frame_source.name}; {decoding['frames']} frames timed after {warmup} warm-up")
        print(f"image sizes (per camera, h x w): {decoding['image_sizes']}")
        for clock in ("wall", "cpu"):
            print(f"{clock:4s} ms/frame: p50 {decoding[f'{clock}_ms_p50']:.1f}, p95 {decoding[f'{clock}_ms_p95']:.1f}")
        print(f"host: {host['cpus']} CPUs, 1-min load average {host['load_avg_1min']:.2f} before the run")
        write_report(json, "bench-decode", decoding, {"source": frame_source.name, "warmup": warmup, "host": host})
        return 0
    pipeline = make_pipeline(rig, image_branch=image_branch)
    pipeline_params = pipeline.effective_params(pipeline_params)
    loaded, load_s = preload(frame_source, frames + warmup)
    if len(loaded) <= warmup:
        print(f"bench: {frame_source.name} gave {len(loaded)} frames, not more than {warmup} warm-up", file=sys.stderr)
        return 1
    simulated = source_args.replay is None and source_args.bag is None
    print(f"source: {frame_source.name}")
    verb = "rendered" if simulated else "read"
    print(f"{len(loaded)} frames {verb} into memory in {load_s:.1f} s ({load_s / len(loaded) * 1e3:.0f} ms/frame)")
    image_segmenters = [s for s in pipeline.segmenters if isinstance(s, ImageSegmenter)]
    stop_segmenters = run_segmenters_asynchronously(pipeline)
    t0, ticks_start = time.perf_counter(), cpu_ticks()
    try:
        metrics = bench(loaded, pipeline, pipeline_params, warmup)
    finally:
        stop_segmenters()
    bench_s = time.perf_counter() - t0
    host["cpu_steal_pct"] = steal_pct(ticks_start, cpu_ticks())
    for segmenter in image_segmenters:
        host["devices"][f"{segmenter.name} model"] = segmenter.model(pipeline_params).runs_on
    print(f"{metrics['frames']} frames timed after {warmup} warm-up, back to back: {bench_s:.1f} s")
    print(devices_line(host["devices"]))
    if host["cpu_steal_pct"] is not None:
        print(f"{steal_phrase(host['cpu_steal_pct'])} meanwhile: more than a few % slows every figure below")
    print()
    for line in table_lines(metrics):
        print(line)
    config = {
        "scenario": source_args.scenario if simulated else None,
        "replay": str(source_args.replay) if source_args.replay else None,
        "source": frame_source.name,
        "frames": frames,
        "warmup": warmup,
        "seed": source_args.seed,
        "rig": rig.name,
        "machine": str(rig.machine),
        "load_s": load_s,
        "host": host,
        "params": to_dict(pipeline_params),
    }
    write_report(json, "bench", metrics, config, load_s + bench_s)
    return 0
