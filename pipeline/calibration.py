"""Offline system calibration (paper, "Offline system calibration"): camera extrinsics by ICP, then the aux frame's
position and the joint zero offsets by reprojection-error minimisation over clicked keypoints.

1. ICP: one camera is fixed (its pose in the aux frame T_aux is set by inspection); the others are registered to it
   by point-to-point ICP (Open3D) between their clouds p = d K^-1 u~ of a static scene, coarse to fine.
2. Keypoints: records (camera c, fixed frame j, pixel u, configuration q). The model's keypoint of frame j is
   p_j + R_j p^{+side}_j, an offset along the joint axis onto the arm's side facing the camera (zero for the tip),
   with T_j = T_aux^-1 FK(q + dq, j), projected with C = K [R^T | -R^T t].
   Step 1 estimates p_aux from the boom frame alone at dq = 0 (L_aux); step 2 estimates dq with p_aux fixed,
   weighting the joint frames by lambda = 0.2 against the tip (L_offsets). Step 3, not in the paper, refines p_aux
   and dq together over every keypoint with equal weights: the least-squares estimate under the same click noise on
   every keypoint. Step 1 sees only the boom's keypoints (a quarter of them) and step 2 cannot correct what step 1
   got wrong, so under click noise the two steps alone leave p_aux and dq further off than step 3 does
   (docs/experiments/solvers.md); step 3 starts from them, so it needs no good initial guess of its own.
   All steps are minimised with Levenberg-Marquardt on JAX Jacobians of the residuals (the paper used SGD on Brax
   gradients), written in pipeline/least_squares.py: optimistix's and jaxopt's LM reach the same minima but take
   longer per step as the steps call them (docs/experiments/solvers.md). Each step first checks that its keypoints
   determine its unknowns and refuses when they do not (`Underdetermined`, saying what to add); its Solve carries
   the standard errors.

Nothing here writes files: the `*_to_*` functions return text or dicts, which the workbench writes atomically.
"""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import jax
import jax.numpy as jnp
import numpy as np

from pipeline.clouds import flying_pixels
from pipeline.config import ConfigError, RobotCalibration, from_dict, read_mapping, to_dict
from pipeline.frames import CameraFrame, Frame, check_transform
from pipeline.geometry import invert, make_T, transform_points, unproject
from pipeline.least_squares import Observability, Solve, Underdetermined, levenberg_marquardt
from pipeline.o3d import o3d
from pipeline.robot import Robot, Role

# ---------------------------------------------------------------------------------------------------------------
# Camera extrinsics by ICP


@dataclass(frozen=True)
class IcpParams:
    stride: int = 1
    """Pixel stride of the clouds. Point-to-point ICP is biased by the sampling, so every pixel is used by default:
    a coarser stride is faster and registers further off (docs/experiments/solvers.md)."""
    min_depth_m: float = 0.3
    """Depths below this are invalid."""
    max_depth_m: float = 6.0
    """Depths above this are invalid (far, noisy stereo)."""
    flying_pixel_threshold_m: float = 0.10
    """Stereo flying pixels at depth edges are dropped (see AcquisitionParams); 0 disables."""
    crop_min_aux: tuple[float, float, float] | None = None
    """Lower corner of the aux-frame box kept for registration: the grate, the rocks and what stands on it. The
    floor must be left out (its plane lets point-to-point ICP slide). None: the box around the site's grate
    (`around_grate`)."""
    crop_max_aux: tuple[float, float, float] | None = None
    """Upper corner of the box kept; None: the box around the site's grate."""
    crop_around_grate_m: float = 0.45
    """The box around the grate reaches this far beyond its sides ..."""
    crop_below_grate_m: float = 0.3
    """... from this far below its top (above the floor it stands on) ..."""
    crop_above_grate_m: float = 1.5
    """... to this far above it."""
    crop_margin_m: float = 0.2
    """The moving camera's cloud is cropped at its initial guess with the box grown by this, to allow for its error."""
    voxels_m: tuple[float, ...] = (0.08, 0.04, 0.02, 0.01, 0.005)
    """Voxel sizes of the coarse-to-fine levels."""
    max_correspondence_m: tuple[float, ...] = (0.4, 0.15, 0.06, 0.03, 0.015)
    """Largest point pair distance per level (the first must exceed the initial guess's error at the scene)."""
    max_iterations: int = 60
    """ICP iterations per level."""

    def __post_init__(self) -> None:
        if len(self.voxels_m) != len(self.max_correspondence_m) or not self.voxels_m:
            raise ConfigError("icp: voxels_m and max_correspondence_m need the same, non-zero, number of levels")
        if (self.crop_min_aux is None) != (self.crop_max_aux is None):
            raise ConfigError("icp: give both crop_min_aux and crop_max_aux, or neither")

    def around_grate(self, T_aux_grizzly: np.ndarray, size_m: float) -> IcpParams:
        """These parameters with the crop box, where they give none, around a grate of side `size_m` whose top's
        centre is at `T_aux_grizzly` (the aux-frame box that holds the grate's box grown by the margins)."""
        if self.crop_min_aux is not None:
            return self
        h = size_m / 2 + self.crop_around_grate_m
        heights = (-self.crop_below_grate_m, self.crop_above_grate_m)
        corners = np.array([(x, y, z) for x in (-h, h) for y in (-h, h) for z in heights])
        corners_aux = transform_points(np.asarray(T_aux_grizzly, np.float64), corners)
        lo, hi = (tuple(float(v) for v in np.round(f(corners_aux, axis=0), 9)) for f in (np.min, np.max))
        return replace(self, crop_min_aux=lo, crop_max_aux=hi)


