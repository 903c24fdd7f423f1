"""Point clouds from depth maps (paper, "Point cloud generation and fusion"; stride from "Sensor data acquisition")."""

from __future__ import annotations

import functools

import cv2
import numpy as np

from pipeline.config import AcquisitionParams, WorkspaceParams
from pipeline.geometry import pixel_rays


def valid_depth(depth_m: np.ndarray, params: AcquisitionParams) -> np.ndarray:
    """(H, W) float32 depth with readings outside the sensor's range set to NaN."""
    with np.errstate(invalid="ignore"):
        out_of_range = (depth_m < params.min_depth_m) | (depth_m > params.max_depth_m)
    return np.where(out_of_range, np.float32(np.nan), depth_m)


_NEIGHBOURHOOD = np.ones((3, 3), np.uint8)


def flying_pixels(depth_m: np.ndarray, threshold_m: float, stride: int = 1) -> np.ndarray:
    """(H, W) float32 depth -> (ceil(H / stride), ceil(W / stride)) bool: the "flying pixels" on the stride grid,
    pixels more than `threshold_m` from both the nearest and the farthest valid depth of their 3x3 neighbourhood (in
    the full-resolution image). Stereo matching windows straddling a depth edge report depths between the two
    surfaces; such points float in free space, where no filter downstream (self-filter, grizzly filter) can tell them
    from an object. Pixels on either surface of an edge are kept. `threshold_m` <= 0 finds none."""
    grid = depth_m[::stride, ::stride]
    if threshold_m <= 0:
        return np.zeros(grid.shape, bool)
    nearest = cv2.erode(cv2.patchNaNs(depth_m.copy(), np.inf), _NEIGHBOURHOOD)[::stride, ::stride]
    farthest = cv2.dilate(cv2.patchNaNs(depth_m.copy(), -np.inf), _NEIGHBOURHOOD)[::stride, ::stride]
    with np.errstate(invalid="ignore"):
        return (grid - nearest > threshold_m) & (farthest - grid > threshold_m)


@functools.lru_cache(maxsize=16)
def _rays_aux(K_bytes: bytes, R_bytes: bytes, height: int, width: int) -> np.ndarray:
    """(H * W, 3) float32 R K^-1 u~ per pixel: the ray directions (z = 1 in the camera) expressed in the aux frame."""
    K = np.frombuffer(K_bytes).reshape(3, 3)
    R = np.frombuffer(R_bytes).reshape(3, 3)
    return (pixel_rays(K, height, width).reshape(-1, 3) @ R.T).astype(np.float32)


def depth_points_aux(depth_m: np.ndarray, K: np.ndarray, T_aux_cam: np.ndarray) -> np.ndarray:
    """(N, 3) float32 points p = d K^-1 u~ of the valid pixels of a depth map with intrinsics K, in the aux frame.

    The rays are cached per camera (intrinsics, rotation, size): per frame only the valid depths are scaled.
    """
    K = np.ascontiguousarray(K, np.float64)
    R = np.ascontiguousarray(T_aux_cam[:3, :3], np.float64)
    rays = _rays_aux(K.tobytes(), R.tobytes(), *depth_m.shape)
    d = depth_m.reshape(-1)
    valid = np.flatnonzero(np.isfinite(d))
    return rays[valid] * d[valid, None] + T_aux_cam[:3, 3].astype(np.float32)


def workspace_filter(
    points: np.ndarray, params: WorkspaceParams, T_swing_points: np.ndarray | None = None
) -> np.ndarray:
    """(N, 3) points (in the frame T_swing_points maps into the swing-axis frame; default: already in it) -> (N,) bool
    keep: inside the cylindrical sector, above the floor plane by more than z_min and below the roof plane (paper's
    three conditions; the planes may be tilted independently).

    The swing-frame x, y and the two plane heights are affine in the points, so one (4, 3) x (3, N) product gives all
    four; the angular limits are half-plane tests on (x, y) when the sector spans at most pi (arctan2 otherwise)."""
    T = np.eye(4) if T_swing_points is None else np.asarray(T_swing_points, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    n_floor, n_roof = np.asarray(params.floor_normal, np.float64), np.asarray(params.roof_normal, np.float64)
    rows = np.stack([R[0], R[1], n_floor @ R, n_roof @ R])  # (4, 3)
    offsets = np.array([t[0], t[1], n_floor @ t - params.floor_offset_m, n_roof @ t - params.roof_offset_m])
    # (4, 3) @ (3, N) gives the four quantities as contiguous rows: the (N, 4) product's columns are strided, which
    # made every test below about twice as slow (8 vs 4.5 ms for 236k points).
    xyzz = rows.astype(np.float32) @ np.asarray(points, np.float32).T + offsets.astype(np.float32)[:, None]
    x, y, z_floor, z_roof = xyzz
    r2 = x * x + y * y
    keep = (r2 >= params.r_min_m**2) & (r2 <= params.r_max_m**2) & (z_floor > params.z_min_m) & (z_roof < 0.0)
    width = params.theta_max_rad - params.theta_min_rad
    if width <= np.pi:
        lo, hi = params.theta_min_rad, params.theta_max_rad
        keep &= (np.cos(lo) * y - np.sin(lo) * x >= 0) & (x * np.sin(hi) - y * np.cos(hi) >= 0)
    elif width < 2 * np.pi:
        theta = np.arctan2(y, x)
        keep &= (theta >= params.theta_min_rad) & (theta <= params.theta_max_rad)
    return keep


def voxelise(points: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points -> ((V, 3) float64 mean of the points in each occupied voxel, (N,) int64 voxel of each point).

    Voxels are the cells of a grid with its corners at multiples of voxel_m, ordered by their grid key.
    """
    points = np.asarray(points).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    cell = np.floor(points / voxel_m).astype(np.int64)
    cell -= cell.min(axis=0)
    span = cell.max(axis=0) + 1
    key = (cell[:, 0] * span[1] + cell[:, 1]) * span[2] + cell[:, 2]
    _, inverse = np.unique(key, return_inverse=True)
    count = np.bincount(inverse)
    means = np.stack([np.bincount(inverse, weights=points[:, k]) for k in range(3)], axis=1) / count[:, None]
    return means, inverse
