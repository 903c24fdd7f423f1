"""`workbench run`: a source through the pipeline to the Rerun sink (in a process of its own), and with `--serve` the
web viewer and the calibration and tuning app beside it."""

from __future__ import annotations

import datetime
import functools
import json
import signal
import threading
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from pipeline.config import PipelineParams, load_robot_calibration, parameter_changes
from pipeline.devices import describe_devices, devices_line, libraries_used
from pipeline.frames import Frame
from pipeline.rig import Rig
from workbench.files import write_yaml_atomic
from workbench.live.loop import run_loop
from workbench.live.segmenters import run_segmenters_asynchronously
from workbench.pipelines import make_pipeline
from workbench.processes import HandlesStopSignals
from workbench.sinks.bag import BagSink, output_stamps
from workbench.sinks.newest_only import NewestOnly
from workbench.sinks.observer_process import ObserverProcess, ObserverProcessError
from workbench.sinks.rerun.viewer import url_at_frame
from workbench.sources import SourceArgs, SourceError, ros2_domain

APP_ID = "hammer_workbench"  # the Rerun application of every run
PROGRESS_EVERY_S = 5.0  # a long run says how it goes at least this often


def _min_interval_s(max_hz: float) -> float:
    """A rate bound [Hz] as the least interval between frames [s]; 0 (no bound) stays 0. The CLI refuses negatives."""
    return 1.0 / max_hz if max_hz else 0.0


