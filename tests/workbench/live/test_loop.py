import gc
import threading
import time
from typing import ClassVar

import numpy as np
import pytest

from pipeline.config import PipelineParams
from pipeline.frames import CameraFrame, Frame
from workbench.live.host import cpu_ticks, steal_pct
from workbench.live.loop import RunSummary, ThreadedObserver, read_ahead, run_loop
from workbench.live.segmenters import MaskUse


def frames(n):
    for i in range(n):
        cam = CameraFrame(
            "left", np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.float32), np.eye(3), np.eye(4), 0.1 * i
        )
        yield Frame(i, 0.1 * i, (cam,), np.zeros(4))


class Stepped(int):
    """A step's stand-in Result: the frame's index, with the warnings the pipeline's guards gave at it."""

    warnings: tuple[str, ...] = ()
    guards: tuple = ()
    segmentation_details: ClassVar[dict] = {}  # no image branch


class FailsOnFrame:
    """Stands in for the Pipeline: stages 1-3 give the frame index and stage 4 passes it on; stages 1-3 raise on one
    frame as a corrupt input would, stage 4 on another."""

    def __init__(self, bad_index, bad_stage4_index=-1):
        self.bad_index, self.bad_stage4_index = bad_index, bad_stage4_index
        self.params_seen = []
        self.stage4_params_seen = []

    def step_rocks(self, frame, params):
        self.params_seen.append(params)
        if frame.index == self.bad_index:
            raise ValueError("depth map is all NaN")
        return Stepped(frame.index)

    def step_poses(self, rocks, params):
        self.stage4_params_seen.append(params)
        if rocks == self.bad_stage4_index:
            raise FloatingPointError("IK diverged")
        return rocks

    def step(self, frame, params):
        return self.step_poses(self.step_rocks(frame, params), params)


@pytest.mark.parametrize("overlap", [True, False])
def test_loop_survives_a_bad_frame_and_says_so(caplog, overlap):
    observed = []
    summary = run_loop(frames(5), FailsOnFrame(2), PipelineParams, [lambda f, r: observed.append(r)], overlap=overlap)
    assert observed == [0, 1, 3, 4]
    assert (summary.frames_ok, summary.frames_failed) == (4, 1)
    assert "frame 2: ValueError: depth map is all NaN" in summary.errors[0]
    assert "frame 2" in caplog.text
    assert any("1 failed" in line for line in summary.lines())


def test_the_guards_warnings_reach_the_summary_with_their_frame(caplog):
    class Warns(FailsOnFrame):
        def step_rocks(self, frame, params):
            stepped = Stepped(frame.index)
            stepped.warnings = ("the rocks cloud has been empty for 5 frames (since frame 0)",) * (frame.index == 2)
            return stepped

    summary = run_loop(frames(4), Warns(-1), PipelineParams)
    assert summary.warnings == ["frame 2: the rocks cloud has been empty for 5 frames (since frame 0)"]
    assert "warning: frame 2: the rocks cloud has been empty for 5 frames (since frame 0)" in summary.lines()
    assert "frame 2: the rocks cloud" in caplog.text


def test_a_camera_left_out_is_said_when_it_starts_and_when_it_ends_not_at_every_frame(caplog):
    from pipeline.plausibility import Finding

    bumped = Finding("robot_model", "right", "12.0 % of the robot's pixels see through the model")

    class LeavesOut(FailsOnFrame):
        def step_rocks(self, frame, params):
            stepped = Stepped(frame.index)
            if 1 <= frame.index <= 3:
                stepped.guards = (bumped,)
                stepped.warnings = (bumped.left_out(), "the rocks cloud is empty")
            return stepped

    caplog.set_level("INFO", logger="workbench")
    summary = run_loop(frames(6), LeavesOut(-1), PipelineParams, overlap=False)
    assert len(summary.warnings) == 6  # the summary keeps every frame's
    said = [r.getMessage() for r in caplog.records if "right" in r.getMessage()]
    assert said == [f"frame 1: {bumped.left_out()}", "frame 4: right back: robot_model passes again"]
    assert sum("the rocks cloud is empty" in r.getMessage() for r in caplog.records) == 3  # other warnings: each


