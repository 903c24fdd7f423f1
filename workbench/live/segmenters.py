"""Plug-in segmentation sources run beside the pipeline: the image branch's model is slower than the frame rate on a
CPU, so the live loop runs it on a worker thread and each step uses its latest rocks (the paper reuses its masks on
the quasi-static grate), their age recorded.

`AsyncSegmenter` wraps a source (`pipeline.frames.RockSegmenter`) and is one itself, so the runner steps it as it
steps the source. Its schedule is the image branch's parameters, read every step: `inference` ("async"; "sync"
runs the source on the step's own frame), `min_interval_s`, `max_age_s` and `worker_nice`.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import threading
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from functools import partial

import numpy as np

from pipeline.breaking_poses import GeneratedPoses, RockCloud
from pipeline.config import PipelineParams
from pipeline.frames import CameraResult, Frame, Result, RockSegmenter, SourceRocks
from pipeline.image_segmentation import ImageSegmentationDetails, ImageSegmenter
from pipeline.runner import Pipeline

GeneratePoses = Callable[[str, Sequence[RockCloud], PipelineParams], GeneratedPoses]


def lower_thread_priority(nice: int) -> None:
    """Give the calling thread, and the threads it starts from then on, niceness `nice`. Only on Linux, whose niceness
    is per thread: elsewhere it is the whole process's, the pipeline's included."""
    if sys.platform.startswith("linux"):
        os.setpriority(os.PRIO_PROCESS, 0, nice)


class AsyncSegmenter:
    """`source` on one worker thread: each step first takes the output that finished, then submits its own frame if
    the worker is free and `min_interval_s` has passed since the frame it took last (by their stamps), and returns
    the latest output as used on its frame (`source.reused`), or none while that is older than `max_age_s`. The
    worker also generates the rocks' stage-4 poses with `generate_poses` (the pipeline's), so that the branch adds
    next to nothing to the pipeline's thread. Only while no output has ever finished does a step wait (`wait_first`;
    False: no rocks then). The worker runs at niceness `worker_nice`, so it takes the CPU the pipeline leaves."""

    def __init__(self, source: RockSegmenter, generate_poses: GeneratePoses | None = None, wait_first: bool = True):
        self.source = source
        self.name = source.name
        self._generate_poses = generate_poses
        self._wait_first = wait_first
        self._executor: ThreadPoolExecutor | None = None
        self._future: Future[SourceRocks] | None = None
        self._latest: SourceRocks | None = None
        self._submitted_stamp: float | None = None  # of the last frame the worker took
        self._latest_stamp = 0.0  # of the frame `_latest` was made from
        self._too_old = False  # whether the last step found `_latest` older than `max_age_s`
        self._lock = threading.Lock()

    def _work(
        self,
        frame: Frame,
        cameras: tuple[CameraResult, ...],
        T_base_aux: np.ndarray,
        params: PipelineParams,
        keep_rock_points: Callable[[np.ndarray], np.ndarray] | None,
    ) -> SourceRocks:
        out = self.source.segment(frame, cameras, T_base_aux, params, keep_rock_points)
        if self._generate_poses is not None and self.name in params.pose_generation.sources:
            poses = self._generate_poses(self.name, out.rocks, params)
            out = dataclasses.replace(out, poses=poses, poses_params=params.pose_generation)
        return out

    def _collect(self) -> None:
        if self._future is not None and self._future.done():
            future, self._future = self._future, None
            self._latest = future.result()  # an exception in the worker surfaces here
            self._latest_stamp = self._submitted_stamp  # one frame in flight at a time: the last one taken

    def _due(self, stamp: float, min_interval_s: float) -> bool:
        """Whether a frame stamped `stamp` goes to the free worker: the first, one `min_interval_s` or more after the
        last it took, or one stamped at or before it (a source that started again, or a clock that stands still,
        which would otherwise keep the first output for ever)."""
        last = self._submitted_stamp
        # The tolerance keeps 10 Hz stamps (0.1 s apart in floating point) from missing an interval of 0.5 s.
        return last is None or stamp <= last or stamp - last >= min_interval_s - 1e-6

    def segment(
        self,
        frame: Frame,
        cameras: tuple[CameraResult, ...],
        T_base_aux: np.ndarray,
        params: PipelineParams,
        keep_rock_points: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> SourceRocks:
        schedule = params.image_segmentation
        if schedule.inference == "sync":
            return self.source.segment(frame, cameras, T_base_aux, params, keep_rock_points)
        with self._lock:
            self._collect()
            if self._future is None and self._due(frame.stamp, schedule.min_interval_s):
                self._submitted_stamp = frame.stamp
                if self._executor is None:
                    self._executor = ThreadPoolExecutor(
                        1,
                        thread_name_prefix=f"{self.name}-segmentation",
                        initializer=partial(lower_thread_priority, schedule.worker_nice),
                    )
                T = np.array(T_base_aux, np.float64)
                self._future = self._executor.submit(self._work, frame, cameras, T, params, keep_rock_points)
            if self._latest is None and self._wait_first:
                self._future.result()
                self._collect()
            if self._latest is None:
                return SourceRocks(())
            used = self.source.reused(self._latest, frame)
            return self._within_age(used, frame.stamp - self._latest_stamp, schedule.max_age_s)

    def _within_age(self, rocks: SourceRocks, age_s: float, max_age_s: float) -> SourceRocks:
        """`rocks`, made `age_s` before the step, as the step uses them: without rocks or poses (their details kept,
        for inspection) while older than `max_age_s`; said when that starts and when it ends."""
        too_old, said = age_s > max_age_s, ()
        if too_old != self._too_old:
            self._too_old = too_old
            if too_old:
                said = (
                    f"{self.name}: its latest rocks are {age_s:.1f} s old, over image_segmentation.max_age_s "
                    f"({max_age_s:g} s): stage 4 goes without them until newer ones finish",
                )
            else:
                said = (f"{self.name}: rocks {age_s:.1f} s old again, within image_segmentation.max_age_s: in use",)
        if too_old:
            return SourceRocks((), details=rocks.details, warnings=rocks.warnings + said)
        return dataclasses.replace(rocks, warnings=rocks.warnings + said)

    def reused(self, rocks: SourceRocks, frame: Frame) -> SourceRocks:
        return self.source.reused(rocks, frame)

    def close(self) -> None:
        """Stop the worker (waits for the run in flight)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
        self._future = None
        self._submitted_stamp = None
        self._too_old = False


