"""`workbench calibrate ...`, `workbench gui` and `workbench eval calibration`: the simulated engineer's keypoints, the
command files, and (slow) the commands end to end: ICP and the keypoint dataset on the simulator's perturbed rig, the
app serving its captures, the whole calibration."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.calibration import CameraCalibration, Keypoint, KeypointModel, load_camera_calibration
from pipeline.config import RobotCalibration, load_robot_calibration
from pipeline.frames import CameraFrame, CameraTruth, Frame, FrameTruth
from pipeline.geometry import invert, look_at, make_T, project
from workbench.calibrate import (
    calibrate_keypoints,
    keypoints_from_frames,
    read_keypoints,
    static_scenario,
    write_camera_calibration,
    write_keypoints,
)

W, H = 960, 600
K = np.array([[463.0, 0.0, 479.5], [0.0, 463.0, 299.5], [0.0, 0.0, 1.0]])


def _frame(robot, q_true, dq, T_base_aux, T_aux_cams, index=0, occluder_depth=None) -> Frame:
    cams, truths = [], []
    for name, T in T_aux_cams.items():
        depth = np.full((H, W), np.inf if occluder_depth is None else occluder_depth, np.float32)
        cams.append(CameraFrame(name, np.zeros((H, W, 3), np.uint8), depth, K, np.eye(4), 0.0))
        truths.append(CameraTruth(np.zeros((H, W), bool), np.zeros((H, W), np.int32), depth, depth, T))
    truth = FrameTruth(tuple(truths), q_true, dq, T_base_aux, np.eye(4))
    return Frame(index, 0.0, tuple(cams), q_true - dq, truth)


def _rig():
    T_base_aux = make_T(np.eye(3), [2.03, -0.02, 0.41])
    T_base_cams = {"left": look_at([1.7, 1.0, 2.9], [1.5, 0, 0.8]), "right": look_at([1.7, -1.0, 2.9], [1.5, 0, 0.8])}
    return T_base_aux, {n: invert(T_base_aux) @ T for n, T in T_base_cams.items()}


def test_static_scenario_is_the_calibration_rig_parked():
    s = static_scenario("calibration")
    assert (s.motion, s.perturbed, s.n_rocks, s.name) == ("parked", True, 3, "calibration-static")


def test_generated_keypoints_are_the_true_pixels_plus_noise(robot):
    model = KeypointModel.from_robot(robot)
    T_base_aux, T_aux_cams = _rig()
    dq = np.array([0.001, 0.02, -0.03, 0.01])
    q_true = np.array([0.0, 0.2, -0.6, 0.3])
    frame = _frame(robot, q_true, dq, T_base_aux, T_aux_cams)
    exact = keypoints_from_frames([frame], robot, model, noise_px=0.0)
    assert {k.camera for k in exact} == {"left", "right"} and {k.frame for k in exact} <= set(model.names)
    T_links = robot.fk(q_true)
    for k in exact:
        j = model.names.index(k.frame)
        T_base_cam = T_base_aux @ T_aux_cams[k.camera]
        L = T_links[model.link_index[j]]
        p = L[:3, :3] @ model.offset(j, k.side) + L[:3, 3]
        np.testing.assert_allclose(project(K, invert(T_base_cam), p[None])[0][0], (k.u, k.v), atol=1e-9)
        np.testing.assert_allclose(k.q, q_true - dq)  # the measured configuration is stored
        assert k.side == (0 if k.frame == "chisel_tip" else (1 if k.camera == "left" else -1))
    noisy = keypoints_from_frames([frame] * 40, robot, model, noise_px=2.0, rng=np.random.default_rng(1))
    du = np.array([(n.u - e.u, n.v - e.v) for n, e in zip(noisy, exact * 40, strict=True)])
    assert abs(du.std() - 2.0) < 0.2 and np.abs(du.mean(axis=0)).max() < 0.3
    # Something 1 m in front of every pixel hides every keypoint.
    hidden = _frame(robot, q_true, dq, T_base_aux, T_aux_cams, occluder_depth=1.0)
    assert keypoints_from_frames([hidden], robot, model) == []
    with pytest.raises(ValueError, match="simulated"):
        keypoints_from_frames([Frame(0, 0.0, frame.cameras, frame.q)], robot, model)


def test_calibrate_keypoints_writes_the_robot_calibration(robot, tmp_path: Path, capsys):
    model = KeypointModel.from_robot(robot)
    T_base_aux, T_aux_cams = _rig()
    dq = np.array([0.0, 0.02, -0.03, 0.04])
    rng = np.random.default_rng(0)
    frames = [
        _frame(robot, rng.uniform([-0.3, 0.0, -0.8, -0.2], [0.3, 0.4, -0.2, 0.4]), dq, T_base_aux, T_aux_cams, i)
        for i in range(8)
    ]
    keypoints = keypoints_from_frames(frames, robot, model, noise_px=0.0)
    write_keypoints(tmp_path / "kp.csv", keypoints)
    assert read_keypoints(tmp_path / "kp.csv") == keypoints
    write_camera_calibration(tmp_path / "cams.yaml", CameraCalibration("left", T_aux_cams, {n: K for n in T_aux_cams}))
    assert set(load_camera_calibration(tmp_path / "cams.yaml").T_aux_cams) == {"left", "right"}
    out = tmp_path / "robot.yaml"
    assert calibrate_keypoints(tmp_path / "kp.csv", tmp_path / "cams.yaml", out=out) == 0
    cal = load_robot_calibration(out)
    np.testing.assert_allclose(cal.T_base_aux, T_base_aux, atol=1e-6)
    np.testing.assert_allclose(cal.joint_offsets, dq, atol=1e-6)
    printed = capsys.readouterr().out
    assert "step 1" in printed and "step 2" in printed and "converged True" in printed
    assert "standard errors: p_aux.x" in printed and "largest residuals" in printed
    # Without the cameras file the command says which command makes it.
    assert calibrate_keypoints(tmp_path / "kp.csv", tmp_path / "none.yaml", out=tmp_path / "x.yaml") == 2
    assert f"`./wb calibrate icp --out {tmp_path / 'none.yaml'}`" in capsys.readouterr().err
    # A dataset naming a camera the cameras file lacks: refused with the reason, nothing written.
    write_keypoints(tmp_path / "bad.csv", [Keypoint("top", 0, "boom", 0, 1.0, 2.0, (0.0, 0.0, 0.0, 0.0))])
    assert calibrate_keypoints(tmp_path / "bad.csv", tmp_path / "cams.yaml", out=tmp_path / "x.yaml") == 2
    assert "camera 'top'" in capsys.readouterr().err and not (tmp_path / "x.yaml").exists()
    RobotCalibration(cal.T_base_aux, cal.joint_offsets)  # what `workbench run --calibration` builds


@pytest.mark.slow
def test_eval_calibration_on_the_simulator(tmp_path: Path):
    """The figures of the issue (one ICP guess, one noise draw): ICP from 10 cm / 5 deg off, keypoints with 2 px
    noise. With fewer ICP frames (4) the right camera came out 0.2 deg off and the keypoint step missed its bounds."""
    from workbench.eval.calibration import eval_calibration

    out = tmp_path / "cal.json"
    assert eval_calibration(icp_trials=1, noise_draws=1, json=out) == 0
    report = json.loads(out.read_text())
    m = report["metrics"]
    assert report["suite"] == "calibration"
    assert m["icp"]["trans_err_m"] <= 0.01 and m["icp"]["rot_err_deg"] <= 0.3
    assert m["keypoints"]["p_aux_err_m"] <= 0.01 and m["keypoints"]["dq_err_deg_max"] <= 0.3
    assert 2.0 < m["reprojection_rms_px"] < 4.0  # 2 px per axis: ~2.8 px RMS, plus the model's residual error
    assert m["keypoints"]["step1"]["converged"] and m["keypoints"]["step2"]["converged"]


# ---------------------------------------------------------------------------------------------------------------
# The commands, through the command line


def rotation_error_rad(T_a: np.ndarray, T_b: np.ndarray) -> float:
    cos = (np.trace(T_a[:3, :3].T @ T_b[:3, :3]) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


@pytest.mark.slow
def test_calibrate_icp_brings_the_other_camera_towards_its_true_pose(tmp_path: Path, capsys, run_cli) -> None:
    """On the perturbed rig: the fixed camera keeps its reported pose, the other starts from its reported one (7 cm
    off) and ICP moves it most of the way to the true one, in the cameras file the command writes."""
    from workbench.sim.source import SimSource

    out = tmp_path / "cameras.yaml"
    assert run_cli(["calibrate", "icp", "--frames", "2", "--out", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    calibrated = load_camera_calibration(out)
    source = SimSource(static_scenario("calibration"), 2, 0)
    rig = source.rig_truth
    assert calibrated.fixed == "left"
    np.testing.assert_allclose(calibrated.T_aux_cams["left"], rig.T_aux_cams_reported["left"], atol=1e-12)
    true, reported, found = (T["right"] for T in (rig.T_aux_cams_true, rig.T_aux_cams_reported, calibrated.T_aux_cams))
    error_before = np.linalg.norm(reported[:3, 3] - true[:3, 3])
    assert error_before > 0.05
    assert np.linalg.norm(found[:3, 3] - true[:3, 3]) < 0.5 * error_before
    assert rotation_error_rad(found, true) < rotation_error_rad(reported, true)
    for camera in source.cameras:
        np.testing.assert_array_equal(calibrated.K[camera.name], camera.K)


@pytest.fixture(scope="module")
def keypoint_dataset(tmp_path_factory, run_cli) -> tuple[Path, Path, str]:
    """`workbench calibrate keypoint-dataset` for 3 frames without click noise: (dataset, captures folder, what it
    printed)."""
    folder = tmp_path_factory.mktemp("keypoint_dataset")
    dataset, captures = folder / "keypoints.csv", folder / "captures"
    argv = ["calibrate", "keypoint-dataset", "--frames", "3", "--noise-px", "0", "--out", str(dataset)]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert run_cli([*argv, "--captures", str(captures)]) == 0
    return dataset, captures, printed.getvalue()


@pytest.mark.slow
def test_keypoint_dataset_holds_the_true_pixels_of_the_stored_frames(keypoint_dataset, robot) -> None:
    """Each keypoint (no click noise) is its frame's model point projected by the true rig at the true q, with the
    measured q; the stored frames (saved as captures) each show the chisel tip."""
    from workbench.sources.recording import RecordingSource

    dataset, captures, printed = keypoint_dataset
    keypoints = read_keypoints(dataset)
    frames = list(RecordingSource(captures))
    assert len(frames) == 3 and f"{len(keypoints)} keypoints" in printed
    model = KeypointModel.from_robot(robot)
    for k in keypoints:
        frame = frames[k.sample]
        truth = frame.truth
        camera = next(i for i, c in enumerate(frame.cameras) if c.name == k.camera)
        T_base_cam = truth.T_base_aux @ truth.cameras[camera].T_aux_cam
        j = model.names.index(k.frame)
        L = robot.fk(truth.q_true)[model.link_index[j]]
        p = L[:3, :3] @ model.offset(j, k.side) + L[:3, 3]
        np.testing.assert_allclose(project(frame.cameras[camera].K, invert(T_base_cam), p[None])[0][0], (k.u, k.v))
        np.testing.assert_allclose(k.q, frame.q)
    assert {k.sample for k in keypoints if k.frame == "chisel_tip"} == {0, 1, 2}


@pytest.mark.slow
def test_gui_serves_the_captures_until_stopped(keypoint_dataset, tmp_path: Path, monkeypatch, capsys, run_cli) -> None:
    """`workbench gui` on port 0 with stored captures, a dataset and a parameters file serves the app's page at the
    address it prints, blocks until interrupted (Ctrl-C: here the wait it blocks in raises KeyboardInterrupt), then
    stops the server."""
    import re
    import signal
    import urllib.error
    import urllib.request

    import workbench.calibrate as calibrate

    dataset, captures, _ = keypoint_dataset
    apps = []
    start_gui = calibrate.start_gui
    monkeypatch.setattr(calibrate, "start_gui", lambda *a, **kw: apps.append(start_gui(*a, **kw)) or apps[0])
    served: list[str] = []

    def interrupted_wait() -> None:
        (url,) = re.findall(r"calibration app: (http://127\.0\.0\.1:\d+)", capsys.readouterr().out)
        with urllib.request.urlopen(url, timeout=10) as response:
            served.append(url)
            assert response.status == 200 and b"<html" in response.read().lower()
        raise KeyboardInterrupt

    monkeypatch.setattr(signal, "pause", interrupted_wait)
    params = tmp_path / "params.yaml"
    params.write_text("background: {d_th_m: 0.2}\n")
    argv = ["gui", "--captures", str(captures), "--dataset", str(dataset), "--port", "0", "--no-live"]
    assert run_cli([*argv, "--results", str(tmp_path / "robot.yaml"), "--params", str(params)]) == 0
    assert len(served) == 1
    (app,) = apps
    assert len(app.session.captures) == 3 and set(app.session.keypoints()) == set(read_keypoints(dataset))
    assert app.store.get().background.d_th_m == pytest.approx(0.2)
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(served[0], timeout=2)


def test_icp_figures_without_perturbed_guesses_come_from_the_reported_extrinsics():
    """`eval calibration --icp-trials 0` once crashed on an empty list of trials."""
    from workbench.eval.calibration import icp_summary

    camera = {"trans_err_m": 0.004, "rot_err_deg": 0.1, "time_s": 0.5}
    summary = icp_summary([], {"right": camera})
    assert summary["trans_err_m"] == 0.004 and summary["rot_err_deg_mean"] == 0.1 and summary["trials"] == []
    worse = dict(camera, trans_err_m=0.02)
    assert icp_summary([{"right": worse}], {"right": camera})["trans_err_m"] == 0.02


@pytest.mark.slow
def test_eval_calibration_scores_a_given_dataset_and_cameras_file(keypoint_dataset, tmp_path: Path, capsys, run_cli):
    """`eval calibration --dataset --cameras` solves the file as it is and scores it against the scenario's truth:
    the same estimate `calibrate keypoints` writes for it, and the cameras file's own extrinsic errors."""
    from workbench.sim.source import SimSource

    dataset, _, _ = keypoint_dataset
    cameras = tmp_path / "cameras.yaml"
    assert run_cli(["calibrate", "icp", "--frames", "2", "--out", str(cameras)]) == 0
    assert (
        run_cli(["calibrate", "keypoints", str(dataset), "--cameras", str(cameras), "--out", str(tmp_path / "r.yaml")])
        == 0
    )
    solved = load_robot_calibration(tmp_path / "r.yaml")
    out = tmp_path / "cal.json"
    argv = ["eval", "calibration", "--dataset", str(dataset), "--cameras", str(cameras), "--json", str(out)]
    assert run_cli(argv) == 0
    assert f"keypoints of {dataset}" in capsys.readouterr().out
    m = json.loads(out.read_text())["metrics"]
    truth = SimSource("calibration", 1, 0).rig_truth
    assert m["keypoints"]["p_aux_err_m"] == pytest.approx(
        np.linalg.norm(solved.T_base_aux[:3, 3] - truth.T_base_aux[:3, 3]), abs=1e-9
    )
    dq_err = np.rad2deg(np.abs(np.asarray(solved.joint_offsets) - truth.dq)).max()
    assert m["keypoints"]["dq_err_deg_max"] == pytest.approx(dq_err, abs=1e-9)
    assert m["keypoints"]["keypoints"] == len(read_keypoints(dataset)) and m["keypoints"]["noise_draws"] is None
    right = load_camera_calibration(cameras).T_aux_cams["right"]
    expected = np.linalg.norm(right[:3, 3] - truth.T_aux_cams_true["right"][:3, 3])
    assert m["icp"]["from_reported"]["right"]["trans_err_m"] == pytest.approx(expected, abs=1e-9)
