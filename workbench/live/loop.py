"""The live loop: frames from a source through the pipeline to the observers, surviving bad frames.

The source (rendering, reading a recording) and the observers (the Rerun sink) run beside the pipeline, each on its
own thread, so reading frame t + 1 and logging frame t - 1 overlap the step of frame t instead of adding to it: the
loop runs at the pace of the slowest of the three, not of their sum (where there are cores for them). The pipeline
itself runs in two such stages, as the paper's ROS nodes run side by side: stage 4 of frame t (`Pipeline.step_poses`)
on a thread of its own while stages 1-3 of frame t + 1 (`Pipeline.step_rocks`) run on the loop's.
"""

from __future__ import annotations

import gc
import logging
import os
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from pipeline.config import PipelineParams
from pipeline.frames import Frame, Result
from pipeline.plausibility import ImplausibleFrame
from pipeline.runner import Pipeline, RocksStep
from workbench.live.host import cpu_ticks, steal_pct, steal_phrase
from workbench.live.segmenters import MaskUse, mask_use, mask_use_line, mask_use_stats

log = logging.getLogger("workbench")

Observer = Callable[[Frame, Result], None]
STEADY_WARMUP = 2  # frames left out of the steady rate, as `workbench bench` leaves them out


@dataclass(frozen=True)
class ObserverFailure:
    """An exception an observer raised on one frame, reported on the pipeline's thread after the fact."""

    frame_index: int
    error: Exception


class ThreadedObserver:
    """Calls `observe(frame, result)` on a worker thread, in order, for every frame handed to it.

    The queue between the two threads is bounded: when the observer falls behind, the pipeline's thread waits for
    room, so a recording written to a file never loses a frame (the loop slows to the observer's pace instead).
    An exception from `observe` does not stop the worker; it is kept for `failures()`. `close()` waits until every
    frame handed over has been observed.
    """

    def __init__(self, observe: Observer, max_pending: int = 2, name: str = "observer") -> None:
        self._observe = observe
        self._queue: queue.Queue[tuple[Frame, Result] | None] = queue.Queue(max_pending)
        self._failures: list[ObserverFailure] = []
        self._lock = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(target=self._work, name=name, daemon=True)
        self._thread.start()

    def __call__(self, frame: Frame, result: Result) -> None:
        if self._closed:
            raise RuntimeError("ThreadedObserver: called after close()")
        self._queue.put((frame, result))

    def _work(self) -> None:
        while (item := self._queue.get()) is not None:
            frame, result = item
            try:
                self._observe(frame, result)
            except Exception as e:  # reported per frame by the loop; the worker keeps observing
                with self._lock:
                    self._failures.append(ObserverFailure(frame.index, e))

    def failures(self) -> list[ObserverFailure]:
        """The failures since the last call, oldest first."""
        with self._lock:
            out, self._failures = self._failures, []
        return out

    def close(self) -> None:
        """Observe every frame still queued, then stop the worker. Safe to call twice."""
        if not self._closed:
            self._closed = True
            self._queue.put(None)
        self._thread.join()


_END = object()  # what the source's thread queues after its last frame


def read_ahead(source: Iterable[Frame], max_pending: int = 2) -> Iterator[Frame]:
    """The frames of `source`, produced on a worker thread at most `max_pending` ahead of the consumer.

    An exception from the source is raised here, in the consumer, where its frame would have come. When the
    consumer stops early the worker stops after the frame it is producing.
    """
    pending: queue.Queue[object] = queue.Queue(max_pending)
    stop = threading.Event()

    def hand_over(item: object) -> bool:
        while not stop.is_set():
            try:
                pending.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for frame in source:
                if not hand_over(frame):
                    return
        except Exception as e:  # re-raised in the consumer
            hand_over(e)
            return
        hand_over(_END)

    threading.Thread(target=produce, name="source", daemon=True).start()
    try:
        while (item := pending.get()) is not _END:
            if isinstance(item, Exception):
                raise item
            yield item  # type: ignore[misc]
    finally:
        stop.set()


def freeze_long_lived_objects() -> None:
    """Move every object alive now out of the cyclic garbage collector's reach (`gc.freeze`). Called once the first
    step has compiled the pipeline's kernels, when the process holds its long-lived objects (modules, JAX's caches,
    the models): a full collection then walks only what came after, instead of stalling the loop mid-run."""
    gc.freeze()


RESOURCE_SAMPLE_FRAMES = 500  # the run's memory and open files are sampled this often (and at its first frame)


