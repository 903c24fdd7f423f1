"""RerunSink: what it writes is a valid .rrd with the documented entity layout; serving binds 127.0.0.1."""

from __future__ import annotations

import subprocess
import urllib.error
import urllib.request
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import rerun as rr
import rerun_cli
from rerun.chunk import RrdReader

from pipeline.breaking_poses import GeneratedPoses, NormalClusters
from pipeline.frames import CameraFrame, CameraResult, CameraTruth, Frame, FrameTruth, Result
from pipeline.geometry import intrinsics_from_fov, make_T, rot_x
from pipeline.rock_segmentation import RockSegment
from workbench.sinks.rerun.payload import MAX_POINTS_PER_CAMERA, SinkFeed, logged_parts
from workbench.sinks.rerun.sink import RerunSink

CAMERAS = ("left", "right")
RERUN_CLI = Path(rerun_cli.__file__).parent / "rerun"
URDF = """<robot name="arm">
 <link name="base"><visual><geometry><box size="0.2 0.2 0.1"/></geometry></visual></link>
 <link name="upper"><visual><origin xyz="0 0 0.25"/><geometry><cylinder radius="0.03" length="0.5"/></geometry></visual>
 </link>
 <joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/><origin xyz="0 0 0.05"/>
   <axis xyz="0 1 0"/><limit lower="-1.57" upper="1.57" effort="1" velocity="1"/></joint>
</robot>"""


@pytest.fixture(autouse=True)
def strict_rerun() -> Iterator[None]:
    """Strict mode makes Rerun raise on invalid component values instead of only warning."""
    before = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(before)


@pytest.fixture
def urdf_path(tmp_path: Path) -> Path:
    path = tmp_path / "arm.urdf"
    path.write_text(URDF)
    return path


