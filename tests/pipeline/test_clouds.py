import dataclasses

import cv2
import numpy as np
import pytest
from support.shapes import unchecked

from pipeline.clouds import depth_points_aux, flying_pixels, kept, valid_depth, workspace_filter
from pipeline.config import AcquisitionParams, WorkspaceParams
from pipeline.geometry import make_T, rot_z, transform_points, unproject

K = np.array([[500.0, 0.0, 40.0], [0.0, 400.0, 20.0], [0.0, 0.0, 1.0]])
# A sector about the swing axis: 0.9-3.3 m, +-1 rad, floor 0.36 m below the swing frame, roof 2.4 m above it.
SECTOR = WorkspaceParams(
    r_min_m=0.9, r_max_m=3.3, theta_min_rad=-1.0, theta_max_rad=1.0, floor_offset_m=-0.36, roof_offset_m=2.4
)


def test_depth_points_aux_is_unproject_then_transform():
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 4.0, (30, 50)).astype(np.float32)
    depth[rng.random((30, 50)) < 0.2] = np.nan
    T_aux_cam = make_T(rot_z(0.7), np.array([1.0, -2.0, 3.0]))
    expected = transform_points(T_aux_cam, unproject(depth, K)[0].astype(np.float64))
    for _ in range(2):  # the second call uses the cached rays
        np.testing.assert_allclose(depth_points_aux(depth, K, T_aux_cam), expected, atol=1e-5)


def test_depth_points_aux_hand_computed_and_empty():
    depth = np.full((3, 4), np.nan, np.float32)
    assert depth_points_aux(depth, K, np.eye(4)).shape == (0, 3)
    depth[2, 3] = 2.0
    np.testing.assert_allclose(depth_points_aux(depth, K, np.eye(4)), [[(3 - 40) / 250, (2 - 20) / 200, 2.0]])


def test_valid_depth_range():
    d = np.array([[0.1, 1.0, 9.0, np.nan]], np.float32)
    out = valid_depth(d, AcquisitionParams(min_depth_m=0.3, max_depth_m=8.0))
    assert np.isnan(out[0, [0, 2, 3]]).all() and out[0, 1] == 1.0


@pytest.mark.parametrize(
    ("point", "kept"),
    [
        ((2.0, 0.0, 0.5), True),
        ((0.5, 0.0, 0.5), False),  # inside r_min: the cab
        ((3.5, 0.0, 0.5), False),  # beyond r_max
        ((0.0, 2.0, 0.5), False),  # azimuth 90 deg, beyond theta_max = 1 rad
        ((2.0, 0.0, -0.33), False),  # not z_min above the floor (0.36 m below the swing frame)
        ((2.0, 0.0, 2.5), False),  # above the roof
    ],
)
def test_workspace_filter_conditions(point, kept):
    assert workspace_filter(np.array([point], np.float32), SECTOR)[0] == kept


def test_workspace_planes_are_oriented_independently():
    # A roof sloping down towards +x: z < 2.8 - 0.5 x.
    n = np.array([0.5, 0.0, 1.0]) / np.linalg.norm([0.5, 0.0, 1.0])
    params = dataclasses.replace(
        SECTOR, roof_normal=tuple(n), roof_offset_m=2.8 / np.linalg.norm([0.5, 0.0, 1.0]), z_min_m=-10
    )
    points = np.array([[1.0, 0.0, 2.2], [3.0, 0.0, 2.2]], np.float32)
    np.testing.assert_array_equal(workspace_filter(points, params), [True, False])


def test_flying_pixels_between_two_surfaces_are_dropped():
    # A 1 m step: columns 0-4 at 2 m, columns 5-9 at 3 m; column 5 of row 2 reads 2.5 m (a flying pixel).
    depth = np.full((5, 10), 3.0, np.float32)
    depth[:, :5] = 2.0
    depth[2, 5] = 2.5
    depth[0, 0] = np.nan
    flying = flying_pixels(depth, 0.1)
    # only the in-between pixel: both surfaces at the edge are kept, as are the hole and the pixels next to it
    assert np.argwhere(flying).tolist() == [[2, 5]]
    # on the stride-2 grid, the 3x3 neighbourhood is still the full-resolution one
    depth[2, 4] = 2.5
    assert np.argwhere(flying_pixels(depth, 0.1, stride=2)).tolist() == [[1, 2]]