@pytest.mark.parametrize("overlap", [True, False])
def test_a_stage4_failure_fails_its_frame_only_and_frames_leave_in_order(overlap):
    observed = []
    pipeline = FailsOnFrame(1, bad_stage4_index=3)
    summary = run_loop(frames(6), pipeline, PipelineParams, [lambda f, r: observed.append(r)], overlap=overlap)
    assert observed == [0, 2, 4, 5]
    assert (summary.frames_ok, summary.frames_failed) == (4, 2)
    assert summary.errors == ["frame 1: ValueError: depth map is all NaN", "frame 3: FloatingPointError: IK diverged"]
    assert len(summary.done_at_s) == 6 and summary.done_at_s == sorted(summary.done_at_s)


@pytest.mark.parametrize("overlap", [True, False])
def test_params_are_read_every_frame_and_both_stages_of_a_frame_get_the_same(overlap):
    versions = iter(range(100))
    pipeline = FailsOnFrame(-1)
    run_loop(frames(3), pipeline, lambda: next(versions), overlap=overlap)
    assert pipeline.params_seen == pipeline.stage4_params_seen == [0, 1, 2]


@pytest.mark.parametrize("overlap", [True, False])
def test_a_source_failing_part_way_raises_after_every_frame_before_it_was_observed(overlap):
    def source():
        yield from frames(3)
        raise OSError("recording truncated")

    observed = []
    with pytest.raises(OSError, match="truncated"):
        run_loop(source(), FailsOnFrame(-1), PipelineParams, [lambda f, r: observed.append(r)], overlap=overlap)
    assert observed == [0, 1, 2]


def test_an_interrupt_in_stage4_stops_the_loop_once_and_leaves_no_thread():
    class Interrupted(FailsOnFrame):
        def step_poses(self, rocks, params):
            if rocks == 1:
                raise KeyboardInterrupt
            return super().step_poses(rocks, params)

    observed = []
    with pytest.raises(KeyboardInterrupt):
        run_loop(frames(4), Interrupted(-1), PipelineParams, [lambda f, r: observed.append(r)])
    assert observed == [0]
    assert not [t for t in threading.enumerate() if t.name.startswith(("stage4", "observer-"))]


def test_stage4_of_a_frame_runs_beside_stages_1_to_3_of_the_next():
    """Frame k's stage 4 can wait for frame k + 1's stages 1-3 to start: impossible if one ran after the other."""
    started = [threading.Event() for _ in range(4)]
    overlapped = []

    class SignalsStages(FailsOnFrame):
        def step_rocks(self, frame, params):
            started[frame.index].set()
            return super().step_rocks(frame, params)

        def step_poses(self, rocks, params):
            if rocks + 1 < len(started):
                overlapped.append(started[rocks + 1].wait(timeout=5.0))
            return super().step_poses(rocks, params)

    summary = run_loop(frames(4), SignalsStages(-1), PipelineParams)
    assert overlapped == [True, True, True] and summary.frames_ok == 4


def test_failing_observer_does_not_stop_the_loop():
    def observer(frame, result):
        if frame.index == 0:
            raise RuntimeError("viewer went away")

    summary = run_loop(frames(3), FailsOnFrame(-1), PipelineParams, [observer])
    assert (summary.frames_ok, summary.frames_failed) == (2, 1)


def test_observers_get_every_frame_in_order_even_when_slower_than_the_pipeline():
    observed = []

    def slow_observer(frame, result):
        time.sleep(0.01)  # slower than the stub's steps: the queue fills and the loop waits instead of dropping
        observed.append(result)

    summary = run_loop(frames(12), FailsOnFrame(-1), PipelineParams, [slow_observer], max_pending=1)
    assert observed == list(range(12))
    assert (summary.frames_ok, summary.frames_failed) == (12, 0)
    assert summary.rate_hz > 0 and any("loop rate" in line and "Hz" in line for line in summary.lines())


