"""The site as an input: one rig file names the machine, where it stands, the grate, the aux frame, the cameras, the
calibration, the image ROIs and the workspace. The simulated lab is one rig among others
(workbench/sim/assets/rigs/); the pipeline and the simulator are built from whichever rig is given. `workbench rig new`
writes a starting one for a new site.

The file is YAML or TOML; relative paths in it are relative to its folder; a missing, unknown or malformed entry is a
`ConfigError` naming its dotted path. Frames (DESIGN.md section 3): the site's `world` frame has the floor at z = 0,
z up; the machine's `base`; the grate's `grizzly` frame at its top's centre; the cameras' `aux` frame.

    name: lab                              # shown in logs and summaries
    machine: ../excavator/machine.yaml     # the machine description (URDF, cylinder pins, joint roles, chisel)
    T_world_base: 4x4                      # where the machine stands on the floor (default: identity)
    T_base_aux: 4x4                        # the aux frame, set by inspection (calibrated by `calibrate keypoints`)
    calibration: robot.yaml                # optional robot calibration file (default: T_base_aux, no joint offsets)
    grate:
      T_base_grizzly: 4x4                  # the grate's top centre, z up
      size_m: 1.5                          # side of the square grate
      bar_width_m: 0.03                    # bar width and height, and the clear opening between bars
      bar_height_m: 0.08
      opening_m: 0.12
      model: grizzly_model.npz             # optional, from `workbench grizzly build`
    cameras:                               # in the paper's left/right order
      - name: left
        width_px: 960
        height_px: 600
        K: 3x3                             # rectified intrinsics
        T_aux_cam: 4x4                     # initial extrinsics (calibrated by `calibrate icp`)
        roi: [250, 96, 680, 520]           # optional image ROI of the grate for the image branch (`grate_roi`)
        topics: {colour: ..., depth: ..., camera_info: ...}   # optional; default: the ZED ROS 2 wrapper's
    workspace: {...}                       # optional WorkspaceParams; default: derived (`derived_workspace`)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.config import (
    ConfigError,
    MachineDescription,
    RobotCalibration,
    WorkspaceParams,
    from_dict,
    load_machine,
    load_robot_calibration,
    read_mapping,
)
from pipeline.frames import check_transform
from pipeline.geometry import invert, make_T, project, transform_points
from pipeline.grizzly_model import GrizzlyDescription
from pipeline.robot import Robot, Role

WORKSPACE_MARGIN_M = 0.3  # derived workspace: what lies beyond the reach and beside the grate by this much stays
ROOF_BELOW_CAMERAS_M = 0.15  # derived roof: this far below the lowest camera (the cameras' own mounts are above)
ROI_ABOVE_GRATE_M = 0.5  # a derived ROI holds the grate and what is piled on it up to this height ...
ROI_MARGIN_PX = 24  # ... plus this margin


def _rigid(path: str, T: np.ndarray) -> np.ndarray:
    try:
        check_transform("rig", path, np.asarray(T, np.float64))
    except ValueError as e:
        raise ConfigError(str(e).replace("rig.", "", 1)) from None
    return np.asarray(T, np.float64)


@dataclass(frozen=True)
class CameraTopics:
    """A camera's ROS topics (bags and live ROS 2): its colour image, registered depth and CameraInfo."""

    colour: str
    depth: str
    camera_info: str


@dataclass(frozen=True, eq=False)
class CameraSpec:
    """One camera of the rig: its image, intrinsics and initial pose in the aux frame. A rig for a bag may leave the
    image size, K and the pose out: the bag's CameraInfo and /tf_static give them (and where both give them, a
    disagreement is reported)."""

    name: str
    """The camera's name (in frames, topics, calibration files and logs)."""
    width_px: int | None = None
    """Image width [px]."""
    height_px: int | None = None
    """Image height [px]."""
    K: np.ndarray | None = None
    """(3, 3) rectified pinhole intrinsics."""
    T_aux_cam: np.ndarray | None = None
    """(4, 4) the camera's optical frame in the aux frame (initial; `calibrate icp` refines it)."""
    stereo_baseline_m: float = 0.12
    """Stereo baseline [m] (the simulator's depth noise grows with z^2 / baseline)."""
    roi: tuple[int, int, int, int] | None = None
    """(x0, y0, x1, y1) [px, end exclusive] of the grate in the image, for the image branch; None: the whole image."""
    topics: CameraTopics | None = None
    """The camera's ROS topics; None: the ZED ROS 2 wrapper's for a camera of this name."""

    @property
    def complete(self) -> bool:
        """Whether the rig gives all of the camera: size, intrinsics and pose (what the simulator needs)."""
        return all(v is not None for v in (self.width_px, self.height_px, self.K, self.T_aux_cam))

    def check(self, where: str) -> None:
        if (self.width_px is None) != (self.height_px is None):
            raise ConfigError(f"{where}: give both width_px and height_px, or neither")
        if self.width_px is not None and (self.width_px < 1 or self.height_px < 1):
            raise ConfigError(f"{where}: width_px and height_px must be positive, got {self.width_px}x{self.height_px}")
        if self.K is not None:
            K = np.asarray(self.K, np.float64)
            if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
                raise ConfigError(f"{where}.K: expected a 3x3 matrix with positive focal lengths, got {self.K!r}")
            if self.width_px is not None and not (0 <= K[0, 2] < self.width_px and 0 <= K[1, 2] < self.height_px):
                raise ConfigError(f"{where}.K: the principal point ({K[0, 2]}, {K[1, 2]}) lies outside the image")
        if self.T_aux_cam is not None:
            _rigid(f"{where}.T_aux_cam", self.T_aux_cam)
        if self.roi is not None:
            x0, y0, x1, y1 = self.roi
            width, height = self.width_px or 2**31, self.height_px or 2**31
            if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
                raise ConfigError(f"{where}.roi: expected 0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height")