def run_live(
    source_args: SourceArgs,
    pipeline_params: PipelineParams,
    rrd: Path,
    rig: Rig,
    calibration: Path | None = None,
    cameras: Path | None = None,
    params_file: Path | None = None,
    serve: bool = False,
    gui_port: int = 8080,
    out_bag: Path | None = None,
    image_branch: bool = False,
    overlap: bool = True,
    out: str | None = None,
    rrd_part_frames: int = 0,
    record: bool = True,
    live_view_max_hz: float = 10.0,
    record_bulk_max_hz: float = 0.0,
) -> int:
    """Run the live loop (see `workbench run --help` for the arguments); 0 when at least one frame went through.
    Without `record` no Rerun sink is started (`serve` needs one)."""
    if serve and not record:
        raise ValueError("run_live: serve needs the Rerun sink (record)")
    from workbench.sinks.rerun.payload import SinkFeed
    from workbench.sinks.rerun.sink import RerunSink

    # A device that is not here stops the run now, before anything is written.
    devices = describe_devices(pipeline_params.compute.device, libraries_used(image_branch))
    desc = rig.machine_description()
    robot_calibration = load_robot_calibration(calibration) if calibration else rig.robot_calibration()
    frame_source = source_args.open(rig, cameras)
    # Made first, so that an output bag that exists already stops the run before anything is written.
    out_sink = BagSink(out_bag, desc.base_frame, output_stamps(frame_source)) if out_bag else None
    ros2_sink = None
    if out is not None:
        from workbench.ros.dds import participant
        from workbench.sinks.ros2 import Ros2Sink

        domain = ros2_domain(out) if out != "ros2" else source_args.ros2_domain
        if out != "ros2" and not out.startswith("ros2:"):
            raise SourceError(f"--out {out!r}: expected ros2 or ros2:DOMAIN")
        network = participant(domain, source_args.ros_localhost)
        ros2_sink = Ros2Sink(network, desc.base_frame, output_stamps(frame_source), frame_source)
    pipeline = make_pipeline(rig, robot_calibration, image_branch=image_branch)
    # The parameters the run steps with: the given ones, the rig's workspace and ROIs where they leave them out.
    pipeline_params = pipeline.effective_params(pipeline_params)
    # Every run writes the parameters it resolved next to its outputs, so a recording can be reproduced.
    write_yaml_atomic(rrd.with_suffix(".params.yaml"), pipeline_params)
    stop_segmenters = run_segmenters_asynchronously(pipeline)
    # The sink runs in a process of its own (workbench/sinks/observer_process.py): on a thread here its Python side
    # would hold the GIL the pipeline's step needs. Served, the live view has a sink of its own, fed the newest
    # frame only, so that a viewer that reads slowly holds up neither the loop nor the recording (NewestOnly).
    # Both run on the time the pipeline leaves; the recording's queue still holds the loop to its pace, so no frame
    # goes unlogged.
    sink_args = dict(
        urdf_path=desc.urdf,
        joint_names=desc.joint_names,
        camera_names=list(getattr(frame_source, "camera_names", rig.camera_names)),
        T_base_aux=robot_calibration.T_base_aux,
        t_max=pipeline_params.prioritisation.t_max,
        focus_base=pipeline.grizzly.T_base_grizzly[:3, 3] if pipeline.grizzly is not None else None,
        idle=True,
    )
    sink = (
        None
        if not record
        else ObserverProcess(RerunSink, APP_ID, rrd, rrd_part_frames=rrd_part_frames, name="rerun-sink", **sink_args)
    )
    try:
        live = (
            None
            if not serve
            else ObserverProcess(
                RerunSink, APP_ID, None, serve=True, name="rerun-live", share=("viewer_url",), **sink_args
            )
        )
    except BaseException:  # e.g. no viewer on this machine: the recording, begun, is still finished
        if sink is not None:
            sink.close()
        raise
    live_feed = (
        None
        if live is None
        else NewestOnly(
            SinkFeed(live.method("log_frame")),
            "the Rerun live view",
            _min_interval_s(live_view_max_hz),
        )
    )
    app = None
    # From here on the recording is finished however the run ends (the sink's close() in the finally).
    try:
        viewer_url = live.attributes["viewer_url"] if live is not None else None
        if viewer_url:
            print(f"Rerun web viewer: {viewer_url}", flush=True)
        frames_in = frame_source
        if cameras is not None and source_args.bag is None and not source_args.ros2:  # those apply it themselves
            from pipeline.calibration import load_camera_calibration
            from workbench.calibrate import calibrated_frames

            frames_in = calibrated_frames(frame_source, load_camera_calibration(cameras))

        feed = [SinkFeed(sink.method("log_frame"), _min_interval_s(record_bulk_max_hz))] if sink is not None else []
        observers, current_params = feed + ([live_feed] if live_feed is not None else []), (lambda: pipeline_params)
        if out_sink is not None:
            observers.append(out_sink.log_frame)
        if ros2_sink is not None:
            observers.append(ros2_sink.log_frame)
        if serve:
            # The app's Tuning and ROI tabs change the parameters the loop reads at the next frame.
            from calibration_gui import ParamStore
            from workbench.calibrate import start_gui_for_run

            store = ParamStore(pipeline_params)
            sink.call("log_params", pipeline_params)
            store.on_change.append(sink.method("log_params"))
            live_feed.submit(live.method("log_params"), pipeline_params)
            store.on_change.append(lambda params: live_feed.submit(live.method("log_params"), params))
            store.on_change.append(ParamsHistory(rrd.with_suffix(".params-history.jsonl"), pipeline_params))
            app = start_gui_for_run(
                frame_source,
                pipeline.robot,
                desc.urdf,
                robot_calibration,
                store,
                params=params_file or rrd.with_suffix(".params.yaml"),
                cameras=cameras,
                port=gui_port,
            )
            app.rerun_link = functools.partial(url_at_frame, viewer_url) if viewer_url else None
            print(f"calibration and tuning app: {app.url}", flush=True)
            observers.append(app.observe)
            current_params = store.get
        # Each observer runs on a thread beside the pipeline (run_loop), the sink's work in its process: the loop's
        # rate is that of the slowest.
        helpers = {"the Rerun sink": sink, "the Rerun live view": live}
        cpu_start = {name: helper.cpu_s() for name, helper in helpers.items() if helper is not None}
        # Who reports visited poses: the source (a machine's controller on ROS 2 or in a bag, the simulator's
        # strike cycle) and the app's "mark visited".
        reporters = [r for r in (getattr(frame_source, "take_visited", None), app and app.take_visited) if r]

        def before_poses(frame: Frame) -> None:
            for take_visited in reporters:
                for position_base in take_visited(frame):
                    pipeline.pose_visited(position_base)

        try:
            # Once stopped, the loop waits for the sink's frames in hand: no pipeline is left to leave time to.
            with StopOnSignal(frame_source, on_stop=sink and sink.stop_idling) as stopper:
                summary = run_loop(
                    stopper.frames(frames_in),
                    pipeline,
                    current_params,
                    observers,
                    overlap=overlap,
                    before_poses=before_poses,
                    progress_every_s=PROGRESS_EVERY_S,
                )
        finally:
            if out_sink is not None:  # also when a bag became unreadable part way: the outputs so far are kept
                out_sink.close()
            if ros2_sink is not None:
                ros2_sink.close()
        for name, start in cpu_start.items():
            end = helpers[name].cpu_s()
            if start is not None and end is not None:
                summary.helper_cpu_s[name] = end - start
        print(f"source: {frame_source.name}")
        print(devices_line(devices))
        source_lines = getattr(frame_source, "summary_lines", list)()
        sink_lines = ros2_sink.summary_lines() if ros2_sink is not None else []
        if live_feed is not None:
            sink_lines.append(f"the Rerun live view: {live_feed.sent} frames sent, {live_feed.skipped} skipped")
        for line in summary.lines() + source_lines + sink_lines:
            print(line)
        if out_sink is not None:
            print(f"output bag: {out_sink.path} ({out_sink.frames} frames)")
        if serve and not stopper.requested.is_set():
            print("serving; press Ctrl-C to stop", flush=True)
            with StopOnSignal(None, "stopping") as waiting:
                while not waiting.requested.wait(0.5):
                    pass
    finally:
        stop_segmenters()
        if sink is not None:
            sink.close()
        if live is not None:
            close_live_view(live, live_feed)
        if app is not None:
            app.stop()
    if not record:
        print("recording: none (--no-record)")
    else:
        notes = [f"a part every {rrd_part_frames} frames"] if rrd_part_frames else []
        notes += [f"images, maps and clouds at most {record_bulk_max_hz:g} Hz"] if record_bulk_max_hz else []
        path = rrd.with_name(f"{rrd.stem}-*{rrd.suffix}") if rrd_part_frames else rrd
        print(f"recording: {path}" + (f" ({'; '.join(notes)})" if notes else ""))
    return 0 if summary.frames_ok else 1


