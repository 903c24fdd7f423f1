"""Offline calibration: ICP extrinsics, the keypoint file format, the keypoint model and the two JAX steps."""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from pipeline.calibration import (
    CameraCalibration,
    IcpParams,
    Keypoint,
    KeypointModel,
    apply_camera_calibration,
    calibrate_joint_offsets,
    calibrate_p_aux,
    camera_points,
    icp_extrinsics,
    keypoint_arrays,
    keypoints_from_csv,
    keypoints_to_csv,
    median_depth,
    perturb,
    pose_error,
    project_keypoints,
    refine_jointly,
    reprojection_errors,
)
from pipeline.config import ConfigError, RobotCalibration, from_dict, load_machine, to_dict
from pipeline.frames import CameraFrame, Frame
from pipeline.geometry import invert, look_at, make_T, project, rot_z
from pipeline.least_squares import Underdetermined
from pipeline.robot import Robot

MACHINE = Path(__file__).parents[2] / "workbench" / "sim" / "assets" / "excavator" / "machine.yaml"
K = np.array([[460.0, 0.0, 470.0], [0.0, 455.0, 290.0], [0.0, 0.0, 1.0]])  # asymmetric on purpose


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot.from_machine(load_machine(MACHINE))


# ---------------------------------------------------------------------------------------------------------------- ICP


def test_median_depth_ignores_invalid_pixels():
    nan = np.nan
    a = np.array([[1.0, nan, nan, 4.0]], np.float32)
    b = np.array([[3.0, 2.0, nan, 6.0]], np.float32)
    c = np.array([[2.0, nan, nan, 8.0]], np.float32)
    out = median_depth([a, b, c])
    np.testing.assert_allclose(out[0, [0, 1, 3]], [2.0, 2.0, 6.0])
    assert np.isnan(out[0, 2])
    np.testing.assert_allclose(median_depth([a, b])[0, [0, 3]], [2.0, 5.0])  # even count: mean of the middle two
    assert median_depth([a]).dtype == np.float32


def test_camera_points_convention_and_range():
    depth = np.full((4, 6), 2.0, np.float32)
    depth[0, 0] = 0.1  # below the minimum range
    params = IcpParams(stride=1, flying_pixel_threshold_m=0.0)
    k = np.array([[2.0, 0.0, 1.0], [0.0, 4.0, 3.0], [0.0, 0.0, 1.0]])
    p = camera_points(depth, k, params)
    assert p.shape == (23, 3) and p.dtype == np.float64
    # pixel (row 3, col 5): x = d (5 - 1) / 2, y = d (3 - 3) / 4
    np.testing.assert_allclose(p[-1], [4.0, 0.0, 2.0])
    assert camera_points(np.full((4, 6), np.nan, np.float32), k, params).shape == (0, 3)


def _structured_scene(rng: np.random.Generator) -> np.ndarray:
    """Points on boxes of different sizes standing on a (cropped) floor: enough 3D structure for ICP."""
    points = []
    for _ in range(12):
        centre = rng.uniform([-1.0, -1.0, 0.1], [1.0, 1.0, 0.4])
        half = rng.uniform(0.05, 0.25, 3)
        face = rng.uniform(-1, 1, (800, 3))
        axis = rng.integers(0, 3, 800)
        face[np.arange(800), axis] = np.sign(face[np.arange(800), axis])
        points.append(centre + face * half)
    return np.concatenate(points)