@dataclass(frozen=True, eq=False)
class GrateSpec:
    """The grate ("grizzly"): a square of steel bars (both ways) in a perimeter frame, its top face's centre at
    `T_base_grizzly`, z up."""

    T_base_grizzly: np.ndarray
    """(4, 4) the grate's top centre in the base frame, z up."""
    size_m: float
    """Side of the square grate [m]."""
    bar_width_m: float
    """Width of a bar [m]."""
    bar_height_m: float
    """Height of a bar [m]."""
    opening_m: float
    """Clear opening between two bars [m]: rocks that do not pass it stay on the grate."""
    model: Path | None = None
    """The grizzly model (`workbench grizzly build` writes it here, .npz); None, or a file not built yet: the rocks
    cloud keeps the grate's points."""
    box_below_top_m: float = 0.03
    """The box filter keeps the grate's footprint from this far below its top (the bar tops stay in, for the grizzly
    filter to remove) ..."""
    box_above_top_m: float = 1.0
    """... up to this far above it (the tallest rock pile expected)."""

    def check(self, where: str) -> None:
        _rigid(f"{where}.T_base_grizzly", self.T_base_grizzly)
        for name in ("size_m", "bar_width_m", "bar_height_m", "opening_m", "box_above_top_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{where}.{name}: expected > 0, got {getattr(self, name)}")
        if self.opening_m + 2 * self.bar_width_m > self.size_m:
            fit = self.opening_m + 2 * self.bar_width_m
            raise ConfigError(f"{where}: an opening and two bars ({fit} m) do not fit in the grate's {self.size_m} m")

    def description(self) -> GrizzlyDescription:
        """The grate as the pipeline knows it: its pose, the box filter's box, its size and opening."""
        z_lo, z_hi = -self.box_below_top_m, self.box_above_top_m
        T_base_box = self.T_base_grizzly @ make_T(np.eye(3), np.array([0.0, 0.0, (z_lo + z_hi) / 2]))
        half_extents = np.array([self.size_m / 2, self.size_m / 2, (z_hi - z_lo) / 2])
        return GrizzlyDescription(
            np.asarray(self.T_base_grizzly, np.float64), T_base_box, half_extents, self.size_m, self.opening_m
        )

    def corners_base(self) -> np.ndarray:
        """(4, 3) the corners of the grate's top face in the base frame."""
        h = self.size_m / 2
        local = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
        return transform_points(np.asarray(self.T_base_grizzly, np.float64), local)