@dataclass(frozen=True, eq=False)
class IcpResult:
    T_aux_cam: np.ndarray  # (4, 4) the moving camera's estimated pose in the aux frame
    fitness: float  # share of the moving cloud's points with a correspondence at the finest level
    inlier_rmse_m: float  # RMS distance of those correspondences
    levels: list[dict]  # per level: voxel_m, points, fitness, inlier_rmse_m
    time_s: float


def median_depth(depths: Sequence[np.ndarray]) -> np.ndarray:
    """(H, W) float32 per-pixel median of a static scene's depth maps (NaN where no frame is valid): less noise."""
    stack = np.stack([np.asarray(d, np.float32) for d in depths])
    if len(stack) == 1:
        return stack[0].copy()
    valid = np.isfinite(stack)
    count = valid.sum(axis=0)
    ordered = np.sort(np.where(valid, stack, np.inf), axis=0)  # invalid values sort last
    lo = np.take_along_axis(ordered, np.maximum((count - 1) // 2, 0)[None], 0)[0]
    hi = np.take_along_axis(ordered, (count // 2)[None], 0)[0]
    return np.where(count > 0, 0.5 * (lo + hi), np.nan).astype(np.float32)


def camera_points(depth_m: np.ndarray, K: np.ndarray, params: IcpParams) -> np.ndarray:
    """(N, 3) float64 camera-frame points p = d K^-1 u~ of the valid pixels on the stride grid."""
    d = np.asarray(depth_m, np.float32).copy()
    d[~((d >= params.min_depth_m) & (d <= params.max_depth_m))] = np.nan
    if params.flying_pixel_threshold_m > 0:
        d[flying_pixels(d, params.flying_pixel_threshold_m)] = np.nan
    points, _ = unproject(d, K, params.stride)
    return points.astype(np.float64)


def _in_box(points: np.ndarray, lo: Sequence[float], hi: Sequence[float], margin: float = 0.0) -> np.ndarray:
    return np.all((points > np.asarray(lo) - margin) & (points < np.asarray(hi) + margin), axis=1)


def _cloud(points: np.ndarray):
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, np.float64))
    return cloud


def icp_extrinsics(
    points_fixed_aux: np.ndarray, points_moving_cam: np.ndarray, T_aux_moving_init: np.ndarray, params: IcpParams
) -> IcpResult:
    """Register the moving camera's cloud (its own frame) to the fixed camera's (aux frame) from an initial guess."""
    t0 = time.perf_counter()
    check_transform("icp", "T_aux_moving_init", T_aux_moving_init)
    if params.crop_min_aux is None or params.crop_max_aux is None:
        raise ValueError("icp: no crop box: give crop_min_aux and crop_max_aux, or the grate (IcpParams.around_grate)")
    target = _cloud(points_fixed_aux[_in_box(points_fixed_aux, params.crop_min_aux, params.crop_max_aux)])
    reg = o3d.pipelines.registration
    T = np.asarray(T_aux_moving_init, np.float64).copy()
    levels = []
    result = None
    for level, (voxel, distance) in enumerate(zip(params.voxels_m, params.max_correspondence_m, strict=True)):
        # The moving cloud is cropped with the same box where the current estimate puts it (grown at the first
        # level for the initial guess's error), so that neither cloud keeps what the other cannot match.
        margin = params.crop_margin_m if level == 0 else 0.0
        keep = _in_box(transform_points(T, points_moving_cam), params.crop_min_aux, params.crop_max_aux, margin)
        source = _cloud(points_moving_cam[keep])
        if len(source.points) < 100 or len(target.points) < 100:
            raise ValueError(
                f"icp: too few points in the crop box (moving {len(source.points)}, fixed {len(target.points)}); "
                "check the box, the depth range and the initial guess"
            )
        src, tgt = source.voxel_down_sample(voxel), target.voxel_down_sample(voxel)
        criteria = reg.ICPConvergenceCriteria(
            max_iteration=params.max_iterations, relative_fitness=1e-7, relative_rmse=1e-7
        )
        result = reg.registration_icp(src, tgt, distance, T, reg.TransformationEstimationPointToPoint(), criteria)
        T = np.asarray(result.transformation).copy()
        levels.append(
            {
                "voxel_m": voxel,
                "points": len(src.points),
                "fitness": float(result.fitness),
                "inlier_rmse_m": float(result.inlier_rmse),
            }
        )
    assert result is not None
    U, _, Vt = np.linalg.svd(T[:3, :3])  # re-orthonormalise (round-off of the composed updates)
    T[:3, :3] = U @ Vt
    return IcpResult(T, float(result.fitness), float(result.inlier_rmse), levels, time.perf_counter() - t0)


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """The cameras' extrinsics (and the intrinsics they were computed with): the file `workbench calibrate icp`
    writes and runs apply to their frames with `apply_camera_calibration`."""

    fixed: str
    """The camera held fixed by ICP, whose pose in aux was set by inspection."""
    T_aux_cams: dict[str, np.ndarray]
    """Camera name -> (4, 4) T_aux_cam."""
    K: dict[str, np.ndarray] = field(default_factory=dict)
    """Camera name -> (3, 3) intrinsics (the vendor's), used by the keypoint calibration's projections."""

    def __post_init__(self) -> None:
        if self.fixed not in self.T_aux_cams:
            raise ConfigError(f"cameras.fixed: {self.fixed!r} is not among {sorted(self.T_aux_cams)}")
        for name, T in self.T_aux_cams.items():
            try:
                check_transform("cameras", f"T_aux_cams.{name}", np.asarray(T, np.float64))
            except ValueError as e:
                raise ConfigError(str(e)) from None
        for name, K in self.K.items():
            if np.shape(K) != (3, 3):
                raise ConfigError(f"cameras.K.{name}: expected a 3x3 matrix")


def load_camera_calibration(path) -> CameraCalibration:
    data = read_mapping(path)
    try:
        return from_dict(CameraCalibration, data, "cameras")
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def apply_camera_calibration(frame: Frame, calibration: CameraCalibration) -> Frame:
    """The frame with each calibrated camera's T_aux_cam replaced (cameras not in the file keep theirs)."""
    cameras = tuple(
        CameraFrame(c.name, c.rgb, c.depth_m, c.K, calibration.T_aux_cams[c.name], c.stamp)
        if c.name in calibration.T_aux_cams
        else c
        for c in frame.cameras
    )
    return Frame(frame.index, frame.stamp, cameras, frame.q, frame.truth)


def calibrate_cameras(
    depths: dict[str, np.ndarray],
    K: dict[str, np.ndarray],
    fixed: str,
    T_aux_fixed: np.ndarray,
    initial: dict[str, np.ndarray],
    params: IcpParams,
) -> tuple[CameraCalibration, dict[str, IcpResult]]:
    """Every camera but `fixed` registered to it: (the calibration, the ICP result per moving camera)."""
    points_fixed = transform_points(T_aux_fixed, camera_points(depths[fixed], K[fixed], params))
    results = {
        name: icp_extrinsics(points_fixed, camera_points(depths[name], K[name], params), initial[name], params)
        for name in depths
        if name != fixed
    }
    T = {name: (np.asarray(T_aux_fixed, np.float64) if name == fixed else results[name].T_aux_cam) for name in depths}
    return CameraCalibration(fixed, T, {n: np.asarray(k, np.float64) for n, k in K.items()}), results


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error [m], rotation error [deg]) of an estimated pose against the truth."""
    E = invert(T_true) @ T_est
    cos = np.clip((np.trace(E[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])), float(np.rad2deg(np.arccos(cos)))


def perturb(T: np.ndarray, translation_m: float, rotation_deg: float, rng: np.random.Generator) -> np.ndarray:
    """T moved by `translation_m` and turned by `rotation_deg` about its own origin, in random directions."""
    axis, direction = rng.normal(size=3), rng.normal(size=3)
    axis, direction = axis / np.linalg.norm(axis), direction / np.linalg.norm(direction)
    angle = np.deg2rad(rotation_deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx
    out = np.asarray(T, np.float64).copy()
    out[:3, :3] = T[:3, :3] @ R
    out[:3, 3] = T[:3, 3] + translation_m * direction
    return out


# ---------------------------------------------------------------------------------------------------------------
# The keypoint dataset

KEYPOINT_COLUMNS = ("camera", "sample", "frame", "side", "u_px", "v_px", "q0", "q1", "q2", "q3")
KEYPOINT_FILE_HEADER = """\
# hammer-workbench keypoint dataset, version 1 (CSV; lines starting with # are comments).
# One clicked keypoint per row:
#   camera  the camera whose image was clicked (as in the frames, e.g. left, right)
#   sample  index of the stored capture (synchronised images + joint angles) the click was made on
#   frame   the fixed frame clicked: a joint name (its axis) or the chisel-tip frame
#   side    +1 / -1: the keypoint is offset along the joint axis onto that side of the arm; 0: no offset (the tip)
#   u_px, v_px  the pixel clicked (u right, v down; 0, 0 is the centre of the top-left pixel)
#   q0..q3  the joint angles measured with the images [rad] (swing, boom, arm, hammer)
"""


@dataclass(frozen=True)
class Keypoint:
    camera: str
    sample: int
    frame: str
    side: int
    u: float
    v: float
    q: tuple[float, float, float, float]


def keypoints_to_csv(keypoints: Sequence[Keypoint]) -> str:
    out = io.StringIO()
    out.write(KEYPOINT_FILE_HEADER)
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(KEYPOINT_COLUMNS)
    for k in keypoints:
        writer.writerow(
            [k.camera, k.sample, k.frame, k.side, repr(float(k.u)), repr(float(k.v)), *(repr(float(x)) for x in k.q)]
        )
    return out.getvalue()


def keypoints_from_csv(text: str, where: str = "keypoints") -> list[Keypoint]:
    """Parse a keypoint file's text; a bad row raises ConfigError naming its line."""
    rows = [(i, line) for i, line in enumerate(text.splitlines(), 1) if line.strip() and not line.startswith("#")]
    if not rows:
        raise ConfigError(f"{where}: empty file (expected the header {','.join(KEYPOINT_COLUMNS)})")
    header = [c.strip() for c in rows[0][1].split(",")]
    if tuple(header) != KEYPOINT_COLUMNS:
        raise ConfigError(f"{where}: line {rows[0][0]}: expected the header {','.join(KEYPOINT_COLUMNS)}")
    out = []
    for lineno, line in rows[1:]:
        cells = next(csv.reader([line]))
        if len(cells) != len(KEYPOINT_COLUMNS):
            raise ConfigError(f"{where}: line {lineno}: expected {len(KEYPOINT_COLUMNS)} values, got {len(cells)}")
        try:
            k = Keypoint(
                cells[0].strip(),
                int(cells[1]),
                cells[2].strip(),
                int(cells[3]),
                float(cells[4]),
                float(cells[5]),
                tuple(float(c) for c in cells[6:10]),  # type: ignore[arg-type]
            )
        except ValueError as e:
            raise ConfigError(f"{where}: line {lineno}: {e}") from None
        if k.side not in (-1, 0, 1) or not np.all(np.isfinite([k.u, k.v, *k.q])):
            raise ConfigError(f"{where}: line {lineno}: side must be -1, 0 or 1 and numbers finite")
        out.append(k)
    return out


@dataclass(frozen=True, eq=False)
class KeypointModel:
    """The fixed frames that are clicked: the links driven by the joints after the swing (their frames' origins lie
    on the joint axes) and the chisel tip, each with its half-width along the joint axis (side offsets)."""

    names: tuple[str, ...]  # e.g. ("boom", "arm", "hammer", "chisel_tip"): the joint names, then the tip frame
    link_index: np.ndarray  # (F,) index into robot.link_names
    axis_link: np.ndarray  # (F, 3) unit joint axis in the link frame (zeros for the tip)
    half_width_m: np.ndarray  # (F, 2) offsets along the axis for side -1 and side +1 (<= 0 and >= 0)

    @classmethod
    def from_robot(cls, robot: Robot, radius_m: float = 0.2) -> KeypointModel:
        """Half-widths from each link mesh's vertices within `radius_m` of the link origin (its joint), along the
        axis: the arm's side surfaces at the joint, where the pins are clicked."""
        meshes = robot.link_meshes()
        names, links, axes, widths = [], [], [], []
        for role in (Role.BOOM, Role.ARM, Role.HAMMER):  # the swing joint is left out, as in the paper
            link = int(np.flatnonzero(robot.q_index == role)[0])
            axis = robot.axis[link]
            v = meshes.get(robot.link_names[link], (np.zeros((0, 3)), None))[0]
            near = v[np.linalg.norm(v, axis=1) < radius_m]
            d = (near if len(near) else v) @ axis
            names.append(robot.joint_names[role])
            links.append(link)
            axes.append(axis)
            widths.append((min(d.min(), 0.0), max(d.max(), 0.0)) if len(d) else (0.0, 0.0))
        names.append(robot.link_names[robot.tip_index])
        links.append(robot.tip_index)
        axes.append(np.zeros(3))
        widths.append((0.0, 0.0))
        return cls(tuple(names), np.array(links), np.array(axes, np.float64), np.array(widths, np.float64))

    def offset(self, frame: int, side: int) -> np.ndarray:
        """(3,) the keypoint in frame `frame`'s link frame for a side (-1, 0, +1)."""
        if side == 0:
            return np.zeros(3)
        return self.axis_link[frame] * self.half_width_m[frame, 0 if side < 0 else 1]

    def facing_side(self, robot: Robot, frame: int, q: np.ndarray, dq: np.ndarray, p_base_cam: np.ndarray) -> int:
        """The side of frame `frame` whose surface faces a camera at `p_base_cam` (0 for frames without width)."""
        if not np.any(self.axis_link[frame]):
            return 0
        T = robot.fk(np.asarray(q, np.float64), dq)[self.link_index[frame]]
        axis_base = T[:3, :3] @ self.axis_link[frame]
        return 1 if float(axis_base @ (p_base_cam - T[:3, 3])) >= 0 else -1


@dataclass(frozen=True, eq=False)
class KeypointArrays:
    """A dataset as the arrays the losses take (one row per keypoint)."""

    frame: np.ndarray  # (N,) int index into KeypointModel.names
    link: np.ndarray  # (N,) int index into robot.link_names
    offset_link: np.ndarray  # (N, 3) the keypoint in its link frame
    q: np.ndarray  # (N, 4)
    uv: np.ndarray  # (N, 2) clicked pixels
    K: np.ndarray  # (N, 3, 3)
    T_cam_aux: np.ndarray  # (N, 4, 4)

    def subset(self, mask: np.ndarray) -> KeypointArrays:
        return KeypointArrays(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))


