"""The runner on simulated frames: stage outputs fit together and the state across frames is kept per camera."""

import dataclasses

import numpy as np
import pytest

from pipeline.config import ComputeParams, PipelineParams, SelfFilterParams
from pipeline.runner import Pipeline, grid_intrinsics
from workbench.sim.source import SimSource


@pytest.fixture(scope="module")
def run():
    source = SimSource("sweep-2", n_frames=24, seed=5)
    pipeline = Pipeline(source.robot, source.rig.robot_calibration(), workspace=source.rig.workspace)
    frames = [source.frame(i) for i in range(0, 24, 3)]
    results = [pipeline.step(f, PipelineParams()) for f in frames]
    return source, pipeline, frames, results


def test_grid_intrinsics_pin():
    K = np.array([[500.0, 0.0, 40.0], [0.0, 400.0, 20.0], [0.0, 0.0, 1.0]])
    # pixel (u, v) = (8, 6) of the image is pixel (4, 3) of the stride-2 grid
    p = np.array([(8 - 40) / 500, (6 - 20) / 400, 1.0])
    uv = grid_intrinsics(K, 2) @ p
    np.testing.assert_allclose(uv[:2] / uv[2], [4.0, 3.0])


def test_stage_two_outputs_fit_together(run):
    _, _, frames, results = run
    for frame, result in zip(frames, results, strict=True):
        assert {"forward_kinematics", "bilateral", "depth_self_filter", "background", "unproject"} <= set(
            result.timings_s
        )
        for cam, out in zip(frame.cameras, result.cameras, strict=True):
            h, w = cam.depth_m[::2, ::2].shape
            assert out.depth_m.shape == out.robot_mask.shape == out.filled_m.shape == (h, w)
            assert np.all(np.isnan(out.depth_self_filtered_m[out.robot_mask]))
            outside = ~out.robot_mask
            np.testing.assert_array_equal(out.depth_self_filtered_m[outside], out.depth_m[outside])
            np.testing.assert_array_equal(out.filled_m[out.robot_mask], out.background_m[out.robot_mask])
            assert len(out.points_aux) == np.isfinite(out.filled_m).sum()


def test_mask_covers_the_true_robot(run):
    _, _, frames, results = run
    for frame, result in zip(frames, results, strict=True):
        for truth, out in zip(frame.truth.cameras, result.cameras, strict=True):
            robot = truth.robot_mask[::2, ::2]
            if robot.sum() > 100:
                assert (out.robot_mask & robot).sum() / robot.sum() > 0.99


def test_background_models_are_per_camera_and_persist(run):
    """What the arm hides is filled from what each camera saw of it in earlier frames: nothing on the first frame,
    a growing share as the sweep uncovers the ground, at the depth of that camera's own robot-free view."""
    _, pipeline, frames, results = run
    assert set(pipeline.backgrounds) == {c.name for c in frames[0].cameras}
    for camera in range(len(frames[0].cameras)):
        coverage = []
        for frame, result in zip(frames, results, strict=True):
            out = result.cameras[camera]
            free = frame.truth.cameras[camera].depth_robot_free_m[:: out.stride, :: out.stride]
            hidden = out.robot_mask & np.isfinite(free)
            filled = hidden & np.isfinite(out.filled_m)
            coverage.append(filled.sum() / hidden.sum())
            if filled.any():
                assert np.median(np.abs(out.filled_m[filled] - free[filled])) < 0.05
        assert coverage[0] == 0.0 and min(coverage[-3:]) > 0.2, coverage


def test_slice_count_change_rebuilds_the_self_filter(run):
    source, _, frames, _ = run
    calls = []

    def slices_for(n):
        calls.append(n)
        from pipeline.robot_slices import compute_slices

        return compute_slices(source.robot, n)

    pipeline = Pipeline(source.robot, source.rig.robot_calibration(), slices_for, workspace=source.rig.workspace)
    params = PipelineParams()
    pipeline.step(frames[0], params)
    pipeline.step(frames[1], params)
    pipeline.step(
        frames[2], dataclasses.replace(params, self_filter=dataclasses.replace(params.self_filter, n_slices=3))
    )
    assert calls == [6, 3]


def test_fused_cloud_keeps_each_points_camera(run):
    _, _, _, results = run
    r = results[0]
    assert len(r.cloud_aux) == len(r.cloud_camera) == sum(len(c.points_aux) for c in r.cameras)
    np.testing.assert_array_equal(r.cloud_aux[r.cloud_camera == 1], r.cameras[1].points_aux)


def test_sdf_3d_self_filter_removes_points_on_the_robot(run):
    from scipy.spatial import cKDTree

    from pipeline.clouds import depth_points_aux

    source, _, frames, _ = run
    frame = frames[4]  # mid-sweep
    # The robot's true surface on the cloud's pixel grid, in the aux frame.
    robot_surface = np.concatenate(
        [
            depth_points_aux(
                np.where(t.robot_mask, t.depth_ideal_m, np.nan)[::2, ::2], grid_intrinsics(c.K, 2), c.T_aux_cam
            )
            for c, t in zip(frame.cameras, frame.truth.cameras, strict=True)
        ]
    )
    near_robot = cKDTree(robot_surface)

    def points_on_robot(self_filter):
        pipeline = Pipeline(source.robot, source.rig.robot_calibration(), workspace=source.rig.workspace)
        result = pipeline.step(frame, PipelineParams(self_filter=self_filter))
        near = near_robot.query(result.cloud_scene_aux, distance_upper_bound=0.01)[0]
        return int(np.isfinite(near).sum()), result

    kept_all, _ = points_on_robot(SelfFilterParams(mode="3d", sdf_threshold_m=-10.0))
    kept, result = points_on_robot(SelfFilterParams(mode="3d"))
    assert "sdf_self_filter_scene" in result.timings_s
    assert not any(c.robot_mask.any() for c in result.cameras), "3d mode leaves the depth maps unmasked"
    assert kept_all > 1000
    assert kept < 0.01 * kept_all


def test_a_step_puts_jax_on_the_device_its_parameters_name(run, monkeypatch):
    source, _, frames, _ = run
    chosen = []
    monkeypatch.setattr("pipeline.runner.use_jax_device", chosen.append)
    pipeline = Pipeline(source.robot, source.rig.robot_calibration(), workspace=source.rig.workspace)
    pipeline.step_rocks(frames[0], PipelineParams(compute=ComputeParams(device="cpu")))
    assert chosen == ["cpu"]