@dataclass(frozen=True, eq=False)
class Rig:
    """A site: the machine and where it stands, the grate, the aux frame and the cameras (see the module doc)."""

    name: str
    """The rig's name."""
    machine: Path
    """The machine description (machine.yaml)."""
    T_base_aux: np.ndarray
    """(4, 4) the aux frame in the base frame, as set by inspection."""
    grate: GrateSpec
    """The grate."""
    cameras: tuple[CameraSpec, ...]
    """The cameras, in the paper's left/right order."""
    T_world_base: np.ndarray = field(default_factory=lambda: np.eye(4))
    """(4, 4) the machine's base in the site's frame (floor at z = 0)."""
    calibration: Path | None = None
    """A robot calibration file (T_base_aux, joint offsets); None: `T_base_aux` and no joint offsets."""
    workspace: WorkspaceParams | None = None
    """The workspace filter's sector; None: derived from the machine's reach, the grate and the cameras."""
    joint_states_topic: str = "/joint_states"
    """The machine's JointState topic (bags and live ROS 2)."""
    tf_static_topic: str = "/tf_static"
    """The static transforms' topic (the cameras' extrinsics in a bag)."""
    path: Path | None = None
    """The file the rig was read from (None for one built in code)."""

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def camera(self, name: str) -> CameraSpec:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"rig {self.name!r} has no camera {name!r}; cameras: {', '.join(self.camera_names)}")

    def machine_description(self) -> MachineDescription:
        return load_machine(self.machine)

    def robot_calibration(self) -> RobotCalibration:
        """The rig's calibration file's, else the inspected aux frame with no joint offsets."""
        if self.calibration is not None:
            return load_robot_calibration(self.calibration)
        return RobotCalibration(T_base_aux=np.array(self.T_base_aux, np.float64))

    @property
    def T_base_world(self) -> np.ndarray:
        return invert(np.asarray(self.T_world_base, np.float64))

    def rois(self) -> tuple[tuple[str, int, int, int, int], ...]:
        """The cameras' ROIs as `ImageSegmentationParams.rois` holds them."""
        return tuple((c.name, *c.roi) for c in self.cameras if c.roi is not None)  # type: ignore[misc]


def _resolve(path: Path | None, folder: Path, where: str, must_exist: bool = True) -> Path | None:
    if path is None:
        return None
    resolved = path if path.is_absolute() else (folder / path).resolve()
    if must_exist and not resolved.exists():
        raise ConfigError(f"{where} points to {resolved}, which does not exist")
    return resolved


def load_rig(path: Path) -> Rig:
    """Read a rig file (see the module doc), its paths resolved against its folder; ConfigError naming the file and
    the field when it cannot be used."""
    path = Path(path)
    data = read_mapping(path)
    data.setdefault("name", path.stem)
    try:
        if "path" in data:
            raise ConfigError("rig.path: not an entry of the file (it is where the file was read from)")
        rig = from_dict(Rig, data, "rig")
        folder = path.parent
        rig = dataclasses.replace(
            rig,
            path=path.resolve(),
            machine=_resolve(rig.machine, folder, "rig.machine"),
            calibration=_resolve(rig.calibration, folder, "rig.calibration"),
            grate=dataclasses.replace(rig.grate, model=_resolve(rig.grate.model, folder, "rig.grate.model", False)),
        )
        check_rig(rig)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    return rig


def check_rig(rig: Rig) -> None:
    """ConfigError naming the field where the rig's entries cannot describe a site."""
    _rigid("rig.T_world_base", rig.T_world_base)
    _rigid("rig.T_base_aux", rig.T_base_aux)
    rig.grate.check("rig.grate")
    if not rig.cameras:
        raise ConfigError("rig.cameras: at least one camera is required")
    names = rig.camera_names
    if len(set(names)) != len(names):
        raise ConfigError(f"rig.cameras: camera names must be unique, got {list(names)}")
    for i, camera in enumerate(rig.cameras):
        camera.check(f"rig.cameras[{i}] ({camera.name})")


def rig_workspace(rig: Rig, robot: Robot, dq: np.ndarray | None = None, samples_per_joint: int = 9) -> WorkspaceParams:
    """The rig's workspace: the one it gives, else one derived from it (`derived_workspace`) with the machine's reach
    sampled over its boom, arm and hammer ranges and its body (the links the swing joint carries but the boom does
    not move, and those below the swing) measured from its meshes."""
    if rig.workspace is not None:
        return rig.workspace
    dq = np.zeros(len(robot.joint_names)) if dq is None else np.asarray(dq, np.float64)
    tips = sampled_tips_base(robot, dq, samples_per_joint)
    home = np.zeros(len(robot.joint_names))
    T_base_links = robot.link_poses(home, dq)
    boom_link = int(np.flatnonzero(robot.q_index == Role.BOOM)[0])
    moved_by_boom = {boom_link}
    for i in range(len(robot.link_names)):
        if robot.parent[i] in moved_by_boom:
            moved_by_boom.add(i)
    T_swing_base = invert(robot.joint_frame(Role.SWING, home, dq))
    body = [
        transform_points(T_swing_base @ T_base_links[name], vertices)
        for name, (vertices, _) in robot.link_meshes().items()
        if robot.link_names.index(name) not in moved_by_boom
    ]
    body_radius = max((float(np.hypot(v[:, 0], v[:, 1]).max()) for v in body if len(v)), default=0.0)
    return derived_workspace(rig, tips, invert(T_swing_base), body_radius)


