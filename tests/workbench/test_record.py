"""`workbench record` (workbench/record.py): a bag by suffix or flag, a recording folder otherwise; a signal stops it
with every frame completed before it kept, in each format; and (slow) the simulator recorded to a bag and played
back giving the same outputs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.frames import CameraFrame, Frame
from workbench.record import record, record_bag, record_source
from workbench.ros import messages as m
from workbench.sim.source import default_rig
from workbench.sinks.bag import BagSink, output_stamps, read_output_bag
from workbench.sources.bag import open_bag_source

LAB = default_rig()


@pytest.mark.slow
def test_record_writes_a_bag_by_suffix_or_flag_and_a_recording_folder_otherwise(tmp_path, capsys, run_cli):
    for out, flag, ros1 in (("a.bag", [], True), ("b.mcap", [], False), ("c_bag", ["--bag"], False)):
        code, err = (
            run_cli(["record", "--scenario", "empty", "--frames", "2", "--out", str(tmp_path / out), *flag]),
            capsys.readouterr().err,
        )
        assert code == 0, err
        source = open_bag_source(tmp_path / out, LAB)
        assert source.is_ros1 == ros1 and len(list(source)) == 2, out
    assert (tmp_path / "c_bag" / "metadata.yaml").exists()
    code, err = (
        run_cli(["record", "--scenario", "empty", "--frames", "1", "--out", str(tmp_path / "folder")]),
        capsys.readouterr().err,
    )
    assert code == 0 and (tmp_path / "folder" / "meta.json").exists(), err


def test_record_converts_a_recording_into_a_bag_with_the_same_frames(tmp_path, capsys, run_cli):
    """`record --replay DIR --out X.mcap`: a recording's frames as a bag (raw colour and metres: lossless), stamped
    as the simulator's frames are (so a run on either writes the same output stamps)."""
    from workbench.sources.recording import RecordingSource

    folder, bag = tmp_path / "rocks-1", tmp_path / "rocks-1.mcap"
    assert run_cli(["record", "--scenario", "rocks-1", "--frames", "2", "--out", str(folder)]) == 0
    args = ["record", "--replay", str(folder), "--out", str(bag), "--colour", "raw", "--depth", "32FC1"]
    assert run_cli(args) == 0, capsys.readouterr().err
    assert f"wrote 2 frames of recording {folder}" in capsys.readouterr().out
    source = open_bag_source(bag, LAB)
    recorded, played = list(RecordingSource(folder)), list(source)
    assert len(played) == 2
    stamps = output_stamps(recorded)
    for a, b in zip(recorded, played, strict=True):
        assert source.stamp_ns(b.index) == stamps(a)
        np.testing.assert_allclose(b.q, a.q, atol=1e-12)
        for ca, cb in zip(a.cameras, b.cameras, strict=True):
            np.testing.assert_array_equal(cb.rgb, ca.rgb)
            np.testing.assert_array_equal(np.nan_to_num(cb.depth_m), np.nan_to_num(ca.depth_m))
            np.testing.assert_allclose(cb.K, ca.K)


@pytest.fixture
def pipeline_outputs(new_pipeline, machine):
    """`pipeline_outputs(frames, via_bag_sink=None)`: (positions, rotations, cloud in base) per frame, stepping a new
    pipeline directly, or through the live loop with a BagSink (the `workbench run --out-bag` wiring) and reading the
    sink's bag back."""
    from pipeline.config import ImageSegmentationParams, PipelineParams
    from pipeline.geometry import transform_points
    from workbench.live.loop import run_loop

    def outputs(frames, via_bag_sink: Path | None = None):
        pipeline = new_pipeline(image_branch=True)
        # The image branch in step with each frame: asynchronous masks would depend on the host's timing.
        params = PipelineParams(image_segmentation=ImageSegmentationParams(inference="sync"))
        if via_bag_sink is None:
            out = []
            for frame in frames:
                r = pipeline.step(frame, params)
                ranked = sorted(r.poses, key=lambda p: p.rank)
                positions = np.array([p.pose.position_base for p in ranked]).reshape(-1, 3)
                rotations = np.array([p.pose.R_base_pose for p in ranked]).reshape(-1, 3, 3)
                cloud = transform_points(r.T_base_aux, r.cloud_scene_aux).astype(np.float32)
                out.append((positions, rotations, cloud))
            return out
        sink = BagSink(via_bag_sink, machine.base_frame, output_stamps(frames))
        summary = run_loop(frames, pipeline, lambda: params, [sink.log_frame])
        sink.close()
        assert summary.frames_failed == 0, summary.errors
        poses, clouds = read_output_bag(via_bag_sink)
        return [(p.positions, p.rotations, c.cloud) for p, c in zip(poses, clouds, strict=True)]

    return outputs