def keypoint_arrays(keypoints: Sequence[Keypoint], model: KeypointModel, cameras: CameraCalibration) -> KeypointArrays:
    """Arrays of a dataset; unknown cameras or frames raise ConfigError."""
    rows = []
    for n, k in enumerate(keypoints):
        if k.frame not in model.names:
            raise ConfigError(f"keypoint {n}: frame {k.frame!r} is not one of {model.names}")
        if k.camera not in cameras.T_aux_cams or k.camera not in cameras.K:
            raise ConfigError(f"keypoint {n}: camera {k.camera!r} has no extrinsics and intrinsics")
        j = model.names.index(k.frame)
        rows.append((j, model.offset(j, k.side), k, cameras.K[k.camera], invert(cameras.T_aux_cams[k.camera])))
    if not rows:
        z = np.zeros
        return KeypointArrays(z(0, int), z(0, int), z((0, 3)), z((0, 4)), z((0, 2)), z((0, 3, 3)), z((0, 4, 4)))
    return KeypointArrays(
        frame=np.array([r[0] for r in rows]),
        link=model.link_index[[r[0] for r in rows]],
        offset_link=np.array([r[1] for r in rows]),
        q=np.array([r[2].q for r in rows], np.float64),
        uv=np.array([(r[2].u, r[2].v) for r in rows], np.float64),
        K=np.array([r[3] for r in rows], np.float64),
        T_cam_aux=np.array([r[4] for r in rows], np.float64),
    )


