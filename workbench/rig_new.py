"""`workbench rig new`: a starting rig file for a new site, from its machine description, so that `workbench run --rig`
works on the first day and calibration refines the file rather than an engineer writing it from the format's doc.

Whatever is not given is a placeholder a site plausibly has: a grate the machine reaches, the aux frame at its top
centre, two cameras above it looking down. Every entry is written with a comment saying what it is and what sets it
for real (a survey, `calibrate icp`, `calibrate keypoints`, `grizzly build`). The workspace is left out, so that each
run derives it from the file as it then stands (an edited grate, calibrated cameras); its values as derived now are
written beside it, commented out, for the engineer to check or pin.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from pipeline.config import ConfigError, from_dict, load_machine, read_mapping, to_dict
from pipeline.frames import check_transform
from pipeline.geometry import intrinsics_from_fov, invert, look_at, make_T, project, transform_points
from pipeline.rig import CameraSpec, GrateSpec, Rig, check_rig, grate_roi, rig_workspace, sampled_tips_base
from pipeline.robot import Robot, Role
from workbench.files import write_bytes_atomic
from workbench.ros.topics import zed_topics

log = logging.getLogger("workbench")

GRATE_REACH_FRACTION = 0.6  # a default grate's centre is this fraction of the machine's reach from the swing axis
DEFAULT_WIDTH_PX, DEFAULT_HEIGHT_PX = 960, 600  # the paper's ZED X at SVGA
DEFAULT_HFOV_DEG = 92.0  # rectified
CAMERAS_ABOVE_GRATE_M = 2.5  # default cameras: above the grate's top by this much, clear of the raised arm ...
CAMERAS_BESIDE_GRATE_M = 1.0  # ... and this far to either side of its centre, across the base's x
COMMENT_COLUMN = 44  # where the rig file's comments start
NOTE_WIDTH = 118  # the rig file's notes (comment lines of their own) wrap at this width
MODEL_NAME = "grizzly_model.npz"  # the grate model, beside the rig file


@dataclass(frozen=True)
class GrateOptions:
    """The new site's grate as surveyed; what is not given makes a grate the machine reaches."""

    size_m: float = 1.5
    """Side of the square grate [m]."""
    bar_width_m: float = 0.03
    """Width of a bar [m]."""
    bar_height_m: float = 0.08
    """Height of a bar [m]."""
    opening_m: float = 0.12
    """Clear opening between two bars [m]."""
    distance_m: float | None = None
    """Horizontal distance from the swing axis to the grate's centre, along base x [m]; default: 0.6 of the reach."""
    height_m: float = 0.4
    """Height of the grate's top above the floor [m]."""