def test_icp_recovers_a_pose_from_10cm_and_5deg_off():
    rng = np.random.default_rng(0)
    scene_aux = _structured_scene(rng)
    T_aux_cam = look_at(np.array([0.3, -1.5, 2.5]), np.zeros(3))
    points_cam = (scene_aux - T_aux_cam[:3, 3]) @ T_aux_cam[:3, :3]  # the same scene seen from the moving camera
    params = IcpParams(crop_min_aux=(-2, -2, 0.0), crop_max_aux=(2, 2, 1.0))
    worst = (0.0, 0.0)
    for _ in range(3):
        guess = perturb(T_aux_cam, 0.10, 5.0, rng)
        assert pose_error(guess, T_aux_cam) == pytest.approx((0.10, 5.0), abs=1e-9)
        result = icp_extrinsics(scene_aux, points_cam[rng.permutation(len(points_cam))], guess, params)
        t_err, r_err = pose_error(result.T_aux_cam, T_aux_cam)
        worst = (max(worst[0], t_err), max(worst[1], r_err))
        assert len(result.levels) == len(params.voxels_m) and result.fitness > 0.9
        np.testing.assert_allclose(result.T_aux_cam[:3, :3].T @ result.T_aux_cam[:3, :3], np.eye(3), atol=1e-12)
    assert worst[0] < 0.005 and worst[1] < 0.2


def test_icp_refuses_an_empty_crop_and_no_crop():
    pts = np.random.default_rng(1).uniform(-1, 1, (500, 3))
    box = IcpParams(crop_min_aux=(-1.2, -1.2, -0.3), crop_max_aux=(1.2, 1.2, 1.5))
    with pytest.raises(ValueError, match="too few points"):
        icp_extrinsics(pts + 10.0, pts, np.eye(4), box)
    with pytest.raises(ValueError, match="no crop box"):
        icp_extrinsics(pts, pts, np.eye(4), IcpParams())


def test_the_crop_box_around_a_grate_holds_it_and_leaves_out_the_floor():
    T_aux_grizzly = make_T(rot_z(np.pi / 2), [1.0, 0.0, -0.4])
    params = IcpParams().around_grate(T_aux_grizzly, 1.2)
    h = 0.6 + params.crop_around_grate_m
    np.testing.assert_allclose(params.crop_min_aux, (1.0 - h, -h, -0.4 - params.crop_below_grate_m), atol=1e-9)
    np.testing.assert_allclose(params.crop_max_aux, (1.0 + h, h, -0.4 + params.crop_above_grate_m), atol=1e-9)
    given = IcpParams(crop_min_aux=(0.0, 0.0, 0.0), crop_max_aux=(1.0, 1.0, 1.0))
    assert given.around_grate(T_aux_grizzly, 1.2) is given


def test_camera_calibration_round_trip_and_apply():
    T_left, T_right = make_T(rot_z(0.3), [1.0, 2.0, 3.0]), make_T(np.eye(3), [0.0, -1.0, 2.5])
    cal = CameraCalibration("left", {"left": T_left, "right": T_right}, {"left": K, "right": K})
    back = from_dict(CameraCalibration, to_dict(cal), "cameras")
    np.testing.assert_allclose(back.T_aux_cams["left"], T_left)
    np.testing.assert_allclose(back.K["right"], K)
    with pytest.raises(ConfigError, match="fixed"):
        CameraCalibration("middle", {"left": T_left})
    with pytest.raises(ConfigError, match="right"):
        CameraCalibration("left", {"left": T_left, "right": np.eye(4) * 2})
    cams = tuple(
        CameraFrame(n, np.zeros((2, 3, 3), np.uint8), np.ones((2, 3), np.float32), K, np.eye(4), 0.0)
        for n in ("left", "right", "third")
    )
    out = apply_camera_calibration(Frame(3, 0.3, cams, np.zeros(4)), cal)
    np.testing.assert_allclose(out.cameras[1].T_aux_cam, T_right)
    np.testing.assert_allclose(out.cameras[2].T_aux_cam, np.eye(4))  # not in the file: kept
    assert out.index == 3 and out.cameras[0].rgb is cams[0].rgb


# ------------------------------------------------------------------------------------------------------ the file format


