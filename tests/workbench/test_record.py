"""`workbench record` (workbench/record.py): a bag by suffix or flag, a recording folder otherwise, and (slow) the
simulator recorded to a bag and played back giving the same outputs."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.frames import CameraFrame, Frame
from workbench.record import record_bag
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