@dataclass(frozen=True, eq=False)
class CameraPlacement:
    """One camera of a --cameras file: its image, its intrinsics (K, or a horizontal field of view for square pixels
    and a centred principal point) and its pose in the base frame (an eye and the point it looks at, image up towards
    the base's z; or T_base_cam)."""

    name: str
    """The camera's name."""
    width_px: int
    """Image width [px]."""
    height_px: int
    """Image height [px]."""
    K: np.ndarray | None = None
    """(3, 3) rectified pinhole intrinsics."""
    hfov_deg: float | None = None
    """Horizontal field of view of the rectified image [deg], in place of K."""
    eye_base: tuple[float, float, float] | None = None
    """The camera's optical centre in the base frame [m]."""
    target_base: tuple[float, float, float] | None = None
    """The point it looks at in the base frame [m]."""
    T_base_cam: np.ndarray | None = None
    """(4, 4) the camera's optical frame in the base frame, in place of eye_base and target_base."""
    stereo_baseline_m: float = 0.12
    """Stereo baseline [m]."""

    def intrinsics(self, where: str) -> np.ndarray:
        """K as given, or from the field of view; ConfigError unless exactly one of them is given."""
        if (self.K is None) == (self.hfov_deg is None):
            raise ConfigError(f"{where}: give K or hfov_deg (one of them)")
        if self.K is not None:
            return np.asarray(self.K, np.float64)
        if not 0 < self.hfov_deg < 180:  # type: ignore[operator]
            raise ConfigError(f"{where}.hfov_deg: expected between 0 and 180, got {self.hfov_deg}")
        return intrinsics_from_fov(self.width_px, self.height_px, math.radians(self.hfov_deg))  # type: ignore[arg-type]

    def pose_base(self, where: str) -> np.ndarray:
        """T_base_cam as given, or looking from eye_base at target_base; ConfigError unless exactly one is given."""
        looks = (self.eye_base, self.target_base)
        if self.T_base_cam is not None:
            if any(v is not None for v in looks):
                raise ConfigError(f"{where}: give T_base_cam or eye_base and target_base, not both")
            try:
                check_transform(where, "T_base_cam", self.T_base_cam)
            except ValueError as e:
                raise ConfigError(str(e)) from None
            return np.asarray(self.T_base_cam, np.float64)
        if any(v is None for v in looks):
            raise ConfigError(f"{where}: give eye_base and target_base (or T_base_cam)")
        eye, target = np.asarray(self.eye_base, np.float64), np.asarray(self.target_base, np.float64)
        if np.linalg.norm(target - eye) < 1e-6:
            raise ConfigError(f"{where}: eye_base and target_base are the same point")
        try:
            return look_at(eye, target)
        except ValueError:
            raise ConfigError(f"{where}: looks straight up or down; give T_base_cam instead") from None


def load_camera_placements(path: Path) -> tuple[CameraPlacement, ...]:
    """The cameras of a --cameras file: a YAML or TOML mapping whose `cameras` list holds `CameraPlacement` entries;
    ConfigError naming the file and the entry that cannot be used."""
    data = read_mapping(path)
    try:
        if set(data) != {"cameras"} or not isinstance(data["cameras"], list) or not data["cameras"]:
            raise ConfigError(f"expected one entry, cameras: a list of cameras; got {', '.join(data) or 'none'}")
        return tuple(from_dict(CameraPlacement, c, f"cameras[{i}]") for i, c in enumerate(data["cameras"]))
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def default_camera_placements(grate_centre_top_base: np.ndarray) -> tuple[CameraPlacement, ...]:
    """Two cameras above the grate, `left` on the base's +y side (the paper's order, seen from the machine towards the
    grate) and `right` on its -y side, each looking at the grate's centre."""
    target = tuple(float(v) for v in grate_centre_top_base)
    placements = []
    for name, side in (("left", 1.0), ("right", -1.0)):
        eye = grate_centre_top_base + np.array([0.0, side * CAMERAS_BESIDE_GRATE_M, CAMERAS_ABOVE_GRATE_M])
        placements.append(
            CameraPlacement(
                name,
                DEFAULT_WIDTH_PX,
                DEFAULT_HEIGHT_PX,
                hfov_deg=DEFAULT_HFOV_DEG,
                eye_base=tuple(float(v) for v in eye),  # type: ignore[arg-type]
                target_base=target,  # type: ignore[arg-type]
            )
        )
    return tuple(placements)


def load_robot(machine: Path) -> Robot:
    """The machine's robot; ConfigError naming the file where the description or its URDF cannot be used."""
    description = load_machine(machine)
    try:
        return Robot.from_machine(description)
    except (OSError, ValueError, KeyError) as e:
        raise ConfigError(f"{machine}: cannot build the machine from {description.urdf}: {e}") from None


def swing_axis_and_reach(robot: Robot) -> tuple[np.ndarray, float]:
    """(T_base_swing, its z the swing axis; the farthest the chisel gets from that axis horizontally [m], over the
    sampled joint ranges)."""
    home = np.zeros(len(robot.joint_names))
    T_base_swing = robot.joint_frame(Role.SWING, home, home)
    tips_swing = transform_points(invert(T_base_swing), sampled_tips_base(robot, home))
    return T_base_swing, float(np.max(np.hypot(tips_swing[:, 0], tips_swing[:, 1])))