def test_keypoint_csv_round_trip():
    kps = [
        Keypoint("left", 0, "boom", 1, 412.25, 220.125, (0.0, -0.1, 0.2, 0.3)),
        Keypoint("right", 7, "chisel_tip", 0, 0.1 + 0.2, 599.5, (1e-9, 2.0, -3.0, 4.5)),
    ]
    text = keypoints_to_csv(kps)
    assert text.startswith("# hammer-workbench keypoint dataset, version 1")
    assert keypoints_from_csv(text) == kps  # floats written with repr: exact


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty"),
        ("camera,sample\n", "header"),
        ("camera,sample,frame,side,u_px,v_px,q0,q1,q2,q3\nleft,0,boom,1,1,2,0,0,0\n", "line 2: expected 10"),
        ("camera,sample,frame,side,u_px,v_px,q0,q1,q2,q3\nleft,x,boom,1,1,2,0,0,0,0\n", "line 2"),
        ("# c\ncamera,sample,frame,side,u_px,v_px,q0,q1,q2,q3\nleft,0,boom,2,1,2,0,0,0,0\n", "line 3: side"),
        ("camera,sample,frame,side,u_px,v_px,q0,q1,q2,q3\nleft,0,boom,1,nan,2,0,0,0,0\n", "finite"),
    ],
)
def test_keypoint_csv_errors_name_the_line(text, match):
    with pytest.raises(ConfigError, match=match):
        keypoints_from_csv(text, "kp.csv")


# ------------------------------------------------------------------------------------------------ model and projection


def test_keypoint_model_of_the_excavator(robot):
    model = KeypointModel.from_robot(robot)
    assert model.names == ("boom", "arm", "hammer", "chisel_tip")  # the swing joint left out, the tip last
    np.testing.assert_allclose(model.half_width_m[:3], [[-0.09, 0.09], [-0.08, 0.08], [-0.11, 0.11]], atol=1e-6)
    np.testing.assert_allclose(model.offset(0, 1), [0.0, 0.09, 0.0], atol=1e-6)
    np.testing.assert_allclose(model.offset(3, 0), 0.0)
    # A camera on the +y side of the arm sees the +y side of each joint at q = 0.
    assert model.facing_side(robot, 1, np.zeros(4), np.zeros(4), np.array([2.0, 3.0, 3.0])) == 1
    assert model.facing_side(robot, 1, np.zeros(4), np.zeros(4), np.array([2.0, -3.0, 3.0])) == -1
    assert model.facing_side(robot, 3, np.zeros(4), np.zeros(4), np.array([2.0, -3.0, 3.0])) == 0


def _rig():
    T_base_aux = make_T(rot_z(0.1), [2.0, 0.1, 0.4])
    T_base_cams = {
        "left": look_at(np.array([1.7, 1.0, 2.9]), [2, 0, 0.4]),
        "right": look_at([1.7, -1.0, 2.9], [2, 0, 0.4]),
    }
    cams = CameraCalibration(
        "left", {n: invert(T_base_aux) @ T for n, T in T_base_cams.items()}, {"left": K, "right": K}
    )
    return T_base_aux, T_base_cams, cams


def _synthetic_keypoints(robot, model, T_base_aux, T_base_cams, dq, n=12, noise=0.0, seed=0) -> list[Keypoint]:
    """Exact pixels of the true model (at q + dq) for measured q, every frame from both cameras."""
    rng = np.random.default_rng(seed)
    out = []
    for s in range(n):
        q = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-0.4, 0.2), rng.uniform(-0.3, 0.3)])
        T = robot.fk(q, dq)
        for cam, T_base_cam in T_base_cams.items():
            for j, name in enumerate(model.names):
                side = model.facing_side(robot, j, q, dq, T_base_cam[:3, 3])
                L = T[model.link_index[j]]
                p = L[:3, :3] @ model.offset(j, side) + L[:3, 3]
                ((u, v),), _ = project(K, invert(T_base_cam), p[None])
                du, dv = rng.normal(0, noise, 2) if noise else (0.0, 0.0)
                out.append(Keypoint(cam, s, name, side, u + du, v + dv, tuple(q)))
    return out