# ---------------------------------------------------------------------------------------------------------------
# Reprojection error minimisation (JAX)


def _project(robot: Robot, q, link, offset_link, K, T_cam_aux, R_base_aux, p_aux, dq) -> jnp.ndarray:
    T_base_link = robot.fk_jax(q, dq)[jnp.arange(q.shape[0]), link]
    p_base = jnp.einsum("nij,nj->ni", T_base_link[:, :3, :3], offset_link) + T_base_link[:, :3, 3]
    p_aux_pts = (p_base - p_aux) @ R_base_aux  # R^T (p - t) for each row
    p_cam = jnp.einsum("nij,nj->ni", T_cam_aux[:, :3, :3], p_aux_pts) + T_cam_aux[:, :3, 3]
    uvw = jnp.einsum("nij,nj->ni", K, p_cam)
    return uvw[:, :2] / uvw[:, 2:3]


_PROJECT_JIT: dict[int, Callable] = {}


def project_keypoints(
    robot: Robot, data: KeypointArrays, R_base_aux: jnp.ndarray, p_aux: jnp.ndarray, dq: jnp.ndarray
) -> jnp.ndarray:
    """(N, 2) model pixels u^ = proj(C (T_aux^-1 FK(q + dq, j) p^{+side}_j)), traceable in p_aux and dq."""
    arrays = (data.q, data.link, data.offset_link, data.K, data.T_cam_aux)
    return _project(robot, *map(jnp.asarray, arrays), R_base_aux, p_aux, dq)