def camera_result(name: str, grid_depth: np.ndarray, points_aux: np.ndarray) -> CameraResult:
    """Stage-2 maps on a stride-2 grid: a robot in the top-left quarter, filled from a constant background."""
    h, w = grid_depth.shape
    mask = np.zeros((h, w), bool)
    mask[: h // 2, : w // 2] = True
    masked = np.where(mask, np.float32(np.nan), grid_depth)
    background = np.full((h, w), 2.0, np.float32)
    filled = np.where(mask, background, grid_depth)
    K = intrinsics_from_fov(w, h, 1.6)
    dynamic = np.zeros((h, w), np.int32)
    return CameraResult(name, 2, K, grid_depth, mask, masked, background, dynamic, 0.0, filled, points_aux)


def make_result(index: int, stamp: float, cameras: tuple, T_base_aux: np.ndarray, timings: dict) -> Result:
    """A Result whose clouds are the cameras' points, with one segmented rock: a 0.2 x 0.1 x 0.1 m box."""
    clouds = [c.points_aux if c.points_aux.shape[-1] == 3 else np.zeros((0, 3), np.float32) for c in cameras]
    cloud = np.concatenate(clouds)
    cloud_camera = np.repeat(np.arange(len(cameras), dtype=np.int16), [len(c) for c in clouds])
    rock = RockSegment(1, np.arange(min(len(cloud), 10)), np.zeros(3), np.eye(3), np.array([0.1, 0.05, 0.05]), 0.002)
    labels = np.zeros(len(cloud), np.int64)
    labels[rock.point_indices] = 1
    return Result(
        frame_index=index,
        stamp=stamp,
        cameras=cameras,
        T_base_links={},
        T_base_aux=T_base_aux,
        cloud_aux=cloud,
        cloud_camera=cloud_camera,
        cloud_workspace_aux=cloud,
        cloud_scene_aux=cloud,
        cloud_box_aux=cloud,
        cloud_box_robot_free_aux=cloud,
        cloud_rocks_aux=cloud,
        rocks=(rock,),
        rock_labels=labels,
        timings_s=timings,
    )


def make_step(index: int, h: int = 60, w: int = 96, n_points: int = 500, truth: bool = True) -> tuple[Frame, Result]:
    rng = np.random.default_rng(index)
    cams, truths, results = [], [], []
    for c, name in enumerate(CAMERAS):
        depth = rng.uniform(1.0, 3.0, (h, w)).astype(np.float32)
        depth[rng.random((h, w)) < 0.1] = np.nan
        T = make_T(rot_x(np.pi), np.array([0.5 * c, 0.0, 2.5]))
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        cams.append(CameraFrame(name, rgb, depth, intrinsics_from_fov(w, h, 1.6), T, 0.1 * index))
        truths.append(
            CameraTruth(
                robot_mask=rng.random((h, w)) < 0.2,
                rock_ids=rng.integers(0, 6, (h, w), dtype=np.int32),
                depth_ideal_m=depth,
                depth_robot_free_m=depth,
                T_aux_cam=T,
            )
        )
        results.append(camera_result(name, depth[::2, ::2], rng.random((n_points, 3)).astype(np.float32)))
    frame_truth = FrameTruth(tuple(truths), np.zeros(4), np.zeros(4), np.eye(4), np.eye(4))
    stamp = 1.7e9 + 0.1 * index
    frame = Frame(index, stamp, tuple(cams), np.array([0.1 * index]), frame_truth if truth else None)
    T_base_aux = make_T(np.eye(3), np.array([0.0, 0.0, 1.0 + 0.1 * (index >= 3)]))
    result = make_result(index, stamp, tuple(results), T_base_aux, {"unproject": 0.002, "total": 0.005})
    return frame, result


def temporal_rows(path: Path) -> Counter[str]:
    """Entity path -> number of rows logged on the `frame` timeline."""
    rows: Counter[str] = Counter()
    for chunk in RrdReader(path).store().stream().to_chunks():
        if not chunk.is_static and "frame" in chunk.timeline_names:
            rows[chunk.entity_path] += chunk.num_rows
    return rows


def test_logs_a_valid_rrd_with_the_documented_layout(tmp_path: Path, urdf_path: Path) -> None:
    rrd = tmp_path / "runs" / "run.rrd"
    sink = RerunSink("test_sink", rrd, urdf_path=urdf_path, joint_names=["shoulder"], camera_names=CAMERAS)
    for i in range(5):
        sink.log_frame(*make_step(i))
    assert not rrd.exists(), "the final name must appear only once the file is complete"
    sink.close()
    sink.close()
    assert [p.name for p in rrd.parent.iterdir()] == ["run.rrd"]

    verify = subprocess.run([str(RERUN_CLI), "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr

    reader = RrdReader(rrd)
    assert len(reader.blueprints()) >= 1
    paths = set(reader.store().schema().entity_paths())
    expected = {"/world", "/world/aux", "/world/robot/root", "/world/robot/joints/shoulder", "/timings/unproject"}
    for cam in CAMERAS:
        base = f"/world/aux/{cam}"
        expected |= {base, f"{base}/image", f"{base}/image/rgb", f"{base}/grid/depth", f"/world/aux/points/{cam}"}
        expected |= {f"{base}/grid/truth/robot_mask", f"{base}/grid/truth/rock_ids"}
        expected |= {f"{base}/grid/{m}" for m in ("depth_filtered", "robot_mask", "background", "dynamic", "filled")}
    expected |= {f"/world/aux/stacks/{s}" for s in ("workspace", "scene", "box", "box_robot_free", "rocks")}
    expected |= {"/world/aux/rocks"}
    assert expected <= paths, expected - paths
    assert any(p.startswith("/world/robot/arm/visual_geometries/") for p in paths)

    rows = temporal_rows(rrd)
    for cam in CAMERAS:
        assert rows[f"/world/aux/{cam}/image/rgb"] == 5
        for stream in ("depth", "truth/robot_mask", "truth/rock_ids"):
            assert rows[f"/world/aux/{cam}/grid/{stream}"] == 5, stream
        for stream in ("depth_filtered", "robot_mask", "background", "dynamic", "filled"):
            assert rows[f"/world/aux/{cam}/grid/{stream}"] == 5, stream
        assert rows[f"/world/aux/points/{cam}"] == 5
        assert rows[f"/world/aux/{cam}"] == 1, "unchanged extrinsics are logged once"
    assert rows["/world/aux"] == 2, "T_base_aux is logged on the frames where it changes"
    assert rows["/world/robot/joints/shoulder"] == 5
    assert rows["/timings/total"] == 5
    assert rows["/world/aux/stacks/scene"] == rows["/world/aux/rocks"] == 5


def logged_grid_image(rrd: Path, entity: str, column: str, dtype: type, shape: tuple[int, int]) -> np.ndarray:
    chunks = RrdReader(rrd).store().stream().filter(content=entity).to_chunks()
    batch = next(c for c in chunks if not c.is_static).to_record_batch()
    return np.asarray(batch.column(column).to_pylist()[0][0], np.uint8).view(dtype).reshape(shape)


def test_the_depth_and_the_truth_are_logged_on_the_grid(tmp_path: Path) -> None:
    rrd = tmp_path / "run.rrd"
    frame, result = make_step(0)
    sink = RerunSink("test_depth", rrd)
    sink.log_frame(frame, result)
    sink.close()
    grid = (30, 48)  # every 2nd pixel of the 60x96 camera, the pipeline's stride
    depth_mm = logged_grid_image(rrd, "/world/aux/left/grid/depth", "DepthImage:buffer", np.uint16, grid)
    expected = frame.cameras[0].depth_m[::2, ::2] * 1000.0
    valid = np.isfinite(expected)
    assert np.all(depth_mm[~valid] == 0), "NaN is logged as 0, Rerun's invalid depth"
    assert np.max(np.abs(depth_mm[valid] - expected[valid])) <= 0.5
    truth = frame.truth.cameras[0]
    ids = logged_grid_image(rrd, "/world/aux/left/grid/truth/rock_ids", "SegmentationImage:buffer", np.uint8, grid)
    np.testing.assert_array_equal(ids, truth.rock_ids[::2, ::2])
    robot = logged_grid_image(rrd, "/world/aux/left/grid/truth/robot_mask", "SegmentationImage:buffer", np.uint8, grid)
    np.testing.assert_array_equal(robot > 0, truth.robot_mask[::2, ::2])


def test_rgb_is_logged_as_a_jpeg_of_the_cameras_colours(tmp_path: Path) -> None:
    rrd = tmp_path / "run.rrd"
    frame, result = make_step(0)
    rgb = np.zeros((60, 96, 3), np.uint8)
    rgb[:, :32] = (220, 30, 30)  # red, green and blue bands: a swapped channel order shows
    rgb[:, 32:64] = (30, 220, 30)
    rgb[:, 64:] = (30, 30, 220)
    frame = replace(frame, cameras=(replace(frame.cameras[0], rgb=rgb), *frame.cameras[1:]))
    sink = RerunSink("test_rgb", rrd)
    sink.log_frame(frame, result)
    sink.close()
    chunks = RrdReader(rrd).store().stream().filter(content="/world/aux/left/image/rgb").to_chunks()
    batch = next(c for c in chunks if not c.is_static).to_record_batch()
    assert batch.column("EncodedImage:media_type").to_pylist()[0] == ["image/jpeg"]
    jpeg = np.asarray(batch.column("EncodedImage:blob").to_pylist()[0][0], np.uint8)
    decoded = cv2.cvtColor(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert decoded.shape == rgb.shape
    inner = (slice(4, -4), np.r_[4:28, 36:60, 68:92])  # away from JPEG's ringing at the band edges
    assert np.max(np.abs(decoded[inner].astype(int) - rgb[inner].astype(int))) <= 12


def test_full_resolution_points_are_decimated(tmp_path: Path) -> None:
    rrd = tmp_path / "run.rrd"
    sink = RerunSink("test_full_res", rrd)
    sink.log_frame(*make_step(0, h=600, w=960, n_points=150_000))
    sink.close()
    chunks = RrdReader(rrd).store().stream().filter(content="/world/aux/points/**").to_chunks()
    counts = [len(row) for c in chunks for row in c.to_record_batch().column("Points3D:positions").to_pylist()]
    assert len(counts) == 2 and all(0 < n <= MAX_POINTS_PER_CAMERA for n in counts)


def test_a_bad_frame_is_a_warning_not_an_exception(tmp_path: Path, urdf_path: Path) -> None:
    rrd = tmp_path / "run.rrd"
    sink = RerunSink("test_bad", rrd, urdf_path=urdf_path, joint_names=["shoulder"])
    frame, result = make_step(0, truth=False)
    bad_frame = Frame(0, frame.stamp, frame.cameras, np.zeros(3))  # 3 angles for 1 joint
    bad_points = camera_result("left", result.cameras[0].depth_m, np.zeros((10, 2), np.float32))
    sink.log_frame(bad_frame, make_result(0, frame.stamp, (bad_points,), result.T_base_aux, {}))
    sink.close()
    assert temporal_rows(rrd)["/log"] == 2


def test_the_guards_warnings_are_logged_at_their_frame(tmp_path: Path, urdf_path: Path) -> None:
    import dataclasses

    rrd = tmp_path / "run.rrd"
    sink = RerunSink("test_guards", rrd, urdf_path=urdf_path, joint_names=["shoulder"])
    for i in range(3):
        frame, result = make_step(i, truth=False)
        warnings = ("the robot-free cloud has been empty for 5 frames (since frame 0)",) if i == 1 else ()
        sink.log_frame(frame, dataclasses.replace(result, warnings=warnings))
    sink.close()
    assert temporal_rows(rrd)["/log"] == 1


def test_unknown_joint_is_rejected_at_construction(tmp_path: Path, urdf_path: Path) -> None:
    with pytest.raises(ValueError, match="elbow"):
        RerunSink("test_joint", tmp_path / "run.rrd", urdf_path=urdf_path, joint_names=["shoulder", "elbow"])


def test_serve_binds_localhost_and_answers_http() -> None:
    sink = RerunSink("test_serve", None, serve=True)
    try:
        assert sink.viewer_url is not None and sink.viewer_url.startswith("http://127.0.0.1:")
        assert "rerun%2Bhttp%3A%2F%2F127.0.0.1%3A" in sink.viewer_url
        sink.log_frame(*make_step(0))
        with urllib.request.urlopen(sink.viewer_url, timeout=5) as response:
            assert response.status == 200
            page = response.read()
            assert b"<html" in page.lower()
        # The viewer's own script, then the one that opens a linked frame; both served, as is the wasm beside them.
        assert page.index(b'src="re_viewer.js"') < page.index(b'src="frame_link.js"')
        base = sink.viewer_url.split("?")[0]
        for name in ("re_viewer.js", "frame_link.js", "re_viewer_bg.wasm"):
            with urllib.request.urlopen(base + name, timeout=5) as response:
                assert response.status == 200 and len(response.read()) > 1000, name
        with pytest.raises(urllib.error.HTTPError, match="404"):
            urllib.request.urlopen(base + "no-such-file.js", timeout=5)
    finally:
        sink.close()
    with pytest.raises(OSError):
        urllib.request.urlopen(sink.viewer_url, timeout=2)


def test_parameter_changes_are_logged_as_the_changed_values_old_and_new(tmp_path, monkeypatch):
    import dataclasses

    from pipeline.config import PipelineParams
    from workbench.sinks.rerun.sink import RerunSink

    sink = RerunSink("test", tmp_path / "p.rrd")
    messages = []
    monkeypatch.setattr(sink._rec, "log", lambda path, item, **_: messages.append((path, item)))
    params = PipelineParams()
    sink.log_params(params)
    changed = dataclasses.replace(
        params, pose_generation=dataclasses.replace(params.pose_generation, theta_hard_rad=0.3)
    )
    sink.log_params(changed)
    sink.log_params(changed)
    texts = [str(item.text.as_arrow_array()[0]) for path, item in messages if path == "log"]
    assert texts[0].startswith("parameters in use: acquisition.")
    assert texts[1] == "parameters changed: pose_generation.theta_hard_rad: 0.3618 -> 0.3"
    assert texts[2] == "parameters changed: none"
    monkeypatch.undo()
    sink.close()


def test_the_logged_parts_write_the_same_recording(
    tmp_path: Path, urdf_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    def with_clusters(frame: Frame, result: Result) -> tuple[Frame, Result]:
        points_base = np.random.default_rng(frame.index).uniform(-1.0, 1.0, (300, 3))
        normals_base = np.tile([0.0, 0.0, 1.0], (300, 1))
        clusters = NormalClusters("pcl", points_base, normals_base, np.resize([0, 1, -1], 300))
        return frame, replace(result, generated_poses={"pcl": GeneratedPoses(clusters, (), (), 0, 0)})

    steps = [with_clusters(*make_step(i, h=200, w=320, n_points=40_000)) for i in range(2)]
    for name, prepare in (("whole", lambda f, r: (f, r)), ("parts", logged_parts)):
        sink = RerunSink("test_parts", tmp_path / f"{name}.rrd", urdf_path=urdf_path, joint_names=["shoulder"])
        for frame, result in steps:
            sink.log_frame(*prepare(frame, result))
        sink.close()
    whole, parts = logged_values(tmp_path / "whole.rrd"), logged_values(tmp_path / "parts.rrd")
    assert "/world/aux/points/left" in whole and "/world/aux/left/grid/truth/rock_ids" in whole
    assert "/world/poses/clusters/pcl" in whole
    assert parts == whole
    frame, result = steps[0]
    small_frame, small_result = logged_parts(frame, result)
    assert small_result.cloud_aux.size == 0 and small_frame.truth.cameras[0].depth_ideal_m.size == 0
    assert small_frame.truth.cameras[0].rock_ids.shape == small_result.cameras[0].filled_m.shape == (100, 160)
    assert len(small_result.cameras[0].points_aux) <= MAX_POINTS_PER_CAMERA
    assert small_result.generated_poses["pcl"].clusters.normals_base.size == 0


def _is_bulk(entity: str) -> bool:
    return any(part in entity for part in ("/image/rgb", "/grid/", "/points/", "/stacks/"))


def test_a_bulk_interval_records_the_bulk_at_its_rate_and_the_rest_every_frame(
    tmp_path: Path, urdf_path: Path, logged_values: Callable[..., dict[str, list]]
) -> None:
    """Steps 0.1 s apart, the bulk every 0.2 s: the images, maps and clouds of steps 0, 2 and 4 (and of 5, stamped
    before 4: a replay begun again) as a whole recording logs them; everything else of every step."""
    steps = [make_step(i) for i in range(5)] + [make_step(1)]
    steps[-1] = (replace(steps[-1][0], index=5), replace(steps[-1][1], frame_index=5))
    for name, observe_of in (
        ("whole", lambda sink: sink.log_frame),
        ("fed", lambda sink: SinkFeed(sink.log_frame, 0.2)),
    ):
        sink = RerunSink("test_bulk", tmp_path / f"{name}.rrd", urdf_path=urdf_path, joint_names=["shoulder"])
        observe = observe_of(sink)
        for frame, result in steps:
            observe(frame, result)
        sink.close()
    whole, fed = logged_values(tmp_path / "whole.rrd"), logged_values(tmp_path / "fed.rrd")
    assert whole.keys() == fed.keys()
    bulk = sorted(e for e in whole if _is_bulk(e))
    assert {"/world/aux/left/image/rgb", "/world/aux/left/grid/filled", "/world/aux/points/right"} <= set(bulk)
    assert {"/world/aux/left/grid/truth/rock_ids", "/world/aux/stacks/rocks", "/world/aux/stacks/scene"} <= set(bulk)
    for entity in bulk:
        assert fed[entity] == [whole[entity][i] for i in (0, 2, 4, 5)], entity
    for entity in whole.keys() - set(bulk):
        assert fed[entity] == whole[entity], entity
    assert len(fed["/world/aux/rocks"]) == len(fed["/timings/total"]) == len(fed["/world/robot/joints/shoulder"]) == 6


def test_a_bulk_step_whose_call_failed_sends_its_bulk_with_the_next() -> None:
    calls: list[bool] = []

    def fails_first(frame: Frame, result: Result, bulk: bool) -> None:
        calls.append(bulk)
        if len(calls) == 1:
            raise RuntimeError("the sink is gone")
        assert bulk == (result.cameras[0].filled_m.size > 0) == (frame.cameras[0].rgb.size > 0)

    feed = SinkFeed(fails_first, 1.0)
    with pytest.raises(RuntimeError, match="gone"):
        feed(*make_step(0))
    for i in range(1, 4):
        feed(*make_step(i))
    assert calls == [True, True, False, False]
    with pytest.raises(ValueError, match="bulk_min_interval_s"):
        SinkFeed(fails_first, -1.0)


def test_a_recording_in_parts_is_one_recording_each_part_complete_in_itself(tmp_path: Path, urdf_path: Path) -> None:
    """Parts of 2 frames: 5 frames make NAME-000..002.rrd, each a valid file with the static layout and its own
    frames, all of one recording id (so the viewer merges them)."""
    rrd = tmp_path / "run.rrd"
    sink = RerunSink(
        "test_sink", rrd, urdf_path=urdf_path, joint_names=["shoulder"], camera_names=CAMERAS, rrd_part_frames=2
    )
    for i in range(5):
        sink.log_frame(*make_step(i))
    assert sorted(p.name for p in tmp_path.glob("run-*.rrd")) == ["run-000.rrd", "run-001.rrd"], "finished parts"
    sink.close()
    parts = sorted(tmp_path.glob("run-*.rrd"))
    assert [p.name for p in parts] == ["run-000.rrd", "run-001.rrd", "run-002.rrd"] and not rrd.exists()
    ids = set()
    for part, frames in zip(parts, (2, 2, 1), strict=True):
        verify = subprocess.run([str(RERUN_CLI), "rrd", "verify", str(part)], capture_output=True, text=True)
        assert verify.returncode == 0, verify.stderr
        reader = RrdReader(part)
        ids |= {entry.recording_id for entry in reader.recordings()}
        paths = set(reader.store().schema().entity_paths())
        assert {"/world", "/world/robot/root", "/world/aux/left/grid/robot_mask"} <= paths, part
        assert any(p.startswith("/world/robot/arm/visual_geometries/") for p in paths), part
        rows = temporal_rows(part)
        assert rows["/world/robot/joints/shoulder"] == rows["/world/aux/left/image/rgb"] == frames, part
        assert rows["/world/aux/left"] == 1, "each part logs the extrinsics again"
    assert len(ids) == 1, ids
    with pytest.raises(ValueError, match="in parts needs an rrd_path and no serving"):
        RerunSink("test_sink", rrd, serve=True, rrd_part_frames=2)


def test_the_viewers_front_says_502_when_the_viewer_behind_it_is_gone() -> None:
    from workbench.sinks.rerun.viewer import WebViewer, free_port

    web = WebViewer("127.0.0.1", free_port("127.0.0.1"), "rerun+http://127.0.0.1:1/proxy")
    try:
        web._stop_cli()
        base = web.url.split("?")[0]
        with urllib.request.urlopen(base, timeout=5) as response:  # the page itself is the front's own copy
            assert b"frame_link.js" in response.read()
        with pytest.raises(urllib.error.HTTPError, match="502"):
            urllib.request.urlopen(base + "re_viewer.js", timeout=10)
    finally:
        web.stop()