def test_flying_pixels_match_a_morphological_oracle():
    # The definition spelled out with OpenCV: erosion (dilation) of the map with NaN read as +inf (-inf) over the
    # full-resolution 3x3 neighbourhood, sampled on the grid. Random maps with holes, odd sizes and strides 1-3.
    def oracle(depth: np.ndarray, threshold: float, stride: int) -> np.ndarray:
        kernel = np.ones((3, 3), np.uint8)
        nearest = cv2.erode(np.where(np.isnan(depth), np.inf, depth).astype(np.float32), kernel)[::stride, ::stride]
        farthest = cv2.dilate(np.where(np.isnan(depth), -np.inf, depth).astype(np.float32), kernel)[::stride, ::stride]
        grid = depth[::stride, ::stride]
        with np.errstate(invalid="ignore"):
            return (grid - nearest > threshold) & (farthest - grid > threshold)

    rng = np.random.default_rng(3)
    found = 0
    for shape in ((1, 1), (2, 7), (5, 4), (9, 12), (31, 17)):
        depth = rng.uniform(1.0, 3.0, shape).astype(np.float32)
        depth[rng.random(shape) < 0.3] = np.nan
        for stride in (1, 2, 3):
            flying = flying_pixels(depth, 0.4, stride)
            assert flying.shape == depth[::stride, ::stride].shape
            np.testing.assert_array_equal(flying, oracle(depth, 0.4, stride))
            found += int(flying.sum())
    assert found > 50  # the maps do have flying pixels to find
    with pytest.raises(ValueError, match="stride"):
        flying_pixels(depth, 0.4, 0)


def test_flying_pixels_off_and_smooth_slopes_untouched():
    slope = np.tile(np.linspace(2.0, 3.0, 40, dtype=np.float32), (6, 1))  # 2.5 cm per pixel
    assert not flying_pixels(slope, 0.1).any()
    assert not flying_pixels(np.array([[2.0, 2.5, 3.0]], np.float32), 0.0).any()


@pytest.mark.parametrize("theta", [(-1.0, 1.0), (-2.5, 2.5), (0.2, 0.9), (-np.pi, np.pi)])
def test_workspace_filter_in_another_frame_matches_the_swing_frame(theta):
    rng = np.random.default_rng(3)
    params = dataclasses.replace(SECTOR, theta_min_rad=theta[0], theta_max_rad=theta[1])
    T_swing_aux = make_T(rot_z(0.4), np.array([2.0, 0.1, 0.04]))
    points_aux = rng.uniform([-4, -4, -1], [2, 4, 3], (20000, 3)).astype(np.float32)
    points_swing = transform_points(T_swing_aux, points_aux.astype(np.float64))
    x, y = points_swing[:, 0], points_swing[:, 1]
    r, az, z = np.hypot(x, y), np.arctan2(y, x), points_swing[:, 2]
    expected = (r >= 0.9) & (r <= 3.3) & (az >= theta[0]) & (az <= theta[1]) & (z + 0.36 > 0.05) & (z - 2.4 < 0)
    kept = workspace_filter(points_aux, params, T_swing_aux)
    assert kept.sum() > 500
    assert (kept != expected).mean() < 1e-3  # float32 rounding at the boundaries


def test_workspace_filter_of_no_points():
    assert workspace_filter(np.zeros((0, 3), np.float32), SECTOR).shape == (0,)


def test_kept_rows_are_those_of_the_mask_and_a_wrong_mask_is_refused():
    rng = np.random.default_rng(4)
    cloud = rng.normal(size=(1000, 3)).astype(np.float32)
    keep = rng.random(1000) < 0.3
    np.testing.assert_array_equal(kept(cloud, keep), cloud[keep])
    np.testing.assert_array_equal(kept(cloud[:, 0], keep), cloud[keep, 0])
    with unchecked(), pytest.raises(IndexError, match="shape \\(999,\\)"):
        kept(cloud, keep[:-1])  # np.compress alone would truncate the cloud to the mask
    with unchecked(), pytest.raises(IndexError, match="dtype int64"):
        kept(cloud, keep.astype(np.int64))