def project_keypoints_np(robot: Robot, data: KeypointArrays, calibration: RobotCalibration) -> np.ndarray:
    """`project_keypoints` jitted (once per robot and dataset size) for numpy callers such as a GUI redraw."""
    fn = _PROJECT_JIT.get(id(robot))
    if fn is None:
        fn = _PROJECT_JIT.setdefault(id(robot), jax.jit(lambda *a: _project(robot, *a)))
    T = calibration.T_base_aux
    dq = np.asarray(calibration.joint_offsets, np.float64)
    return np.asarray(fn(data.q, data.link, data.offset_link, data.K, data.T_cam_aux, T[:3, :3], T[:3, 3], dq))


def reprojection_residuals(
    robot: Robot, data: KeypointArrays, R_base_aux: np.ndarray, weights: np.ndarray | None = None
) -> Callable[[jnp.ndarray, jnp.ndarray], jnp.ndarray]:
    """(p_aux, dq) -> flat sqrt(w) (u^ - u): the residuals whose squares sum to the weighted loss."""
    w = jnp.sqrt(jnp.ones(len(data.q)) if weights is None else jnp.asarray(weights, jnp.float64))[:, None]
    R = jnp.asarray(R_base_aux)
    uv = jnp.asarray(data.uv)

    def residuals(p_aux: jnp.ndarray, dq: jnp.ndarray) -> jnp.ndarray:
        return (w * (project_keypoints(robot, data, R, p_aux, dq) - uv)).reshape(-1)

    return residuals


