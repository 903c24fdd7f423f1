"""The simulator as a whole: determinism, ground truth against the render, and the calibration scene's truth."""

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.geometry import invert, project
from workbench.sim.source import SimSource


@pytest.fixture(scope="module")
def sweep_source():
    return SimSource("sweep-3", n_frames=40, seed=3)


def test_same_seed_same_frames(sweep_source):
    other = SimSource("sweep-3", n_frames=40, seed=3)
    a, b = sweep_source.frame(17), other.frame(17)
    for ca, cb in zip(a.cameras, b.cameras, strict=True):
        np.testing.assert_array_equal(ca.rgb, cb.rgb)
        np.testing.assert_array_equal(ca.depth_m, cb.depth_m)
    np.testing.assert_array_equal(a.q, b.q)
    c = SimSource("sweep-3", n_frames=40, seed=4).frame(17)
    assert not np.array_equal(a.cameras[0].depth_m, c.cameras[0].depth_m, equal_nan=True)


def test_frames_follow_the_contract(sweep_source):
    f = sweep_source.frame(5)
    assert [c.name for c in f.cameras] == ["left", "right"]
    for cam in f.cameras:
        assert cam.rgb.shape == (600, 960, 3) and cam.depth_m.dtype == np.float32
    assert f.truth is not None and len(f.truth.rocks) == 3
    assert f.stamp == pytest.approx(0.5)


def test_the_sweep_occludes_the_grate_and_the_mask_is_the_robot(sweep_source):
    f = sweep_source.frame(18)  # mid-sweep, over the grate
    for cam, truth in zip(f.cameras, f.truth.cameras, strict=True):
        mask = truth.robot_mask
        assert mask.sum() > 2000, f"{cam.name}: the hammer should cover part of the image"
        # robot pixels are in front of what they hide
        hidden = np.isfinite(truth.depth_robot_free_m) & mask
        assert np.all(truth.depth_ideal_m[hidden] < truth.depth_robot_free_m[hidden] + 1e-4)
        # outside the robot, the scene with and without it is the same surface
        outside = ~mask & np.isfinite(truth.depth_ideal_m)
        np.testing.assert_allclose(truth.depth_ideal_m[outside], truth.depth_robot_free_m[outside], atol=1e-5)


def test_rock_ids_lie_on_their_rock_meshes(sweep_source):
    f = sweep_source.frame(0)
    cam, truth = f.cameras[0], f.truth.cameras[0]
    T_cam_base = invert(f.truth.T_base_aux @ truth.T_aux_cam)
    for rock in f.truth.rocks:
        verts_base = rock.vertices_rock @ rock.T_base_rock[:3, :3].T + rock.T_base_rock[:3, 3]
        uv, _ = project(cam.K, T_cam_base, verts_base)
        lo, hi = np.nanmin(uv, axis=0), np.nanmax(uv, axis=0)
        rows, cols = np.nonzero(truth.rock_ids == rock.rock_id)
        assert len(rows) > 50, f"rock {rock.rock_id} should be visible"
        assert cols.min() >= lo[0] - 1 and cols.max() <= hi[0] + 1
        assert rows.min() >= lo[1] - 1 and rows.max() <= hi[1] + 1


def test_noisy_depth_tracks_the_ideal_depth(sweep_source):
    truth = sweep_source.frame(0).truth.cameras[0]
    depth = sweep_source.frame(0).cameras[0].depth_m
    both = np.isfinite(depth) & np.isfinite(truth.depth_ideal_m)
    assert both.mean() > 0.7
    err = np.abs(depth[both] - truth.depth_ideal_m[both])
    assert np.median(err) < 0.02


def test_calibration_scene_records_the_truth():
    source = SimSource("calibration", n_frames=10, seed=1)
    f = source.frame(3)
    t = f.truth
    assert np.abs(t.dq_true).max() > 1e-3
    for cam, cam_truth in zip(f.cameras, t.cameras, strict=True):
        # the true rig puts each camera where the lab's rig file has it
        nominal = source.rig.T_base_aux @ source.rig.camera(cam.name).T_aux_cam
        np.testing.assert_allclose(t.T_base_aux @ cam_truth.T_aux_cam, nominal, atol=1e-9)
    # The aux frame is anchored to the fixed camera, whose pose in it was set by inspection: an inspection error
    # moves the true aux frame away from the nominal one (in translation only); the other camera's reported pose is off.
    left, right = f.cameras[0], f.cameras[1]
    np.testing.assert_allclose(left.T_aux_cam, t.cameras[0].T_aux_cam, atol=1e-12)
    np.testing.assert_allclose(t.T_base_aux[:3, :3], source.rig.T_base_aux[:3, :3], atol=1e-12)
    assert 0.005 < np.linalg.norm(t.T_base_aux[:3, 3] - source.rig.T_base_aux[:3, 3]) < 0.1
    assert not np.allclose(right.T_aux_cam[:3, :3], t.cameras[1].T_aux_cam[:3, :3])
    # the encoders read q_true - dq_true (plus noise): the model posed at q + dq_true is the real machine
    robot = source.robot
    np.testing.assert_allclose(f.q + t.dq_true, t.q_true, atol=0.01)
    tip_model = robot.tip_pose(f.q, t.dq_true)[:3, 3]
    tip_real = robot.tip_pose(t.q_true)[:3, 3]
    assert np.linalg.norm(tip_model - tip_real) < 0.01


def test_the_strike_cycle_reports_each_rock_top_it_strikes_once_at_its_frame():
    source = SimSource("strike-cycle-2", 85, seed=0)
    tops = source._rock_tops()
    assert len(source.strikes) == 2  # one strike per rock, 40 frames each
    tip = source.robot.link_names[source.robot.tip_index]
    for index, point in source.strikes.items():
        np.testing.assert_allclose(source.robot.link_poses(source.q_true[index])[tip][:3, 3], point, atol=0.005)
        assert min(np.linalg.norm(tops - point, axis=1)) == 0.0
    first, second = sorted(source.strikes)
    frame = SimpleNamespace(index=first - 1)
    assert source.take_visited(frame) == []
    (struck,) = source.take_visited(SimpleNamespace(index=second - 1))
    np.testing.assert_array_equal(struck, source.strikes[first])
    assert len(source.take_visited(SimpleNamespace(index=84))) == 1
    assert source.take_visited(SimpleNamespace(index=84)) == []


def test_a_given_layout_replaces_the_seeds_rocks_and_keeps_the_rest_of_the_scene():
    import dataclasses

    settled = SimSource("rocks-2", 1, 7)
    moved = [dataclasses.replace(r, T_base_rock=r.T_base_rock + np.r_[[[0, 0, 0, 0.05]] * 3, [[0, 0, 0, 0]]])
             for r in settled.rocks]  # fmt: skip
    again = SimSource("rocks-2", 1, 7, rocks=moved)
    assert again.name == settled.name + ":moved"
    np.testing.assert_allclose(again.frame(0).truth.rocks[0].T_base_rock, moved[0].T_base_rock)
    np.testing.assert_allclose(again.rig_truth.T_base_aux, settled.rig_truth.T_base_aux)
    np.testing.assert_array_equal(again.frame(0).q, settled.frame(0).q)