def close_live_view(live: ObserverProcess, feed: NewestOnly, timeout_s: float = 5.0) -> None:
    """Close the live view's feed and sink in order where each finishes within `timeout_s`, else kill the sink: a
    viewer that reads slowly or no more holds up a call, and the sink's flush to it, for a minute or for good
    (docs/experiments/browser.md), and nothing of the live view needs keeping (the recording has every frame)."""
    if not feed.close(timeout_s):
        live.kill()
        problem = "its feed did not finish its last frame"
    else:
        try:
            live.close(timeout_s=timeout_s, call_timeout_s=timeout_s)
            return
        except ObserverProcessError as e:  # its close overran and the sink was killed, or the close raised
            problem = str(e)
    print(f"the Rerun live view: not closed in order ({problem}); stopped, {feed.skipped} frames skipped")


class ParamsHistory:
    """A ParamStore callback that appends each applied change to the run's parameters history, one JSON line per
    change beside the recording: {"time": ISO 8601, "changes": [{"path", "old", "new"}, ...]} (the run's
    `.params.yaml` holds the parameters it started with)."""

    def __init__(self, path: Path, start: PipelineParams) -> None:
        self.path, self._previous = Path(path), start

    def __call__(self, params: PipelineParams) -> None:
        changes = parameter_changes(self._previous, params)
        self._previous = params
        if not changes:
            return
        line = {
            "time": datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds"),
            "changes": [{"path": path, "old": old, "new": new} for path, old, new in changes],
        }
        with open(self.path, "a", encoding="utf-8") as f:  # one line per change: an append that stops leaves the rest
            f.write(json.dumps(line) + "\n")


class StoppableFrames:
    """`frames` until `requested` is set; a live source's `latest_only` is kept, so that the loop still takes its
    frames as they come instead of reading ahead."""

    def __init__(self, frames: Iterable[Frame], requested: threading.Event) -> None:
        self._frames, self._requested = frames, requested
        self.latest_only = getattr(frames, "latest_only", False)

    def __iter__(self) -> Iterator[Frame]:
        for frame in self._frames:
            if self._requested.is_set():
                return
            yield frame


class StopOnSignal(HandlesStopSignals):
    """While in the block, Ctrl-C (SIGINT) or SIGTERM ends the run after the frames in hand, so that it finishes
    its recording and prints its summary: the frames stop coming (`frames`), a live source stops receiving (its
    `stop()`), and `on_stop()` is called. A second Ctrl-C interrupts at once. Only on the main thread (where Python
    delivers signals)."""

    def __init__(
        self,
        source: object,
        stopping: str = "stopping after the frames in hand",
        on_stop: Callable[[], object] | None = None,
    ) -> None:
        self.requested = threading.Event()
        self.stopping = stopping
        self._on_stop = [f for f in (getattr(source, "stop", None), on_stop) if f is not None]

    def frames(self, frames: Iterable[Frame]) -> StoppableFrames:
        return StoppableFrames(frames, self.requested)

    def _handle(self, signum: int, _frame: object) -> None:
        if self.requested.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested.set()
        print(f"{signal.Signals(signum).name}: {self.stopping}", flush=True)
        for stop in self._on_stop:
            stop()