P_AUX_UNKNOWNS = ("p_aux.x", "p_aux.y", "p_aux.z")


def dq_unknowns(robot: Robot) -> tuple[str, ...]:
    return tuple(f"dq.{name}" for name in robot.joint_names)


@dataclass(frozen=True)
class Requirement:
    """What a step needs of the dataset: `need` of `what`, of which the dataset has `have`."""

    what: str
    have: int
    need: int

    @property
    def met(self) -> bool:
        return self.have >= self.need

    def __str__(self) -> str:
        return f"{self.what}: {self.have} of {self.need} needed"


def step_requirements(step: int, robot: Robot, model: KeypointModel, data: KeypointArrays) -> list[Requirement]:
    """The counts step 1, 2 or 3 needs before it can run: the frames it reads, and at least as many equations (two
    per keypoint) as unknowns. Meeting them is necessary, not sufficient: the solve also checks observability."""
    tip = len(model.names) - 1
    boom = Requirement(f"{model.names[0]} keypoints", int(np.sum(data.frame == 0)), 1)
    tips = Requirement(f"{model.names[tip]} keypoints", int(np.sum(data.frame == tip)), 1)
    n_dq = len(robot.joint_names)
    if step == 1:
        return [Requirement(boom.what, boom.have, -(-len(P_AUX_UNKNOWNS) // 2))]
    if step == 2:
        return [tips, Requirement("keypoints", len(data.q), -(-n_dq // 2))]
    if step == 3:
        return [boom, tips, Requirement("keypoints", len(data.q), -(-(len(P_AUX_UNKNOWNS) + n_dq) // 2))]
    raise ValueError(f"no step {step}: the steps are 1, 2 and 3")


def _solve_step(
    step: int,
    robot: Robot,
    model: KeypointModel,
    data: KeypointArrays,
    residuals: Callable[[jnp.ndarray], jnp.ndarray],
    x0: np.ndarray,
    unknowns: tuple[str, ...],
    on_iteration: Callable[[int, float], None] | None,
) -> Solve:
    """Run a step's solve after its requirements and observability; Underdetermined says what to add."""
    missing = [r for r in step_requirements(step, robot, model, data) if not r.met]
    if missing:
        raise Underdetermined(
            f"step {step} refused: {'; '.join(map(str, missing))}. Click more keypoints (each gives 2 equations), "
            "on captures where the arm is posed differently"
        )
    try:
        return levenberg_marquardt(residuals, x0, on_iteration=on_iteration, unknowns=unknowns)
    except Underdetermined as e:
        raise Underdetermined(f"step {step} refused: {e}. {_advice(e.observability)}", e.observability) from None


def _advice(seen: Observability | None) -> str:
    """What to click to determine the weakest unknowns."""
    joints = [u.removeprefix("dq.") for u in (seen.weakest if seen else ()) if u.startswith("dq.")]
    if joints:
        return (
            f"Add keypoints of the frames beyond the {', '.join(joints)} joint{'s' if len(joints) > 1 else ''}, "
            "on captures where it stands at other angles than in those clicked"
        )
    return "Add keypoints on more captures, with the arm in other poses, seen by both cameras"


def calibrate_p_aux(
    robot: Robot,
    model: KeypointModel,
    data: KeypointArrays,
    initial: RobotCalibration,
    on_iteration: Callable[[int, float], None] | None = None,
) -> tuple[RobotCalibration, Solve]:
    """Step 1: p_aux from the keypoints of the first fixed frame (the boom's) alone, at dq = 0 (L_aux)."""
    boom = data.subset(data.frame == 0)
    res = reprojection_residuals(robot, boom, initial.T_base_aux[:3, :3])
    zero = jnp.zeros(len(robot.joint_names))
    solve = _solve_step(
        1, robot, model, data, lambda p: res(p, zero), initial.T_base_aux[:3, 3], P_AUX_UNKNOWNS, on_iteration
    )
    T = make_T(initial.T_base_aux[:3, :3], solve.x)
    return RobotCalibration(T_base_aux=T, joint_offsets=initial.joint_offsets), solve


def calibrate_joint_offsets(
    robot: Robot,
    model: KeypointModel,
    data: KeypointArrays,
    calibration: RobotCalibration,
    lam: float = 0.2,
    on_iteration: Callable[[int, float], None] | None = None,
) -> tuple[RobotCalibration, Solve]:
    """Step 2: dq with p_aux fixed (L_offsets): the joint frames weighted by `lam`, the tip (last frame) by 1."""
    tip = len(model.names) - 1
    weights = np.where(data.frame == tip, 1.0, lam)
    res = reprojection_residuals(robot, data, calibration.T_base_aux[:3, :3], weights)
    p_aux = jnp.asarray(calibration.T_base_aux[:3, 3])
    x0 = np.asarray(calibration.joint_offsets, np.float64)
    solve = _solve_step(2, robot, model, data, lambda dq: res(p_aux, dq), x0, dq_unknowns(robot), on_iteration)
    offsets = tuple(float(v) for v in solve.x)
    return RobotCalibration(T_base_aux=calibration.T_base_aux, joint_offsets=offsets), solve  # type: ignore[arg-type]


def refine_jointly(
    robot: Robot,
    model: KeypointModel,
    data: KeypointArrays,
    calibration: RobotCalibration,
    on_iteration: Callable[[int, float], None] | None = None,
) -> tuple[RobotCalibration, Solve]:
    """Step 3: p_aux and dq together from `calibration` (steps 1 and 2), every keypoint weighted 1."""
    res = reprojection_residuals(robot, data, calibration.T_base_aux[:3, :3])
    x0 = np.r_[calibration.T_base_aux[:3, 3], np.asarray(calibration.joint_offsets, np.float64)]
    unknowns = P_AUX_UNKNOWNS + dq_unknowns(robot)
    solve = _solve_step(3, robot, model, data, lambda x: res(x[:3], x[3:]), x0, unknowns, on_iteration)
    T = make_T(calibration.T_base_aux[:3, :3], solve.x[:3])
    offsets = tuple(float(v) for v in solve.x[3:])
    return RobotCalibration(T_base_aux=T, joint_offsets=offsets), solve  # type: ignore[arg-type]


def robot_silhouette(
    robot: Robot,
    calibration: RobotCalibration,
    q: np.ndarray,
    K: np.ndarray,
    T_aux_cam: np.ndarray,
    shape: tuple[int, int],
) -> np.ndarray:
    """(H, W) bool: where the robot's link meshes, posed at q + dq under `calibration`, project in a camera; drawn
    over a capture it shows at a glance whether the calibration puts the model on the arm."""
    T_cam_base = invert(np.asarray(T_aux_cam, np.float64)) @ invert(calibration.T_base_aux)
    T_base_links = robot.link_poses(np.asarray(q, np.float64), np.asarray(calibration.joint_offsets, np.float64))
    return robot.silhouette(T_base_links, K, T_cam_base, shape)


def reprojection_errors(
    robot: Robot, data: KeypointArrays, calibration: RobotCalibration
) -> tuple[np.ndarray, np.ndarray]:
    """((N, 2) model pixels, (N,) distance to the clicked pixels [px]) under a calibration."""
    if not len(data.q):
        return np.zeros((0, 2)), np.zeros(0)
    uv = project_keypoints_np(robot, data, calibration)
    return uv, np.linalg.norm(uv - data.uv, axis=1)


def standard_errors_text(solve: Solve) -> str:
    """A solve's standard errors in the units an engineer checks: millimetres for p_aux, degrees for dq."""
    if solve.observability is None or solve.standard_errors is None:
        return "standard errors: none (as many equations as unknowns)"
    parts = [
        f"{name} {se * 1e3:.2f} mm" if name.startswith("p_aux") else f"{name} {np.rad2deg(se):.3f} deg"
        for name, se in zip(solve.observability.unknowns, solve.standard_errors, strict=True)
    ]
    return "standard errors: " + ", ".join(parts)


SUSPECT_SIGMAS = 3.0
"""A keypoint whose residual exceeds this many times the residuals' RMS is flagged as a likely mis-click."""


def worst_keypoints(
    keypoints: Sequence[Keypoint], errors_px: np.ndarray, n: int = 8
) -> list[tuple[Keypoint, float, bool]]:
    """The `n` keypoints with the largest residuals, largest first: (keypoint, residual [px], suspect)."""
    limit = SUSPECT_SIGMAS * rms(np.asarray(errors_px))
    order = np.argsort(-np.asarray(errors_px))[:n]
    return [(keypoints[i], float(errors_px[i]), bool(errors_px[i] > limit)) for i in order]


def rms(errors_px: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(errors_px)))) if len(errors_px) else float("nan")


def robot_calibration_to_dict(calibration: RobotCalibration) -> dict:
    """The robot calibration file's content (what `load_robot_calibration` reads)."""
    return to_dict(calibration)