def test_observer_runs_beside_the_pipeline():
    """Frame k's observer can wait for the step of frame k + 1: impossible if it ran in the pipeline's thread."""
    stepped = [threading.Event() for _ in range(4)]
    overlapped = []

    class SignalsSteps(FailsOnFrame):
        def step_poses(self, rocks, params):
            stepped[rocks].set()
            return super().step_poses(rocks, params)

    def observer(frame, result):
        if frame.index + 1 < len(stepped):
            overlapped.append(stepped[frame.index + 1].wait(timeout=5.0))

    run_loop(frames(4), SignalsSteps(-1), PipelineParams, [observer])
    assert overlapped == [True, True, True]


def test_an_observer_failure_on_the_worker_is_counted_per_frame_and_the_loop_goes_on(caplog):
    observed = []

    def observer(frame, result):
        if frame.index in (1, 3):
            raise RuntimeError("disk full")
        observed.append(frame.index)

    summary = run_loop(frames(6), FailsOnFrame(-1), PipelineParams, [observer, lambda f, r: None])
    assert observed == [0, 2, 4, 5]
    assert (summary.frames_ok, summary.frames_failed) == (4, 2)
    assert summary.errors == [f"frame {i}: observer: RuntimeError: disk full" for i in (1, 3)]
    assert "frame 3: observer" in caplog.text


def test_two_observers_failing_on_one_frame_count_it_once():
    def fails(frame, result):
        raise RuntimeError("no")

    summary = run_loop(frames(2), FailsOnFrame(-1), PipelineParams, [fails, fails])
    assert (summary.frames_ok, summary.frames_failed, len(summary.errors)) == (0, 2, 4)


def test_close_drains_the_queue():
    release = threading.Event()
    observed = []

    def observer(frame, result):
        release.wait(timeout=5.0)
        observed.append(frame.index)

    worker = ThreadedObserver(observer, max_pending=3)
    for frame in frames(3):
        worker(frame, None)  # the first is being observed, two wait in the queue: nothing blocks
    assert observed == []
    release.set()
    worker.close()
    assert observed == [0, 1, 2]
    assert worker.failures() == []
    worker.close()  # twice is fine
    with pytest.raises(RuntimeError, match="after close"):
        worker(next(frames(1)), None)


def test_the_source_is_read_ahead_of_the_pipeline():
    """Frame 0's step can wait for frame 1 to be read: impossible if the source were read in the pipeline's thread."""
    read = [threading.Event() for _ in range(3)]
    waited = []

    def source():
        for frame in frames(3):
            read[frame.index].set()
            yield frame

    class WaitsForTheNextRead(FailsOnFrame):
        def step_rocks(self, frame, params):
            if frame.index + 1 < len(read):
                waited.append(read[frame.index + 1].wait(timeout=5.0))
            return super().step_rocks(frame, params)

    summary = run_loop(source(), WaitsForTheNextRead(-1), PipelineParams)
    assert waited == [True, True] and summary.frames_ok == 3


def test_a_source_error_is_raised_where_its_frame_would_have_come():
    def source():
        yield from frames(2)
        raise OSError("recording truncated")

    got = []
    with pytest.raises(OSError, match="truncated"):
        for frame in read_ahead(source()):
            got.append(frame.index)
    assert got == [0, 1]


def test_stopping_early_stops_the_reader():
    """Once the consumer stops, the reader's thread ends (it notices within 0.1 s) instead of waiting forever for
    room in the full queue, and the source is not read further."""
    producers: set[threading.Thread] = set()
    produced = []

    def source():
        for frame in frames(100):
            producers.add(threading.current_thread())
            produced.append(frame.index)
            yield frame

    reader = read_ahead(source(), max_pending=2)
    assert next(reader).index == 0
    reader.close()
    (producer,) = producers
    producer.join(timeout=2.0)
    assert not producer.is_alive(), "the reader's thread still runs after the consumer stopped"
    assert len(produced) <= 4


class SlowFirstStep(FailsOnFrame):
    """The first step takes long, as the one that compiles the JAX kernels does."""

    def step_rocks(self, frame, params):
        time.sleep(0.5 if frame.index == 0 else 0.01)
        return super().step_rocks(frame, params)