def sampled_tips_base(robot: Robot, dq: np.ndarray, samples_per_joint: int = 9) -> np.ndarray:
    """(N, 3) the chisel tip in the base frame over a grid of the boom, arm and hammer ranges, the swing at zero: the
    machine's reach, sampled (an unbounded joint over one turn)."""
    limits = np.where(np.isfinite(robot.joint_limits), robot.joint_limits, [[-np.pi, np.pi]])
    grids = [np.linspace(lo, hi, samples_per_joint) for lo, hi in limits[1:]]
    q = np.stack(np.meshgrid(*grids, indexing="ij"), axis=-1).reshape(-1, len(grids))
    q = np.column_stack([np.zeros(len(q)), q])
    return robot.fk(q, dq)[:, robot.tip_index, :3, 3]


def derived_workspace(
    rig: Rig, tip_positions_base: np.ndarray, T_base_swing: np.ndarray, body_radius_m: float
) -> WorkspaceParams:
    """The workspace filter's sector for a rig that gives none: about the swing axis (`T_base_swing`, its z the
    axis), from the machine's body (`body_radius_m` from the axis, though never past the grate) to the chisel's reach
    (the farthest of `tip_positions_base`, (N, 3) tips over the joints' range, from the axis) plus a margin, over the
    azimuths of the grate and a margin, between the floor (z = 0 of the site) and a roof below the lowest camera."""
    T_swing_base = invert(T_base_swing)
    tips = transform_points(T_swing_base, tip_positions_base)
    corners = transform_points(T_swing_base, rig.grate.corners_base())
    reach = float(np.max(np.hypot(tips[:, 0], tips[:, 1])))
    nearest_grate = float(np.min(np.abs(corners[:, 0])))  # the grate's near edge, for a grate in front of the axis
    azimuths = np.arctan2(corners[:, 1], corners[:, 0])
    T_swing_world = T_swing_base @ rig.T_base_world
    up_swing = T_swing_world[:3, 2]
    floor_point_swing = T_swing_world[:3, 3]
    cameras_swing = np.array(
        [
            transform_points(T_swing_base @ rig.T_base_aux @ c.T_aux_cam, np.zeros((1, 3)))[0]
            for c in rig.cameras
            if c.T_aux_cam is not None
        ]
    ).reshape(-1, 3)
    floor_offset = float(up_swing @ floor_point_swing)
    # Without a camera pose (a rig left to a bag's /tf_static) there is no roof to derive: one far above.
    roof_offset = (
        float(np.min(cameras_swing @ up_swing)) - ROOF_BELOW_CAMERAS_M if len(cameras_swing) else floor_offset + 100.0
    )
    normal = tuple(float(v) for v in up_swing)
    return WorkspaceParams(
        r_min_m=max(0.0, min(body_radius_m, nearest_grate - WORKSPACE_MARGIN_M)),
        r_max_m=reach + WORKSPACE_MARGIN_M,
        theta_min_rad=max(-math.pi, float(azimuths.min()) - WORKSPACE_MARGIN_M),
        theta_max_rad=min(math.pi, float(azimuths.max()) + WORKSPACE_MARGIN_M),
        floor_offset_m=floor_offset,
        roof_offset_m=roof_offset,
        floor_normal=normal,  # type: ignore[arg-type]
        roof_normal=normal,  # type: ignore[arg-type]
    )


def grate_roi(
    grate: GrateSpec,
    K: np.ndarray,
    T_cam_base: np.ndarray,
    width_px: int,
    height_px: int,
    above_m: float = ROI_ABOVE_GRATE_M,
    margin_px: int = ROI_MARGIN_PX,
) -> tuple[int, int, int, int]:
    """A camera's ROI for the image branch, (x0, y0, x1, y1) [px, end exclusive]: the image box of the grate's top and
    of the same square `above_m` above it (the rocks piled on it), plus `margin_px`, clipped to the image. ConfigError
    where part of that is behind the camera or all of it outside the image."""
    h = grate.size_m / 2
    local = np.array([(sx * h, sy * h, dz) for sx in (-1, 1) for sy in (-1, 1) for dz in (0.0, above_m)])
    uv, z = project(K, T_cam_base, transform_points(np.asarray(grate.T_base_grizzly, np.float64), local))
    if not np.all(z > 0):
        raise ConfigError("the grate is not wholly in front of the camera")
    x0, y0 = np.floor(uv.min(axis=0)) - margin_px
    x1, y1 = np.ceil(uv.max(axis=0)) + margin_px + 1
    roi = int(max(0, x0)), int(max(0, y0)), int(min(width_px, x1)), int(min(height_px, y1))
    if roi[0] >= roi[2] or roi[1] >= roi[3]:
        raise ConfigError("the grate lies outside the camera's image")
    return roi