def camera_spec(placement: CameraPlacement, grate: GrateSpec, T_base_aux: np.ndarray, where: str) -> CameraSpec:
    """The rig's camera for a placement: its pose in the aux frame, its ROI the grate's image, its topics the ZED ROS 2
    wrapper's; ConfigError naming `where` when it cannot be one, a warning when it sees only part of the grate."""
    T_base_cam = placement.pose_base(where)
    camera = CameraSpec(
        placement.name,
        placement.width_px,
        placement.height_px,
        placement.intrinsics(where),
        invert(T_base_aux) @ T_base_cam,
        placement.stereo_baseline_m,
        topics=zed_topics(placement.name),
    )
    camera.check(where)
    T_cam_base = invert(T_base_cam)
    try:
        roi = grate_roi(grate, camera.K, T_cam_base, placement.width_px, placement.height_px)  # type: ignore[arg-type]
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    corners_uv, _ = project(camera.K, T_cam_base, grate.corners_base())  # type: ignore[arg-type]
    if not np.all((corners_uv >= 0) & (corners_uv <= [placement.width_px - 1, placement.height_px - 1])):
        log.warning("%s sees only part of the grate", where)
    return dataclasses.replace(camera, roi=roi)


def new_rig(robot: Robot, machine: Path, out: Path, grate: GrateOptions, cameras_file: Path | None) -> Rig:
    """The rig `workbench rig new` writes (the machine at the site's origin, the aux frame at the grate's top centre,
    the grate model beside `out`), its cameras `cameras_file`'s or the default ones. ConfigError where the grate lies
    beyond the machine's reach or a camera cannot be placed."""
    T_base_swing, reach = swing_axis_and_reach(robot)
    distance = grate.distance_m if grate.distance_m is not None else round(GRATE_REACH_FRACTION * reach, 2)
    # The machine stands at the site's origin, so the floor is the base's z = 0.
    centre_top_base = np.array([*(T_base_swing[:2, 3] + [distance, 0.0]), grate.height_m])
    T_base_grizzly = make_T(np.eye(3), centre_top_base)
    model = out.parent.resolve() / MODEL_NAME
    spec = GrateSpec(T_base_grizzly, grate.size_m, grate.bar_width_m, grate.bar_height_m, grate.opening_m, model)
    spec.check("grate")
    corners_swing = transform_points(invert(T_base_swing), spec.corners_base())
    farthest = float(np.max(np.hypot(corners_swing[:, 0], corners_swing[:, 1])))
    if farthest > reach:
        raise ConfigError(
            f"grate: its far corners lie {farthest:.2f} m from the swing axis, beyond the machine's reach of "
            f"{reach:.2f} m; give a smaller --grate.distance-m or --grate.size-m"
        )
    T_base_aux = T_base_grizzly  # by inspection, as the simulated sites set theirs
    placements = load_camera_placements(cameras_file) if cameras_file else default_camera_placements(centre_top_base)
    cameras = []
    for i, placement in enumerate(placements):
        try:
            cameras.append(camera_spec(placement, spec, T_base_aux, f"cameras[{i}] ({placement.name})"))
        except ConfigError as e:
            raise ConfigError(f"{cameras_file}: {e}" if cameras_file else str(e)) from None
    rig = Rig(out.stem, machine.resolve(), T_base_aux, spec, tuple(cameras))
    check_rig(rig)
    return rig


def _flow(value: object) -> str:
    """Plain data as one line of YAML flow style."""
    return yaml.safe_dump(value, default_flow_style=True, sort_keys=False, width=math.inf).removesuffix("...\n").strip()


