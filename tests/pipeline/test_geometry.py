"""Convention pins for the camera model and transforms, with hand-computed values."""

import numpy as np
import pytest

from pipeline.geometry import (
    intrinsics_from_fov,
    invert,
    look_at,
    make_T,
    padded_to_bucket,
    project,
    rot_z,
    transform_points,
    unproject,
)

# Asymmetric on purpose: fx != fy and the principal point off-centre, so a swapped axis shows.
K = np.array([[500.0, 0.0, 40.0], [0.0, 400.0, 20.0], [0.0, 0.0, 1.0]])


def test_T_a_b_maps_points_from_b_into_a():
    # Frame b sits 1 m along x of a, rotated +90 deg about z: b's x axis is a's y axis.
    T_a_b = make_T(rot_z(np.pi / 2), np.array([1.0, 0.0, 0.0]))
    p_a = transform_points(T_a_b, np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(p_a, [[1.0, 1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(transform_points(invert(T_a_b), p_a), [[1.0, 0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(invert(T_a_b) @ T_a_b, np.eye(4), atol=1e-12)


def test_project_hand_computed_pixel():
    # p_cam = (0.2, -0.1, 2): u = 500 * 0.1 + 40 = 90, v = 400 * -0.05 + 20 = 0.
    uv, z = project(K, np.eye(4), np.array([[0.2, -0.1, 2.0]]))
    np.testing.assert_allclose(uv, [[90.0, 0.0]])
    np.testing.assert_allclose(z, [2.0])


def test_project_behind_camera_is_nan():
    uv, z = project(K, np.eye(4), np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]))
    assert np.all(np.isnan(uv))
    assert z[0] == -1.0


def test_unproject_inverts_project_and_respects_stride():
    depth = np.full((6, 8), np.nan, np.float32)
    depth[2, 6] = 3.0  # row 2 (v), column 6 (u)
    depth[1, 1] = 5.0  # off the stride-2 grid: dropped
    points, pixels = unproject(depth, K, stride=2)
    np.testing.assert_array_equal(pixels, [[2, 6]])
    # hand-computed: x = (6 - 40) / 500 * 3, y = (2 - 20) / 400 * 3
    np.testing.assert_allclose(points, [[(6 - 40) / 500 * 3, (2 - 20) / 400 * 3, 3.0]], rtol=1e-6)
    uv, _ = project(K, np.eye(4), points.astype(np.float64))
    np.testing.assert_allclose(uv, [[6.0, 2.0]], atol=1e-4)


@pytest.mark.parametrize("shape", [(0, 0), (1, 1), (3, 5)])
def test_unproject_degenerate_sizes(shape):
    points, pixels = unproject(np.full(shape, np.nan, np.float32), K, stride=2)
    assert points.shape == (0, 3) and pixels.shape == (0, 2)


def test_look_at_optical_frame_convention():
    # Camera 3 m above the origin looking straight down with image-up towards +x: z forward is world -z.
    T_world_cam = look_at(np.array([0.0, 0.0, 3.0]), np.zeros(3), up=np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(T_world_cam[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)
    # image y (down) points away from "up"
    np.testing.assert_allclose(T_world_cam[:3, 1], [-1.0, 0.0, 0.0], atol=1e-12)
    uv, z = project(K, invert(T_world_cam), np.zeros((1, 3)))
    np.testing.assert_allclose(uv, [[40.0, 20.0]], atol=1e-9)
    np.testing.assert_allclose(z, [3.0])


def test_intrinsics_from_fov():
    K_fov = intrinsics_from_fov(960, 600, np.deg2rad(90.0))
    np.testing.assert_allclose(K_fov[0, 0], 480.0)
    np.testing.assert_allclose(K_fov[:2, 2], [479.5, 299.5])


def test_padded_to_bucket_keeps_the_points_then_zeros_up_to_a_power_of_two():
    points = np.arange(300 * 3, dtype=np.float64).reshape(300, 3)
    padded = padded_to_bucket(points)
    assert padded.shape == (512, 3) and padded.dtype == np.float32
    np.testing.assert_array_equal(padded[:300], points.astype(np.float32))
    assert not padded[300:].any()
    assert [len(padded_to_bucket(np.zeros((n, 3)))) for n in (0, 1, 256, 257)] == [256, 256, 256, 512]
    assert len(padded_to_bucket(np.zeros((5, 3)), min_bucket=4)) == 8