def test_projection_matches_the_pinhole_model(robot):
    """Convention pin: u^ of a keypoint equals pipeline.geometry.project of FK's point through C = K [R^T | -R^T t]."""
    model = KeypointModel.from_robot(robot)
    T_base_aux, T_base_cams, cams = _rig()
    dq = np.array([0.01, -0.02, 0.03, 0.04])
    kps = _synthetic_keypoints(robot, model, T_base_aux, T_base_cams, dq, n=2)
    data = keypoint_arrays(kps, model, cams)
    uv = project_keypoints(
        robot, data, jnp.asarray(T_base_aux[:3, :3]), jnp.asarray(T_base_aux[:3, 3]), jnp.asarray(dq)
    )
    np.testing.assert_allclose(np.asarray(uv), data.uv, atol=1e-9)
    _, err = reprojection_errors(robot, data, RobotCalibration(T_base_aux, tuple(dq)))
    assert err.max() < 1e-9
    with pytest.raises(ConfigError, match="frame"):
        keypoint_arrays([Keypoint("left", 0, "swing", 0, 0, 0, (0, 0, 0, 0))], model, cams)
    with pytest.raises(ConfigError, match="camera"):
        keypoint_arrays([Keypoint("top", 0, "boom", 0, 0, 0, (0, 0, 0, 0))], model, cams)


def test_two_steps_recover_p_aux_and_dq_from_exact_keypoints(robot):
    model = KeypointModel.from_robot(robot)
    T_base_aux, T_base_cams, cams = _rig()
    dq = np.array([0.0, 0.03, -0.04, 0.05])  # the boom frame does not move with its own joint: step 1 is exact
    kps = _synthetic_keypoints(robot, model, T_base_aux, T_base_cams, dq)
    data = keypoint_arrays(kps, model, cams)
    start = RobotCalibration(make_T(T_base_aux[:3, :3], T_base_aux[:3, 3] + [0.04, -0.03, 0.02]))
    step1, s1 = calibrate_p_aux(robot, model, data, start)
    assert s1.converged and s1.loss_history[-1] < 1e-12 * max(s1.loss_history[0], 1)
    np.testing.assert_allclose(step1.T_base_aux[:3, 3], T_base_aux[:3, 3], atol=1e-7)
    np.testing.assert_allclose(step1.T_base_aux[:3, :3], T_base_aux[:3, :3])  # the inspected rotation is kept
    final, s2 = calibrate_joint_offsets(robot, model, data, step1)
    assert s2.converged and s2.iterations >= 1
    np.testing.assert_allclose(final.joint_offsets, dq, atol=1e-8)
    np.testing.assert_allclose(final.T_base_aux, step1.T_base_aux)  # p_aux fixed in step 2


def test_step_three_recovers_both_from_a_wrong_start(robot):
    """Exact keypoints, a start whose p_aux is off (as a step 1 at the wrong dq leaves it): step 3 finds both."""
    model = KeypointModel.from_robot(robot)
    T_base_aux, T_base_cams, cams = _rig()
    dq = np.array([0.02, 0.03, -0.04, 0.05])  # the swing offset moves the boom frame: step 1 at dq = 0 is off
    data = keypoint_arrays(_synthetic_keypoints(robot, model, T_base_aux, T_base_cams, dq), model, cams)
    start = RobotCalibration(make_T(T_base_aux[:3, :3], T_base_aux[:3, 3] + [0.02, -0.01, 0.01]), (0.0,) * 4)
    final, solve = refine_jointly(robot, model, data, start)
    assert solve.converged and solve.loss_history[-1] < 1e-12 * solve.loss_history[0]
    np.testing.assert_allclose(final.T_base_aux[:3, 3], T_base_aux[:3, 3], atol=1e-7)
    np.testing.assert_allclose(final.joint_offsets, dq, atol=1e-8)


@pytest.mark.slow
def test_step_three_beats_the_two_steps_under_click_noise(robot):
    """With 2 px clicks, the equal-weight joint estimate is closer to the truth than steps 1 and 2 over draws."""
    model = KeypointModel.from_robot(robot)
    T_base_aux, T_base_cams, cams = _rig()
    dq = np.array([0.004, 0.01, -0.02, 0.03])
    start = RobotCalibration(make_T(T_base_aux[:3, :3], T_base_aux[:3, 3] + [0.03, -0.02, 0.02]))
    two_step, joint = [], []
    for seed in range(4):
        kps = _synthetic_keypoints(robot, model, T_base_aux, T_base_cams, dq, n=10, noise=2.0, seed=seed)
        data = keypoint_arrays(kps, model, cams)
        step2, _ = calibrate_joint_offsets(robot, model, data, calibrate_p_aux(robot, model, data, start)[0])
        step3, _ = refine_jointly(robot, model, data, step2)
        for out, cal in ((two_step, step2), (joint, step3)):
            out.append(np.linalg.norm(cal.T_base_aux[:3, 3] - T_base_aux[:3, 3]))
    assert np.mean(joint) < np.mean(two_step)