def test_the_steady_rate_leaves_the_warm_up_frames_out():
    summary = run_loop(frames(12), SlowFirstStep(-1), PipelineParams)
    assert len(summary.done_at_s) == 12 and summary.done_at_s[0] >= 0.5
    assert summary.rate_hz < 12 / 0.6  # the whole run pays for the slow first step
    assert summary.steady_rate_hz() > 30.0  # 10 frames of ~10 ms after it
    assert summary.steady_rate_hz(warmup=12) is None
    assert any("after the first 2 frames" in line for line in summary.lines())


def test_what_the_first_step_leaves_is_frozen_out_of_the_collector():
    class Remembers(FailsOnFrame):
        def step_rocks(self, frame, params):
            self.kept = [object() for _ in range(1000)]  # long-lived objects, as a first step's compilation leaves
            return super().step_rocks(frame, params)

    gc.unfreeze()
    try:
        pipeline = Remembers(-1)
        run_loop(frames(3), pipeline, PipelineParams)
        assert gc.get_freeze_count() >= 1000
    finally:
        gc.unfreeze()


def test_the_summary_says_how_busy_the_cores_were_and_what_the_hypervisor_took():
    summary = RunSummary(wall_s=10.0, cpu_s=13.0, helper_cpu_s={"the Rerun sink": 4.0}, steal_pct=12.5)
    assert summary.cpu_line(2) == (
        "CPU: 1.70 of 2 cores busy (this process 1.30, the Rerun sink 0.40); "
        "the hypervisor took 12.5 % of the cores' time (steal)"
    )
    assert summary.cpu_line(2) in summary.lines()
    assert "hypervisor" not in RunSummary(wall_s=1.0, cpu_s=0.5).cpu_line(2)  # where the OS does not say


def test_steal_is_the_share_of_the_ticks_between_two_readings():
    assert steal_pct((100, 1000), (150, 2000)) == pytest.approx(5.0)
    assert steal_pct(None, (150, 2000)) is None and steal_pct((100, 1000), (100, 1000)) is None
    ticks = cpu_ticks()
    if ticks is not None:  # Linux
        steal, total = ticks
        assert 0 <= steal <= total


def test_the_loop_counts_its_process_cpu_time():
    class Busy(FailsOnFrame):
        def step_rocks(self, frame, params):
            end = time.process_time() + 0.02
            while time.process_time() < end:
                pass
            return super().step_rocks(frame, params)

    summary = run_loop(frames(10), Busy(-1), PipelineParams)
    assert summary.cpu_s >= 0.2 and summary.cpu_s <= summary.wall_s * 3


@pytest.mark.parametrize("overlap", [True, False])
def test_before_poses_gets_each_frame_before_its_stage4_and_never_beside_one(overlap):
    calls = []

    class Recording(FailsOnFrame):
        def step_poses(self, rocks, params):
            calls.append(("stage4", int(rocks)))
            return super().step_poses(rocks, params)

    def before(frame):
        calls.append(("before", frame.index))

    run_loop(frames(4), Recording(-1), PipelineParams, overlap=overlap, before_poses=before)
    assert calls == [(kind, i) for i in range(4) for kind in ("before", "stage4")]


def test_progress_is_logged_at_most_as_often_as_asked(caplog):
    class Slow(FailsOnFrame):
        def step_rocks(self, frame, params):
            time.sleep(0.05)
            return super().step_rocks(frame, params)

    caplog.set_level("INFO", logger="workbench")
    run_loop(frames(10), Slow(-1), PipelineParams, progress_every_s=0.2)
    lines = [r.getMessage() for r in caplog.records if "Hz over the last" in r.getMessage()]
    assert 1 <= len(lines) <= 3 and all(" ok, 0 failed" in line for line in lines)
    caplog.clear()
    run_loop(frames(3), Slow(-1), PipelineParams)
    assert not [r for r in caplog.records if "Hz over the last" in r.getMessage()]


def test_the_summary_says_how_old_the_image_masks_in_use_were():
    assert not any("image branch" in line for line in RunSummary(masks=[None, None]).lines())  # no branch
    uses = [MaskUse(1, False), MaskUse(2, False), None, MaskUse(6, True)]
    line = next(line for line in RunSummary(masks=uses).lines() if "image branch" in line)
    assert "3.0 frames old on average (median 2, max 6); 1 of 4 steps went without its rocks" in line