def quantised(frame: Frame) -> Frame:
    """The frame as the sample encoding carries it: depth rounded to millimetres, colour through JPEG."""
    cams = []
    for c in frame.cameras:
        rgb = m.decode_colour(SimpleNamespace(format="jpeg", data=m.encode_jpeg(c.rgb, 90)), m.COMPRESSED_IMAGE)
        depth = m.decode_depth(
            m.MessageFactory(False).image(0, "", m.metres_to_millimetres(c.depth_m), "16UC1"), m.IMAGE
        )
        cams.append(CameraFrame(c.name, rgb, depth, c.K, c.T_aux_cam, c.stamp))
    return Frame(frame.index, frame.stamp, tuple(cams), frame.q, frame.truth)


@pytest.mark.slow
def test_simulator_recorded_to_a_bag_and_played_back_gives_the_same_outputs(tmp_path, pipeline_outputs, machine):
    """Lossless encodings: identical outputs. The sample's (JPEG, millimetres): identical to the simulator's frames
    put through the same quantisation, and within the quantisation of the simulator's own outputs."""
    from scipy.spatial import cKDTree

    from workbench.sim.source import SimSource

    scenario, n = "rocks-7", 4
    sim_frames = list(SimSource(scenario, n, 0))
    direct = pipeline_outputs(sim_frames)
    assert sum(len(p) for p, _, _ in direct) > 0, "the check needs poses"

    lossless, _ = record_bag(SimSource(scenario, n, 0), tmp_path / "lossless.mcap", LAB, colour="raw", depth="32FC1")
    played = pipeline_outputs(open_bag_source(lossless, LAB), tmp_path / "out_lossless.mcap")
    for (p0, r0, c0), (p1, r1, c1) in zip(direct, played, strict=True):
        np.testing.assert_array_equal(p0, p1)
        np.testing.assert_allclose(r0, r1, atol=1e-12)  # through a quaternion in the PoseArray
        np.testing.assert_array_equal(c0, c1)

    sample, _ = record_bag(SimSource(scenario, n, 0), tmp_path / "sample.mcap", LAB)  # JPEG colour, 16UC1 depth
    played = pipeline_outputs(open_bag_source(sample, LAB), tmp_path / "out_sample.mcap")
    expected = pipeline_outputs([quantised(f) for f in sim_frames])
    for (p0, r0, c0), (p1, r1, c1) in zip(expected, played, strict=True):
        np.testing.assert_array_equal(p0, p1)
        np.testing.assert_allclose(r0, r1, atol=1e-12)
        np.testing.assert_array_equal(c0, c1)
    # Against the unquantised simulator: the clouds agree to the half millimetre of rounding, but for the odd point
    # that a filter threshold keeps on one side and drops on the other; the poses move with the clusters.
    for i, ((p0, _, c0), (p1, _, c1)) in enumerate(zip(direct, played, strict=True)):
        nn = np.r_[cKDTree(c0).query(c1)[0], cKDTree(c1).query(c0)[0]]
        moved = cKDTree(p1).query(p0)[0] if len(p0) and len(p1) else np.zeros(0)
        print(
            f"frame {i}: cloud {len(c0)} vs {len(c1)} points, NN p50 {np.median(nn) * 1e3:.2f} mm, "
            f"p99 {np.percentile(nn, 99) * 1e3:.2f} mm, {np.mean(nn > 0.002) * 100:.2f}% beyond 2 mm; "
            f"poses {len(p0)} vs {len(p1)}, nearest-pose distance median {np.median(moved) * 1e3:.1f} mm"
        )
        assert abs(len(c0) - len(c1)) <= 0.005 * len(c0)
        assert np.percentile(nn, 99) <= 0.001


# What `record --out NAME` writes for each NAME: a recording folder, a ROS 1 bag, one-file ROS 2 bags.
INTERRUPTED_OUTS = ("folder", "x.bag", "x.mcap", "x.db3")


class SignallingSource:
    """`n` synthetic frames; making frame i first sends this process the signals `signals[i]`, as a Ctrl-C or a
    `kill` would arrive while the simulator renders it."""

    name = "synthetic"

    def __init__(self, bags, n: int, signals: dict[int, tuple[int, ...]]) -> None:
        self.bags, self.n, self.signals = bags, n, signals

    def __iter__(self):
        for i in range(self.n):
            for signum in self.signals.get(i, ()):
                os.kill(os.getpid(), signum)
                time.sleep(0.01)  # the handler runs on the main thread between bytecodes: here, at the latest
            yield self.bags.make_frame(i)


def read_back(out: Path, rig) -> list[Frame]:
    """Every frame of a recording or bag, read with the workbench's own readers; fails on a damaged one."""
    from workbench.ros.bagfile import is_bag_path
    from workbench.sources.recording import RecordingSource

    if is_bag_path(out):
        return list(open_bag_source(out, rig))
    source = RecordingSource(out)
    frames = list(source)
    assert not source.summary_lines(), source.summary_lines()
    return frames