def test_steps_need_their_frames(robot):
    model = KeypointModel.from_robot(robot)
    T_base_aux, T_base_cams, cams = _rig()
    kps = _synthetic_keypoints(robot, model, T_base_aux, T_base_cams, np.zeros(4), n=2)
    no_tip = keypoint_arrays([k for k in kps if k.frame != "chisel_tip"], model, cams)
    no_boom = keypoint_arrays([k for k in kps if k.frame != "boom"], model, cams)
    with pytest.raises(ValueError, match="boom"):
        calibrate_p_aux(robot, model, no_boom, RobotCalibration(T_base_aux))
    with pytest.raises(ValueError, match="chisel_tip"):
        calibrate_joint_offsets(robot, model, no_tip, RobotCalibration(T_base_aux))
    with pytest.raises(ValueError, match="step 3"):
        refine_jointly(robot, model, no_tip, RobotCalibration(T_base_aux))


def test_an_underdetermined_step_is_refused_with_what_to_add(robot):
    """The case that once reported "converged": 3 keypoints on one capture (6 equations) for step 3's 7 unknowns;
    and a step 2 whose 4 equations come from one tip seen twice, which cannot tell three in-plane joints apart."""
    model = KeypointModel.from_robot(robot)
    T_base_aux, T_base_cams, cams = _rig()
    kps = _synthetic_keypoints(robot, model, T_base_aux, T_base_cams, np.zeros(4), n=1)
    start = RobotCalibration(T_base_aux)
    three = [k for k in kps if k.camera == "left" and k.frame in ("boom", "arm", "chisel_tip")]
    with pytest.raises(Underdetermined, match=r"step 3 refused: keypoints: 3 of 4 needed\. Click more keypoints"):
        refine_jointly(robot, model, keypoint_arrays(three, model, cams), start)
    tips = keypoint_arrays([k for k in kps if k.frame == "chisel_tip"], model, cams)
    with pytest.raises(Underdetermined, match=r"step 2 refused: 4 equations determine only 3 of 4 unknowns") as info:
        calibrate_joint_offsets(robot, model, tips, start)
    assert "Add keypoints of the frames beyond the" in str(info.value)
    assert {"dq.boom", "dq.arm", "dq.hammer"} & set(info.value.observability.weakest)


@pytest.mark.slow
def test_the_steps_report_standard_errors_that_match_the_scatter_over_click_noise(robot):
    """Step 3's standard errors, from one dataset each, agree with the spread of its estimates over noise draws."""
    model = KeypointModel.from_robot(robot)
    T_base_aux, T_base_cams, cams = _rig()
    dq = np.array([0.004, 0.01, -0.02, 0.03])
    start = RobotCalibration(make_T(T_base_aux[:3, :3], T_base_aux[:3, 3]), tuple(dq))
    estimates, errors = [], []
    for seed in range(12):
        kps = _synthetic_keypoints(robot, model, T_base_aux, T_base_cams, dq, n=3, noise=1.0, seed=seed)
        _, solve = refine_jointly(robot, model, keypoint_arrays(kps, model, cams), start)
        assert solve.observability.determined and solve.residual_sigma == pytest.approx(1.0, abs=0.35)
        estimates.append(solve.x)
        errors.append(solve.standard_errors)
    spread, predicted = np.std(estimates, axis=0, ddof=1), np.median(errors, axis=0)
    assert np.all((spread > predicted / 2.5) & (spread < predicted * 2.5)), (spread, predicted)