def process_tree_resources() -> tuple[float, int] | None:
    """(RSS [MB], open file descriptors) of this process and its descendants, read from /proc; None without it."""
    try:
        parents = {}
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    stat = Path(f"/proc/{entry}/stat").read_text()
                except OSError:
                    continue
                parents[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
    except OSError:
        return None
    tree, frontier = {os.getpid()}, [os.getpid()]
    while frontier:
        children = [p for p, parent in parents.items() if parent in frontier and p not in tree]
        tree.update(children)
        frontier = children
    rss_pages, fds = 0, 0
    for pid in tree:
        try:
            rss_pages += int(Path(f"/proc/{pid}/statm").read_text().split()[1])
            fds += len(os.listdir(f"/proc/{pid}/fd"))
        except OSError:
            continue  # it ended meanwhile
    return rss_pages * os.sysconf("SC_PAGE_SIZE") / 2**20, fds


@dataclass
class RunSummary:
    frames_ok: int = 0
    frames_failed: int = 0
    step_s: list[float] = field(default_factory=list)  # per frame, from its stage 1 to the end of its stage 4
    source_s: list[float] = field(default_factory=list)  # time waiting for the source's next frame (read ahead)
    observer_wait_s: list[float] = field(default_factory=list)  # time waiting for room in the observers' queues
    wall_s: float = 0.0  # from the first frame asked for until the last one observed
    done_at_s: list[float] = field(default_factory=list)  # per frame, when its step ended (from the loop's start)
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # the steps' `Result.warnings`, each with its frame
    # Entry guard -> how often it fired: frames it refused and cameras it left out (pipeline/plausibility.py).
    guards: Counter[str] = field(default_factory=Counter)
    cpu_s: float = 0.0  # CPU time of this process (pipeline, source and observer threads) over `wall_s`
    helper_cpu_s: dict[str, float] = field(default_factory=dict)  # other processes' CPU time over it, by name
    steal_pct: float | None = None  # the share of the cores' time the hypervisor took over it (`cpu_ticks`)
    masks: list[MaskUse | None] = field(default_factory=list)  # per frame done, how it used the image masks
    # (frames done, RSS [MB] of this process and its children, their open files): at the first frame, every
    # RESOURCE_SAMPLE_FRAMES frames and at the end.
    resources: list[tuple[int, float, int]] = field(default_factory=list)

    @property
    def rate_hz(self) -> float:
        """Frames through the whole loop (source, pipeline, observers) per second of wall time."""
        frames = self.frames_ok + self.frames_failed
        return frames / self.wall_s if self.wall_s > 0 else 0.0

    def steady_rate_hz(self, warmup: int = STEADY_WARMUP) -> float | None:
        """`rate_hz` after the first `warmup` frames, whose steps compile the JAX kernels (seconds, the first time
        on a machine): frames from then on over the wall time from the end of the last warm-up step until the last
        frame was observed. None when the run has no frame after the warm-up."""
        if len(self.done_at_s) <= warmup:
            return None
        span = self.wall_s - (self.done_at_s[warmup - 1] if warmup else 0.0)
        return (len(self.done_at_s) - warmup) / span if span > 0 else None

    def lines(self) -> list[str]:
        def stats(xs: list[float]) -> str:
            if not xs:
                return "n/a"
            a = np.asarray(xs) * 1e3
            return f"median {np.median(a):.1f} ms, p95 {np.percentile(a, 95):.1f} ms"

        steady = self.steady_rate_hz()
        first = f"{self.done_at_s[0]:.1f} s" if self.done_at_s else "n/a"
        out = [
            f"frames: {self.frames_ok} ok, {self.frames_failed} failed",
            f"loop rate: {self.rate_hz:.2f} Hz ({self.frames_ok + self.frames_failed} frames in {self.wall_s:.1f} s)",
            f"loop rate after the first {STEADY_WARMUP} frames: "
            + (f"{steady:.2f} Hz" if steady is not None else "n/a")
            + f" (the first frame, which compiles the kernels, ended at {first})",
            f"pipeline step (stage 1 to the end of stage 4): {stats(self.step_s)}",
            f"waiting for the source (render/read, ahead): {stats(self.source_s)}",
            f"waiting for observers: {stats(self.observer_wait_s)}",
        ]
        if self.wall_s > 0:
            out.append(self.cpu_line(os.cpu_count() or 1))
        if len(self.resources) > 1:
            (n0, rss0, fds0), (n1, rss1, fds1) = self.resources[0], self.resources[-1]
            peak = max(r[1] for r in self.resources)
            out.append(
                f"memory: {rss0:.0f} MB at frame {n0}, {rss1:.0f} MB at frame {n1} (peak {peak:.0f} MB); "
                f"open files {fds0} -> {fds1} (this process and its children)"
            )
        if (masks := mask_use_stats(self.masks)) is not None:
            out.append(mask_use_line(masks, len(self.masks)))
        if self.guards:
            fired = ", ".join(f"{name} {n}" for name, n in self.guards.most_common())
            out.append(f"entry guards (frames refused or cameras left out): {fired}")
        out += [f"error: {e}" for e in self.errors[:5]]
        out += [f"warning: {w}" for w in self.warnings[:10]]
        if len(self.warnings) > 10:
            out.append(f"warning: ... and {len(self.warnings) - 10} more (the Rerun log has them all)")
        return out

    def cpu_line(self, cores: int) -> str:
        """How busy the machine's `cores` were, by process: where the total nears all of them, the loop's rate is
        bound by the CPU and the step slows as the processes take the cores from each other."""
        loads = {"this process": self.cpu_s / self.wall_s} | {k: v / self.wall_s for k, v in self.helper_cpu_s.items()}
        parts = ", ".join(f"{name} {load:.2f}" for name, load in loads.items())
        line = f"CPU: {sum(loads.values()):.2f} of {cores} cores busy ({parts})"
        if self.steal_pct is not None:
            line += f"; {steal_phrase(self.steal_pct)}"
        return line


def run_loop(
    source: Iterable[Frame],
    pipeline: Pipeline,
    params: Callable[[], PipelineParams],
    observers: Iterable[Observer] = (),
    max_pending: int = 2,
    overlap: bool = True,
    before_poses: Callable[[Frame], None] | None = None,
    progress_every_s: float = 0.0,
) -> RunSummary:
    """Step the pipeline on every frame; `params()` is read each frame so a GUI can swap parameters live.

    The source is read ahead (`read_ahead`), unless it is live (`latest_only`: it hands over its newest frame when
    asked, and reading ahead would only queue older ones), and each observer runs on its own `ThreadedObserver`,
    with at most `max_pending` frames queued on either side; the loop returns once every frame has been observed.
    A frame the pipeline or an observer cannot handle is reported, counted as failed and skipped: the loop keeps
    going. `before_poses(frame)` is called before each frame's stage 4, when no other stage 4 runs: where state
    that stage reads (a visited pose) may change. With `progress_every_s`, a line of progress (frames, failures, the
    rate over the last interval) is logged at most that often.

    With `overlap`, stage 4 of each frame runs on a thread of its own beside stages 1-3 of the next. Frames still
    leave in order, each with the Result `Pipeline.step` gives it: stage 4 of frame t needs nothing of stages 1-3 of
    frame t + 1, and its state (the pose processor's tracks) is stage 4's alone: more frames per second, each one
    later (docs/experiments/performance.md). Without `overlap`, each frame's `Pipeline.step` runs whole on the loop's
    thread.
    """
    summary = RunSummary()
    observer_failed: set[int] = set()  # so that two observers failing on one frame count it once
    left_out: set[tuple[str | None, str]] = set()  # (camera, guard) of the cameras the last frame left out

    def report(frame_index: int, what: str, e: Exception) -> None:
        message = f"frame {frame_index}: {what}{type(e).__name__}: {e}"
        summary.errors.append(message)
        log.warning("skipped %s", message)

    def collect(workers: list[ThreadedObserver]) -> None:
        """Observer failures arrive after their frame's step was counted ok: recount those frames as failed."""
        for worker in workers:
            for failure in worker.failures():
                report(failure.frame_index, "observer: ", failure.error)
                if failure.frame_index not in observer_failed:
                    observer_failed.add(failure.frame_index)
                    summary.frames_ok -= 1
                    summary.frames_failed += 1

    def failed(frame: Frame, e: Exception) -> None:
        summary.frames_failed += 1
        if isinstance(e, ImplausibleFrame):
            summary.guards.update(f.guard for f in e.findings)
        summary.done_at_s.append(time.perf_counter() - t_start)
        report(frame.index, "", e)

    def finish(frame: Frame, result: Callable[[], Result], t_started: float) -> None:
        """Get the frame's Result (on stage 4's thread, computing it) and hand it to the observers; a pipeline error
        fails the frame."""
        try:
            done = result()
        except Exception as e:  # the live loop must survive a bad frame and say so
            failed(frame, e)
            return
        t_done = time.perf_counter()
        summary.done_at_s.append(t_done - t_start)
        summary.step_s.append(t_done - t_started)
        summary.frames_ok += 1
        summary.masks.append(mask_use(done))
        summary.guards.update(f.guard for f in done.guards)
        # A camera left out is said when its guard first fails and when it passes again, not at every frame between
        # (the summary and the Rerun log keep every frame's).
        out_now = {f.left_out(): (f.camera, f.guard) for f in done.guards}
        for warning in done.warnings:
            summary.warnings.append(f"frame {frame.index}: {warning}")
            if out_now.get(warning) not in left_out:
                log.warning("frame %d: %s", frame.index, warning)
        for camera, guard in left_out - set(out_now.values()):
            log.info("frame %d: %s back: %s passes again", frame.index, camera, guard)
        left_out.clear()
        left_out.update(out_now.values())
        if summary.frames_ok == 1:
            freeze_long_lived_objects()
        n_done = summary.frames_ok + summary.frames_failed
        if n_done % RESOURCE_SAMPLE_FRAMES == 1 and (sample := process_tree_resources()) is not None:
            summary.resources.append((n_done, *sample))
            log.info("frame %d: memory %.0f MB, %d open files (this process and its children)", frame.index, *sample)
        if progress_every_s > 0 and t_done - progress[0] >= progress_every_s:
            rate = (n_done - progress[1]) / (t_done - progress[0])
            log.info("frame %d: %d ok, %d failed, %.1f Hz over the last %.0f s", frame.index, summary.frames_ok,
                     summary.frames_failed, rate, t_done - progress[0])  # fmt: skip
            progress[:] = [t_done, n_done]
        for worker in workers:
            worker(frame, done)
        summary.observer_wait_s.append(time.perf_counter() - t_done)
        collect(workers)

    t_start, cpu_start, ticks_start = time.perf_counter(), time.process_time(), cpu_ticks()
    progress = [t_start, 0]  # when progress was last logged, and the frames done then
    workers = [ThreadedObserver(o, max_pending, f"observer-{i}") for i, o in enumerate(observers)]
    stage4 = ThreadPoolExecutor(1, thread_name_prefix="stage4") if overlap else None
    # The frame in stage 4: its step_poses and then its hand-over to the observers (`finish`) run on stage 4's
    # thread, so its outputs leave as soon as they are ready, even while the loop waits for the next frame.
    in_stage4: Future | None = None
    try:
        frames = iter(source) if getattr(source, "latest_only", False) else read_ahead(source, max_pending)
        while True:
            t0 = time.perf_counter()
            try:
                frame = next(frames)
            except StopIteration:
                break
            t1 = time.perf_counter()
            summary.source_s.append(t1 - t0)
            frame_params = params()
            if stage4 is None:
                if before_poses is not None:
                    before_poses(frame)
                finish(frame, partial(pipeline.step, frame, frame_params), t1)
                continue
            rocks: RocksStep | Exception
            try:
                rocks = pipeline.step_rocks(frame, frame_params)
            except Exception as e:  # reported once the frame before it has left, so that frames leave in order
                rocks = e
            if in_stage4 is not None:
                # Cleared first: an interrupt while it finishes must not have the `finally` wait for it again.
                previous, in_stage4 = in_stage4, None
                previous.result()  # `finish` reports a failure itself: this only waits (and holds the loop back)
            if isinstance(rocks, Exception):
                failed(frame, rocks)
                continue
            if before_poses is not None:
                before_poses(frame)
            in_stage4 = stage4.submit(finish, frame, partial(pipeline.step_poses, rocks, frame_params), t1)
    finally:
        # Also when the source fails part way (a truncated recording): the frame in stage 4 is still observed.
        if in_stage4 is not None:
            in_stage4.result()
        if stage4 is not None:
            stage4.shutdown(wait=True)
        for worker in workers:
            worker.close()
    collect(workers)
    summary.wall_s = time.perf_counter() - t_start
    summary.cpu_s = time.process_time() - cpu_start
    summary.steal_pct = steal_pct(ticks_start, cpu_ticks())
    n_done = summary.frames_ok + summary.frames_failed
    if summary.resources and summary.resources[-1][0] != n_done and (sample := process_tree_resources()) is not None:
        summary.resources.append((n_done, *sample))  # and at the end
    return summary