class _Text:
    """A YAML file's lines, each entry's comment in one column."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def note(self, text: str) -> None:
        """A comment of its own, wrapped."""
        self.lines += [f"# {line}" for line in textwrap.wrap(text, NOTE_WIDTH - 2)]

    def entry(self, indent: str, key: str, value: object, comment: str = "", commented: bool = False) -> None:
        """`key: value  # comment`, a matrix as one flow row a line and a mapping as one entry a line below the key;
        `commented`: all of it as a comment."""
        value = to_dict(value)
        mark = "# " if commented else ""
        below = isinstance(value, dict) or (isinstance(value, list) and bool(value) and isinstance(value[0], list))
        line = f"{mark}{indent}{key}:" + ("" if below or value is None else f" {_flow(value)}")
        self.lines.append(f"{line:<{COMMENT_COLUMN - 2}}  # {comment}" if comment else line)
        nested = indent.replace("-", " ")
        if isinstance(value, dict):
            self.lines += [f"{mark}{nested}  {k}: {_flow(v)}" for k, v in value.items()]
        elif below:
            self.lines += [f"{mark}{nested}- {_flow(row)}" for row in value]  # type: ignore[union-attr]

    def __str__(self) -> str:
        return "\n".join(self.lines) + "\n"


def rig_text(rig: Rig, robot: Robot, out: Path, cameras_file: Path | None) -> str:
    """The rig file's text: every entry with a comment saying what it is and what sets it, the calibration file to
    come and the derived workspace commented out."""
    T_base_swing, reach = swing_axis_and_reach(robot)
    grate = rig.grate
    distance = float(np.hypot(*(grate.T_base_grizzly[:2, 3] - T_base_swing[:2, 3])))
    height = float((rig.T_world_base @ grate.T_base_grizzly)[2, 3])
    t = _Text()
    t.note(
        f"The rig of site {rig.name!r}, written by `workbench rig new` (the format: pipeline/rig.py's module doc). "
        "Survey the site into it (the grate, the cameras' poses): the calibration commands start from them."
    )
    t.entry("", "name", rig.name, "the site's name, shown in logs and summaries")
    # Relative where the site's files share a folder tree with the rig (they move together), else absolute.
    folder = out.parent.resolve()
    shared = os.path.commonpath([folder, Path(rig.machine).resolve()]) != folder.anchor
    machine = os.path.relpath(rig.machine, folder) if shared else str(Path(rig.machine).resolve())
    t.entry(
        "",
        "machine",
        machine,
        "the machine description (URDF, cylinder pins, joint roles); a relative path is from this file's folder",
    )
    t.entry("", "T_world_base", rig.T_world_base, "the machine's base in the site's frame (floor z = 0): at the origin")
    t.entry(
        "",
        "T_base_aux",
        rig.T_base_aux,
        "the aux frame, at the grate's top centre: set by inspection; `calibrate keypoints` refines it",
    )
    t.entry(
        "",
        "calibration",
        "robot.yaml",
        "the robot calibration (aux position, joint offsets) `calibrate keypoints --out` writes; uncomment it then",
        commented=True,
    )
    t.entry("", "joint_states_topic", rig.joint_states_topic, "the machine's JointState topic (bags and live ROS 2)")
    t.entry("", "tf_static_topic", rig.tf_static_topic, "the static transforms' topic: the cameras' poses in a bag")
    t.entry("", "grate", None, 'the grate ("grizzly") the hammer works over')
    t.entry(
        "  ",
        "T_base_grizzly",
        grate.T_base_grizzly,
        f"its top centre in the base frame, z up: {distance:.2f} m from the swing axis (the machine reaches "
        f"{reach:.2f} m), {height:.2f} m above the floor",
    )
    t.entry("  ", "size_m", grate.size_m, "side of the square grate [m]")
    t.entry("  ", "bar_width_m", grate.bar_width_m, "width of a bar [m]")
    t.entry("  ", "bar_height_m", grate.bar_height_m, "height of a bar [m]")
    t.entry("  ", "opening_m", grate.opening_m, "clear opening between bars [m]: what does not pass it stays on top")
    t.entry("  ", "model", grate.model.name, "`workbench grizzly build --rig` writes it from empty-grate frames")
    t.entry("  ", "box_below_top_m", grate.box_below_top_m, "the rocks' box: from this far below the grate's top [m]")
    t.entry("  ", "box_above_top_m", grate.box_above_top_m, "... to this far above it (the tallest pile) [m]")
    if cameras_file is None:
        t.note(
            f"Placeholders until `calibrate icp` (or a bag's /tf_static and CameraInfo) gives the real ones: "
            f"{CAMERAS_ABOVE_GRATE_M} m above the grate's top, {CAMERAS_BESIDE_GRATE_M} m to either side, looking at "
            "its centre."
        )
    else:
        t.note(f"From {cameras_file}; `calibrate icp` (or a bag's /tf_static) refines the poses.")
    t.entry("", "cameras", None, "in the paper's left/right order")
    for camera in rig.cameras:
        t.entry("- ", "name", camera.name, "the camera's name (frames, topics, calibration files, logs)")
        t.entry("  ", "width_px", camera.width_px, "image width [px]")
        t.entry("  ", "height_px", camera.height_px, "image height [px]")
        t.entry("  ", "K", camera.K, "rectified pinhole intrinsics")
        t.entry("  ", "T_aux_cam", camera.T_aux_cam, "its optical frame (x right, y down, z forward) in the aux frame")
        t.entry("  ", "stereo_baseline_m", camera.stereo_baseline_m, "stereo baseline [m]")
        t.entry("  ", "roi", camera.roi, "the image branch's region: the grate and what is piled on it [px]")
        t.entry("  ", "topics", camera.topics, "its ROS topics (the ZED ROS 2 wrapper's for its name)")
    workspace = rig_workspace(rig, robot)
    t.note(
        "workspace: left out, each run derives it from this file as it then stands (`derived_workspace` in "
        "pipeline/rig.py), so it follows a surveyed grate and calibrated cameras. As derived now (the fields: "
        "WorkspaceParams in pipeline/config.py; uncomment to pin it):"
    )
    t.entry("", "workspace", {k: np.round(v, 4).tolist() for k, v in to_dict(workspace).items()}, commented=True)
    return str(t)


def rig_new(
    machine: Path,
    out: Path,
    cameras: Path | None = None,
    grate: GrateOptions = GrateOptions(),
    force: bool = False,
) -> int:
    """Write a starting rig file for a new site, which `workbench run --rig` takes at once: every entry filled and
    commented, the poses placeholders for the calibration commands to refine.

    Args:
        machine: the machine description (machine.yaml); the rig names it relative to its own folder.
        out: rig file to write (.yaml).
        cameras: a YAML or TOML file whose `cameras` list gives each camera's name, width_px, height_px, K or
            hfov_deg, and eye_base and target_base or T_base_cam (base frame); default: two placeholder cameras,
            left and right, above the grate.
        grate: the grate as surveyed; default: one the machine reaches.
        force: overwrite --out if it exists.
    """
    if out.suffix not in (".yaml", ".yml"):
        raise ConfigError(f"{out}: the rig is written as YAML; name it .yaml")
    if out.exists() and not force:
        raise ConfigError(f"{out} exists; give --force to overwrite it")
    robot = load_robot(machine)
    rig = new_rig(robot, machine, out, grate, cameras)
    write_bytes_atomic(out, rig_text(rig, robot, out, cameras).encode())
    print(f"wrote {out}: machine {machine}, cameras {', '.join(rig.camera_names)}")
    folder = out.parent
    print("next (survey the grate and the cameras into it first):")
    print(f"  ./wb calibrate icp --rig {out} --source bag:STATIC.mcap --out {folder / 'cameras.yaml'}")
    print(
        f"  ./wb calibrate keypoints KEYPOINTS.csv --rig {out} --cameras {folder / 'cameras.yaml'} "
        f"--out {folder / 'robot.yaml'}   (keypoints clicked in `./wb gui`; then uncomment `calibration:`)"
    )
    print(f"  ./wb grizzly build --rig {out} --source bag:EMPTY_GRATE.mcap")
    print(f"  ./wb run --rig {out} --cameras {folder / 'cameras.yaml'} --source bag:RUN.mcap")
    return 0