def run_segmenters_asynchronously(pipeline: Pipeline, wait_first: bool = True) -> Callable[[], None]:
    """Put each of `pipeline`'s plug-in sources on a worker of its own (`AsyncSegmenter`), their poses generated by
    the pipeline's generator there; returns the call that stops the workers."""
    wrapped = tuple(AsyncSegmenter(s, pipeline.generate_poses, wait_first) for s in pipeline.segmenters)
    pipeline.segmenters = wrapped

    def close() -> None:
        for segmenter in wrapped:
            segmenter.close()

    return close


@dataclasses.dataclass(frozen=True)
class MaskUse:
    """How a step used the image branch's masks: their age, and whether stage 4 went without their rocks (the masks
    held rocks, but none reached stage 4: older than `max_age_s`)."""

    age_frames: int
    without_rocks: bool


def mask_use(result: Result) -> MaskUse | None:
    """The image branch's masks as `result`'s step used them; None where it had none."""
    details = result.segmentation_details.get(ImageSegmenter.name)
    if not isinstance(details, ImageSegmentationDetails) or details.masks is None:
        return None
    left_out = bool(details.rock_ids) and not result.rock_clouds.get(ImageSegmenter.name)
    return MaskUse(details.mask_age_frames, left_out)


def mask_use_stats(uses: Iterable[MaskUse | None]) -> dict[str, float] | None:
    """The masks' age over the steps that had them (mean, median, max) and the steps that went without their rocks;
    None where none had masks."""
    kept = [u for u in uses if u is not None and u.age_frames >= 0]
    if not kept:
        return None
    ages = np.array([u.age_frames for u in kept])
    return {
        "age_frames_mean": float(ages.mean()),
        "age_frames_p50": float(np.median(ages)),
        "age_frames_max": int(ages.max()),
        "steps_without_its_rocks": sum(u.without_rocks for u in kept),
    }


def mask_use_line(stats: dict[str, float], steps: int) -> str:
    """`mask_use_stats` as the line `bench` and `run` print."""
    return (
        f"image branch: the masks in use were {stats['age_frames_mean']:.1f} frames old on average "
        f"(median {stats['age_frames_p50']:g}, max {stats['age_frames_max']}); {stats['steps_without_its_rocks']} of "
        f"{steps} steps went without its rocks (older than image_segmentation.max_age_s)"
    )