def assert_frames_kept(out: Path, bags, n: int) -> None:
    frames = read_back(out, bags.RIG)
    assert [f.index for f in frames] == list(range(n))
    for frame in frames:
        np.testing.assert_array_equal(frame.cameras[1].rgb, bags.make_frame(frame.index).cameras[1].rgb)
    assert [p.name for p in out.parent.iterdir() if p.name.startswith(".")] == []  # no temporary left behind


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("name", INTERRUPTED_OUTS)
def test_a_signal_stops_record_after_the_frame_in_hand_keeping_every_frame(tmp_path, bags, capsys, name, signum):
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    out = tmp_path / name
    code = record_source(SignallingSource(bags, 20, {3: (signum,)}), out, bags.RIG, False, "raw", "32FC1")
    assert code == 128 + signum  # 130 for SIGINT, 143 for SIGTERM
    assert_frames_kept(out, bags, 4)  # the frame in hand when the signal came is written too
    printed = capsys.readouterr().out
    assert f"{signal.Signals(signum).name}: stopping after the frame in hand" in printed
    assert "wrote 4 frames of synthetic" in printed
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers


def test_a_second_signal_gives_up_the_frame_being_made(tmp_path, bags, capsys):
    out = tmp_path / "x.mcap"
    code = record_source(SignallingSource(bags, 20, {3: (signal.SIGINT,) * 2}), out, bags.RIG, False, "raw", "32FC1")
    assert code == 130
    assert_frames_kept(out, bags, 3)
    assert "wrote 3 frames" in capsys.readouterr().out


@pytest.mark.parametrize("name", ["folder", "x.mcap"])
def test_a_second_signal_waits_for_the_frame_being_written(tmp_path, bags, monkeypatch, name):
    from workbench import record as record_module
    from workbench.sources.recording import RecordingWriter

    def interrupted(write):
        def write_then_signal(*args, **kw):
            frame = next(a for a in args if isinstance(a, Frame))
            if frame.index == 3:  # half of frame 3 is out when the second signal comes
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.01)
            return write(*args, **kw)

        return write_then_signal

    if name == "folder":
        monkeypatch.setattr(RecordingWriter, "write", interrupted(RecordingWriter.write))
    else:
        monkeypatch.setattr(record_module, "write_frame_messages", interrupted(record_module.write_frame_messages))
    out = tmp_path / name
    code = record_source(SignallingSource(bags, 20, {3: (signal.SIGINT,)}), out, bags.RIG, False, "raw", "32FC1")
    assert code == 130
    assert_frames_kept(out, bags, 4)


def test_a_ctrl_c_before_the_first_frame_ends_record_quietly(tmp_path, capsys):
    class Opening:
        def open(self, rig, truth_depth_maps=False):
            raise KeyboardInterrupt  # the simulator settling its rocks, say

    assert record(Opening(), tmp_path / "x.mcap", LAB, False, "jpeg", "16UC1") == 130
    assert "nothing written" in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []


def _start_record(out: Path) -> subprocess.Popen:
    """`workbench record` of a long simulator run into `out`, in a session of its own (a terminal's Ctrl-C signals
    the whole foreground process group)."""
    command = [sys.executable, "-c", "from workbench.cli import main; main()", "record", "--scenario", "empty"]
    return subprocess.Popen(
        [*command, "--frames", "500", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=os.environ | {"PYTHONUNBUFFERED": "1"}, start_new_session=True,
    )  # fmt: skip


def _frames_so_far(out: Path) -> int:
    """How many frames a recording in progress holds at least: its frame files, or its bag's bytes so far over the
    most an empty scenario's frame takes in a bag (1.5 MB in MCAP, 2.2 MB in ROS 1, 2.5 MB in sqlite3)."""
    if out.is_dir():
        return len(list(out.glob("frame_*.npz")))
    files = out.parent.glob(f".{out.name}.*.tmp/**/*")
    return sum(p.stat().st_size for p in files if p.is_file()) // 2_500_000


@pytest.mark.slow
def test_ctrl_c_during_record_leaves_a_readable_recording_of_every_frame_written_in_each_format(tmp_path):
    """The command as a user runs it, interrupted once a few frames are out; the four run side by side, their
    start-up (importing JAX) the longer part."""
    outs = [tmp_path / name for name in INTERRUPTED_OUTS]
    runs = [_start_record(out) for out in outs]
    try:
        for run in runs:
            assert "Ctrl-C stops" in run.stdout.readline()  # the handler is in place
        deadline = time.monotonic() + 120
        pending = dict(zip(outs, runs, strict=True))
        while pending and time.monotonic() < deadline:
            for out, run in list(pending.items()):
                if _frames_so_far(out) >= 3:
                    os.killpg(run.pid, signal.SIGINT)
                    del pending[out]
            time.sleep(0.05)
        assert not pending, f"no frames written in time: {list(pending)}"
        results = [run.communicate(timeout=60) for run in runs]
    finally:
        for run in runs:
            if run.poll() is None:
                run.kill()
    from workbench.sim.source import default_rig

    for out, run, (printed, errors) in zip(outs, runs, results, strict=True):
        assert run.returncode == 130, (out.name, printed, errors)
        assert "Traceback" not in errors, errors
        written = int(printed.split("wrote ", 1)[1].split(" frames")[0])
        frames = read_back(out, default_rig())
        assert written >= 3 and [f.index for f in frames] == list(range(written)), (out.name, printed)
