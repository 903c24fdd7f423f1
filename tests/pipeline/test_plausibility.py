"""The entry guards: each refuses the frame or leaves the camera out, by its rule, and no state takes a bad frame in:
the frames after one are as if it never came."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.config import PipelineParams, PlausibilityParams
from pipeline.frames import CameraFrame, Frame
from pipeline.plausibility import ImplausibleFrame
from pipeline.runner import Pipeline
from workbench.sim.source import SimSource

PARAMS = PipelineParams()


@pytest.fixture(scope="module")
def sweep():
    source = SimSource("sweep-2", n_frames=10, seed=5)
    return source, [source.frame(i) for i in range(10)]


@pytest.fixture(scope="module")
def clean_without_frame_4(sweep):
    """The robot-free clouds of a run that never saw frame 4."""
    source, frames = sweep
    return _clouds(_pipeline(source), frames[:4] + frames[5:])


@pytest.fixture(scope="module")
def clean_without_camera_1_at_frame_4(sweep):
    """The robot-free clouds of a run in which frame 4 had only its first camera."""
    source, frames = sweep
    without = dataclasses.replace(frames[4], cameras=frames[4].cameras[:1], truth=None)
    return _clouds(_pipeline(source), [*frames[:4], without, *frames[5:]])


def _pipeline(source) -> Pipeline:
    return Pipeline(source.robot, source.rig.robot_calibration(), workspace=source.rig.workspace)


def _with_camera(frame: Frame, i: int, **changes) -> Frame:
    cameras = list(frame.cameras)
    cameras[i] = dataclasses.replace(cameras[i], **changes)
    return dataclasses.replace(frame, cameras=tuple(cameras))


def _with_q(frame: Frame, joint: int, delta: float) -> Frame:
    q = frame.q.copy()
    q[joint] += delta
    return dataclasses.replace(frame, q=q)


def _clouds(pipeline: Pipeline, frames) -> list[np.ndarray]:
    out = []
    for frame in frames:
        try:
            out.append(pipeline.step(frame, PARAMS).cloud_scene_aux)
        except ImplausibleFrame:
            out.append(None)
    return out


@pytest.mark.parametrize(
    ("fault", "guard"),
    [
        (lambda f: _with_q(f, 1, 1.0), "joint_speed"),  # the boom 1 rad off for one frame (10 rad/s)
        (lambda f: _with_q(f, 2, 10.0), "joint_limits"),
        (lambda f: dataclasses.replace(f, stamp=f.stamp - 0.25), "stamp_order"),
        (lambda f: dataclasses.replace(f, stamp=float("nan")), "stamp_order"),
    ],
)
def test_a_refused_frame_leaves_no_trace_in_the_frames_after_it(sweep, clean_without_frame_4, fault, guard):
    """The same frames with one faulty frame in the middle: it is refused by its guard, and every later frame's
    robot-free cloud equals that of a run that never saw it (the background model and the references untouched)."""
    source, frames = sweep
    clean = clean_without_frame_4
    pipeline = _pipeline(source)
    for frame in frames[:4]:
        pipeline.step(frame, PARAMS)
    with pytest.raises(ImplausibleFrame) as refused:
        pipeline.step(fault(frames[4]), PARAMS)
    assert [f.guard for f in refused.value.findings][:1] == [guard] and str(refused.value).startswith("frame 4")
    for frame, expected in zip(frames[5:], clean[4:], strict=True):
        np.testing.assert_array_equal(pipeline.step(frame, PARAMS).cloud_scene_aux, expected)


@pytest.mark.parametrize(
    ("fault", "guard", "says"),
    [
        (lambda c: {"K": np.full((3, 3), np.nan)}, "intrinsics", "not finite"),
        (lambda c: {"K": c.K * [[-1], [1], [1]]}, "intrinsics", "positive"),
        (lambda c: {"depth_m": c.depth_m * 1000.0}, "depth_invalid", "millimetres"),
        (lambda c: {"depth_m": c.depth_m * 0.5}, "depth_scale", "0.50 times"),
        (lambda c: {"depth_m": np.full_like(c.depth_m, np.nan)}, "depth_invalid", "0.00 %"),
        (
            lambda c: {"rgb": c.rgb[::2, ::2], "depth_m": c.depth_m[::2, ::2]},  # a half-size image, full-size K
            "image_size",
            "K is for another image size",
        ),
    ],
)
def test_a_camera_with_wrong_input_is_left_out_and_its_state_untouched(
    sweep, clean_without_camera_1_at_frame_4, fault, guard, says
):
    """The frame is used without that camera (said in its warnings and guards), the camera's background model is
    not updated, and the frames after it are those of a run in which that frame never had the camera."""
    source, frames = sweep
    clean = clean_without_camera_1_at_frame_4
    pipeline = _pipeline(source)
    for frame in frames[:4]:
        pipeline.step(frame, PARAMS)
    camera = frames[4].cameras[1]
    before = pipeline.backgrounds[camera.name].last_depth_m.copy()
    result = pipeline.step(_with_camera(frames[4], 1, **fault(camera)), PARAMS)
    assert [c.name for c in result.cameras] == [frames[4].cameras[0].name]
    (finding,) = result.guards
    assert finding.guard == guard and finding.camera == camera.name and says in finding.message, finding
    assert any(w.startswith(f"{camera.name} left out: {guard}") for w in result.warnings)
    np.testing.assert_array_equal(pipeline.backgrounds[camera.name].last_depth_m, before)
    np.testing.assert_array_equal(result.cloud_scene_aux, clean[4])
    for frame, expected in zip(frames[5:], clean[5:], strict=True):
        np.testing.assert_array_equal(pipeline.step(frame, PARAMS).cloud_scene_aux, expected)


def test_a_frame_with_no_camera_left_is_refused_and_the_guards_can_be_turned_off(sweep):
    source, frames = sweep
    pipeline = _pipeline(source)
    pipeline.step(frames[0], PARAMS)
    blind = frames[1]
    for i in range(len(blind.cameras)):
        blind = _with_camera(blind, i, depth_m=np.full_like(blind.cameras[i].depth_m, np.nan))
    with pytest.raises(ImplausibleFrame, match="depth_invalid"):
        pipeline.step(blind, PARAMS)
    off = dataclasses.replace(PARAMS, plausibility=PlausibilityParams(enabled=False))
    assert len(pipeline.step(_with_q(frames[1], 1, 1.0), off).cameras) == 2


def test_the_simulated_motions_pass_the_guards(rig):
    """The lab's scripted motions stay within the machine's joint limits and speeds: no guard fires on them."""
    from pipeline.plausibility import EntryGuard

    for scenario in ("sweep-7", "strike-cycle", "calibration"):
        source = SimSource(scenario, n_frames=300, seed=0)
        robot = source.robot
        guard = EntryGuard(robot.joint_names, robot.joint_limits, robot.joint_speed_limits, np.zeros(4))
        for i, q in enumerate(source.q_true - source.rig_truth.dq):
            frame = Frame(i, 0.1 * i, (_camera(),), q)
            assert guard.frame_findings(frame, PlausibilityParams()) == [], (scenario, i)
            guard.accept(frame)


def _camera() -> CameraFrame:
    K = np.array([[100.0, 0.0, 15.5], [0.0, 100.0, 11.5], [0.0, 0.0, 1.0]])
    return CameraFrame("c", np.zeros((24, 32, 3), np.uint8), np.full((24, 32), 2.0, np.float32), K, np.eye(4), 0.0)


def test_a_camera_that_repeats_its_last_depth_is_left_out(sweep, clean_without_camera_1_at_frame_4):
    """A frozen camera (or a depth stream at half the rate, each map sent twice) repeats the last depth used bit for
    bit, which stereo noise never does: the repeat is left out and the run goes on as without it."""
    source, frames = sweep
    pipeline = _pipeline(source)
    for frame in frames[:4]:
        pipeline.step(frame, PARAMS)
    repeat = _with_camera(frames[4], 1, depth_m=frames[3].cameras[1].depth_m)
    result = pipeline.step(repeat, PARAMS)
    (finding,) = result.guards
    assert finding.guard == "camera_frozen" and finding.camera == frames[4].cameras[1].name
    np.testing.assert_array_equal(result.cloud_scene_aux, clean_without_camera_1_at_frame_4[4])
    for frame, expected in zip(frames[5:], clean_without_camera_1_at_frame_4[5:], strict=True):
        np.testing.assert_array_equal(pipeline.step(frame, PARAMS).cloud_scene_aux, expected)


def test_robot_model_misses_count_the_rays_that_see_beyond_the_model():
    """A 1 m box's top 2 m below a camera looking down, seen through a grid of every 3rd pixel: a depth at the top
    fits; farther than the margin (0.02 m x 2^2) misses; nearer (dust, a rock in front) fits; no depth is not
    judged; too few judged pixels give no verdict."""
    from pipeline.geometry import invert, make_T, rot_x
    from pipeline.o3d import o3d
    from pipeline.plausibility import robot_model_misses

    box = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 0.2).translate([-0.5, -0.5, -0.2])  # its top at z = 0
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
    T_cam_base = invert(make_T(rot_x(np.pi), np.array([0.0, 0.0, 2.0])))
    K = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 31.5], [0.0, 0.0, 1.0]])  # the top spans pixels 7..56
    params = PlausibilityParams()
    margin = params.robot_model_margin_at_1m_m * 2.0**2
    mask = np.ones((64, 64), bool)
    depth_m = np.full((64, 64), 2.0, np.float32)
    assert robot_model_misses(scene, K, T_cam_base, depth_m, mask, params) == (0, 16 * 16)
    depth_m[:, :20] = 2.0 + 1.5 * margin  # sample columns 9, 12, 15, 18 see beyond the top
    depth_m[:, 20:24] = np.nan  # column 21 has no depth
    depth_m[:, 40:] = 1.5  # something in front of the arm
    assert robot_model_misses(scene, K, T_cam_base, depth_m, mask, params) == (4 * 16, 15 * 16)
    depth_m[:, :20] = 2.0 + 0.5 * margin  # within the margin
    assert robot_model_misses(scene, K, T_cam_base, depth_m, mask, params) == (0, 15 * 16)
    mask[:, :] = False
    mask[30:36, 30:36] = True  # 4 sample pixels
    assert robot_model_misses(scene, K, T_cam_base, depth_m, mask, params) is None


def test_a_camera_left_out_by_the_robot_model_returns_after_fitting_it_frames_in_a_row():
    from pipeline.plausibility import RobotModelGuard

    params = PlausibilityParams(robot_model_clear_frames=2)
    guard = RobotModelGuard()
    assert guard.judge("c", (0, 500), params) is None
    assert "see beyond it" in guard.judge("c", (100, 500), params).message
    held = [guard.judge("c", misses, params) for misses in ((0, 500), None, (0, 500))]
    assert [f is not None for f in held] == [True, True, True]  # no verdict does not count as fitting
    assert "held out" in held[0].message and "1 more frames" in held[2].message
    assert guard.judge("c", (0, 500), params) is None
    assert guard.judge("other", (100, 500), PlausibilityParams(robot_model_miss_share=1.0)) is None


def test_a_camera_whose_extrinsics_moved_is_left_out_by_the_robot_model(sweep):
    """The second camera turned by 4 deg with its extrinsics not updated (a bumped camera): the model's arm lands
    beside the arm in its image, where it sees the ground beyond. It is left out, the other camera never."""
    from pipeline.geometry import make_T, rot_x

    source, frames = sweep
    pipeline = _pipeline(source)
    moved = make_T(rot_x(np.deg2rad(4.0)), [0.0, 0.0, 0.0])
    left_out = []
    for k, frame in enumerate(frames):
        if k >= 3:
            frame = _with_camera(frame, 1, T_aux_cam=frame.cameras[1].T_aux_cam @ moved)
        result = pipeline.step(frame, PARAMS)
        assert all(f.camera == frame.cameras[1].name for f in result.guards), result.guards
        left_out += [k for f in result.guards if f.guard == "robot_model"]
    assert left_out and min(left_out) >= 3 and max(left_out) == len(frames) - 1, left_out


def test_a_joint_reading_off_within_the_padding_is_caught_by_the_robot_model(sweep):
    """The arm's encoder 0.15 rad off its truth from frame 3 on: the padded masks still hide the arm, but a camera
    sees beyond where the model's arm is and is left out, and a frame every camera of which does so is refused."""
    source, frames = sweep
    pipeline = _pipeline(source)
    caught = []
    for k, frame in enumerate(frames):
        try:
            result = pipeline.step(_with_q(frame, 2, 0.15) if k >= 3 else frame, PARAMS)
        except ImplausibleFrame as e:
            assert {f.guard for f in e.findings} == {"robot_model"}, e
            caught.append(k)
            continue
        assert {f.guard for f in result.guards} <= {"robot_model"}, result.guards
        caught += [k] if result.guards else []
    assert caught and min(caught) >= 3 and max(caught) == len(frames) - 1, caught
