"""Stage 4 in a process of its own: the live loop's `--stage4-process`.

On a thread of the loop's process, stage 4 of frame t shares the GIL with stages 1-3 of frame t + 1. Here it runs in
a spawned process that holds its own copy of the pipeline (built by the same factory), so the only state it keeps,
stage 4's (the pose processor's tracks, the push watch, the site's numbers), lives there. Each step sends the frame's
`RocksStep` without the large intermediates stage 4 does not read (images, depth maps, the full clouds, the image
branch's masks) and gets back the fields of the `Result` that stage 4 set; visited poses reported since the last
step go with it. The measured gain and its spread are in docs/experiments/performance.md.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection

import numpy as np

from pipeline.config import PipelineParams
from pipeline.frames import Result
from pipeline.runner import Pipeline, RocksStep
from workbench.processes import process_cpu_s

# Result fields stage 4 never reads, sent empty: together most of a step's megabytes.
_NOT_SENT = {
    "cameras": (),
    "cloud_aux": np.zeros((0, 3), np.float32),
    "cloud_camera": np.zeros(0, np.int16),
    "cloud_workspace_aux": np.zeros((0, 3), np.float32),
    "cloud_scene_aux": np.zeros((0, 3), np.float32),
    "cloud_box_aux": np.zeros((0, 3), np.float32),
    "cloud_box_robot_free_aux": np.zeros((0, 3), np.float32),
    "segmentation_details": {},
}
_START_TIMEOUT_S = 300.0  # the factory loads the machine's meshes and slices, and imports JAX and Open3D
_CLOSE_TIMEOUT_S = 10.0


class Stage4Error(RuntimeError):
    """Stage 4 failed in its process (the message holds its traceback), or the process is gone."""


def _serve(make_pipeline: Callable[[], Pipeline], conn: Connection) -> None:
    """The process's loop: build the pipeline, then answer each (visited, rocks step, params) with the fields stage 4
    set, until None arrives or the pipe closes."""
    try:
        pipeline = make_pipeline()
    except Exception:
        conn.send(("error", f"stage 4's pipeline could not be built:\n{traceback.format_exc()}"))
        return
    conn.send(("ready", None))
    while True:
        try:
            message = conn.recv()
        except EOFError:
            return
        if message is None:
            return
        visited, rocks, params = message
        try:
            for position_base in visited:
                pipeline.pose_visited(position_base)
            # The poses' latency counts from the frame's start in the loop's process: perf_counter is the system's
            # monotonic clock, the same in both.
            result = pipeline.step_poses(rocks, params)
            sent = rocks.result
            changed = {
                f.name: getattr(result, f.name)
                for f in dataclasses.fields(Result)
                if getattr(result, f.name) is not getattr(sent, f.name)
            }
            conn.send(("ok", changed))
        except Exception:
            conn.send(("error", traceback.format_exc()))


class Stage4Process:
    """`step_poses` and `pose_visited` of a pipeline that `make_pipeline` (picklable: a module-level function or a
    partial of one) builds in a spawned process. The process starts at once; the first step waits until it is ready.
    Not thread-safe: the live loop calls `step_poses` from its stage-4 thread only, and `pose_visited` between steps
    (only queued here, sent with the next step)."""

    def __init__(self, make_pipeline: Callable[[], Pipeline]) -> None:
        context = multiprocessing.get_context("spawn")  # a fork would copy JAX's and Open3D's threads' locks
        self._conn, child = context.Pipe()
        self._process = context.Process(target=_serve, args=(make_pipeline, child), name="stage4", daemon=True)
        self._process.start()
        child.close()
        self._ready = False
        self._visited: list[np.ndarray] = []

    def _receive(self, timeout_s: float | None = None) -> object:
        if timeout_s is not None and not self._conn.poll(timeout_s):
            raise Stage4Error(f"stage 4's process gave no answer in {timeout_s:.0f} s")
        try:
            kind, value = self._conn.recv()
        except (EOFError, ConnectionError):
            raise self._ended() from None
        if kind == "error":
            raise Stage4Error(value)
        return value

    def _ended(self) -> Stage4Error:
        self._process.join(1.0)
        return Stage4Error(f"stage 4's process ended (exit code {self._process.exitcode})")

    def pose_visited(self, position_base: np.ndarray) -> None:
        """As `Pipeline.pose_visited`, taken in before the next step's stage 4."""
        self._visited.append(np.array(position_base, np.float64))

    def step_poses(self, rocks_step: RocksStep, params: PipelineParams) -> Result:
        """As `Pipeline.step_poses` (with the pipeline's own processor), computed in the process."""
        if not self._ready:
            self._receive(_START_TIMEOUT_S)
            self._ready = True
        result = rocks_step.result
        sent = dataclasses.replace(
            rocks_step,
            result=dataclasses.replace(result, **_NOT_SENT),
            sources={name: dataclasses.replace(s, details=None) for name, s in rocks_step.sources.items()},
        )
        visited, self._visited = self._visited, []
        try:
            self._conn.send((visited, sent, params))
        except (BrokenPipeError, ConnectionError):
            raise self._ended() from None
        return dataclasses.replace(result, **self._receive())

    def cpu_s(self) -> float | None:
        """The process's CPU time so far [s] (`process_cpu_s`)."""
        return process_cpu_s(self._process)

    def close(self) -> None:
        """Stop the process (it finishes the step in hand first)."""
        try:
            self._conn.send(None)
        except (OSError, ValueError):
            pass
        self._process.join(_CLOSE_TIMEOUT_S)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(_CLOSE_TIMEOUT_S)
        self._conn.close()
