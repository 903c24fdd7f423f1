"""The machine's kinematic model: URDF -> batched JAX forward kinematics, link meshes and hydraulic cylinder pins.

The robot is built once from the URDF (`Robot.from_urdf`, `Robot.from_machine`); FK is a jitted JAX core behind numpy
wrappers. Poses are `T_base_link`: they map points in a link frame into the base frame. The configuration FK uses is
the corrected one, q + dq (paper, "Reprojection error"), where dq are the joint offsets.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum
from functools import cached_property
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import trimesh
import yourdfpy

from pipeline.config import ConfigError, MachineDescription, read_mapping
from pipeline.o3d import o3d
from pipeline.shapes import Bool, Float, Float64, checked

# The 1e-5 m agreement with the URDF and gradient-based calibration both need float64.
jax.config.update("jax_enable_x64", True)

FIXED, REVOLUTE, PRISMATIC = 0, 1, 2  # Robot.kind values
_SILHOUETTE_NEAR_M = 0.05  # triangles nearer the camera than this are left out of a silhouette (none are, in use)
_KINDS = {"fixed": FIXED, "revolute": REVOLUTE, "continuous": REVOLUTE, "prismatic": PRISMATIC}


@dataclass(frozen=True, eq=False)
class Cylinder:
    """A hydraulic cylinder between two links (URDF cannot express the closed chain it makes)."""

    name: str
    parent_link: str
    parent_point: np.ndarray  # (3,) barrel pin, parent_link frame
    child_link: str
    child_point: np.ndarray  # (3,) rod-end pin, child_link frame
    barrel_radius: float
    rod_radius: float


def load_cylinders(path: Path) -> tuple[Cylinder, ...]:
    """Read a cylinders YAML file (`cylinders: [{name, parent_link, parent_point, ...}, ...]`)."""
    data = read_mapping(Path(path))
    entries = data.get("cylinders")
    if not isinstance(entries, list):
        raise ConfigError(f"{path}: cylinders: expected a list of cylinder mappings")
    cylinders = []
    for i, entry in enumerate(entries):
        where = f"{path}: cylinders[{i}]"
        if not isinstance(entry, dict):
            raise ConfigError(f"{where}: expected a mapping")
        values = {}
        for name in ("name", "parent_link", "child_link"):
            if not isinstance(entry.get(name), str):
                raise ConfigError(f"{where}.{name}: expected a string, got {entry.get(name)!r}")
            values[name] = entry[name]
        for name in ("parent_point", "child_point"):
            point = entry.get(name)
            if not (isinstance(point, list) and len(point) == 3 and all(_is_number(v) for v in point)):
                raise ConfigError(f"{where}.{name}: expected 3 numbers, got {point!r}")
            values[name] = np.array(point, dtype=np.float64)
        for name in ("barrel_radius", "rod_radius"):
            if not (_is_number(entry.get(name)) and entry[name] > 0):
                raise ConfigError(f"{where}.{name}: expected a positive number, got {entry.get(name)!r}")
            values[name] = float(entry[name])
        unknown = sorted(set(entry) - set(values))
        if unknown:
            raise ConfigError(f"{where}: unknown field(s) {', '.join(unknown)}")
        cylinders.append(Cylinder(**values))
    return tuple(cylinders)


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v)


def _joint_motion(kind: jnp.ndarray, axis: jnp.ndarray, s: jnp.ndarray) -> jnp.ndarray:
    """(L,) kinds, (L, 3) unit axes, (..., L) joint values -> (..., L, 4, 4) T_origin_child of each joint's motion."""
    revolute = (kind == REVOLUTE).astype(s.dtype)
    prismatic = (kind == PRISMATIC).astype(s.dtype)
    theta = s * revolute
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    zero = jnp.zeros_like(x)
    K = jnp.stack([jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1), jnp.stack([-y, x, zero], -1)], -2)
    sin, cos = jnp.sin(theta)[..., None, None], jnp.cos(theta)[..., None, None]
    R = jnp.eye(3) + sin * K + (1.0 - cos) * (K @ K)  # Rodrigues
    t = (s * prismatic)[..., None] * axis
    top = jnp.concatenate([R, t[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0]), (*top.shape[:-2], 1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


class Role(IntEnum):
    """The actuated joints' roles, each one's index in q (the order `MachineDescription.joints` names them in)."""

    SWING = 0
    BOOM = 1
    ARM = 2
    HAMMER = 3


@dataclass(frozen=True, eq=False)
class Robot:
    """A tree of links driven by the actuated joints' values q; link 0 is the URDF root, parents precede children.

    FK is jitted per batch shape, so calling it with a new leading shape compiles once more.
    """

    urdf_path: Path
    link_names: tuple[str, ...]
    joint_names: tuple[str, ...]  # the actuated joints, in the order of q
    parent: np.ndarray  # (L,) int, parent link index (-1 for the root)
    T_parent_origin: np.ndarray  # (L, 4, 4) joint origin of each link in its parent link's frame (identity at root)
    axis: np.ndarray  # (L, 3) unit joint axis in the joint origin frame
    kind: np.ndarray  # (L,) int: fixed, revolute or prismatic
    q_index: np.ndarray  # (L,) int, which entry of q drives the link's joint (-1 for fixed)
    joint_limits: np.ndarray  # (4, 2) lower, upper
    joint_speed_limits: np.ndarray  # (4,) the URDF's velocity limits [rad/s] (inf where it gives none)
    base_index: int
    tip_index: int
    chisel_index: int  # the link that carries the chisel: it and the tip give the strike axis
    cylinders: tuple[Cylinder, ...] = ()

    @classmethod
    def from_machine(cls, desc: MachineDescription) -> Robot:
        """The machine's robot; its joint offsets live in the calibration and are passed to FK as dq."""
        return cls.from_urdf(
            desc.urdf,
            desc.joint_names,
            desc.tip_frame,
            desc.base_frame,
            load_cylinders(desc.cylinders),
            desc.chisel_link,
        )

    @classmethod
    def from_urdf(
        cls,
        urdf_path: Path,
        joint_names: tuple[str, ...],
        tip_frame: str,
        base_frame: str = "base",
        cylinders: tuple[Cylinder, ...] = (),
        chisel_link: str | None = None,
    ) -> Robot:
        """Walk the URDF's tree once; joints other than `joint_names` (the order of q) must be fixed. The chisel's
        link defaults to the link the last actuated joint moves."""
        urdf_path = Path(urdf_path)
        urdf = yourdfpy.URDF.load(str(urdf_path), build_scene_graph=False, load_meshes=False)
        joint_names = tuple(joint_names)
        joints = {j.name: j for j in urdf.robot.joints}
        for name in joint_names:
            if name not in joints:
                raise ValueError(f"{urdf_path}: joint {name!r} not found; joints: {', '.join(joints)}")
        by_child = {j.child: j for j in urdf.robot.joints}
        children: dict[str, list[str]] = {}
        for j in urdf.robot.joints:
            children.setdefault(j.parent, []).append(j.child)
        roots = [link.name for link in urdf.robot.links if link.name not in by_child]
        if len(roots) != 1:
            raise ValueError(f"{urdf_path}: expected one root link, found {roots}")

        names, parent, origins, axes, kinds, q_index = [], [], [], [], [], []
        limits = np.full((len(joint_names), 2), [-np.inf, np.inf])
        speeds = np.full(len(joint_names), np.inf)
        stack = [roots[0]]
        while stack:  # depth-first, so every parent precedes its children
            link = stack.pop()
            joint = by_child.get(link)
            names.append(link)
            stack.extend(reversed(children.get(link, [])))
            if joint is None:
                parent.append(-1)
                origins.append(np.eye(4))
                axes.append(np.array([1.0, 0.0, 0.0]))
                kinds.append(FIXED)
                q_index.append(-1)
                continue
            if joint.type not in _KINDS:
                raise ValueError(f"{urdf_path}: joint {joint.name!r} has unsupported type {joint.type!r}")
            driven = joint.name in joint_names
            if joint.type != "fixed" and not driven:
                raise ValueError(
                    f"{urdf_path}: joint {joint.name!r} is {joint.type} but not among the actuated joints "
                    f"{joint_names}; make it fixed or name it"
                )
            if driven and joint.type == "fixed":
                raise ValueError(f"{urdf_path}: actuated joint {joint.name!r} is fixed in the URDF")
            axis = np.array(joint.axis if joint.axis is not None else [1.0, 0.0, 0.0], dtype=np.float64)
            parent.append(names.index(joint.parent))
            origins.append(joint.origin if joint.origin is not None else np.eye(4))
            axes.append(axis / np.linalg.norm(axis))
            kinds.append(_KINDS[joint.type])
            q_index.append(joint_names.index(joint.name) if driven else -1)
            if driven and joint.type != "continuous" and joint.limit is not None:
                limits[q_index[-1]] = joint.limit.lower, joint.limit.upper
            if driven and joint.limit is not None and joint.limit.velocity:
                speeds[q_index[-1]] = joint.limit.velocity
        if chisel_link is None:
            chisel_link = names[q_index.index(len(joint_names) - 1)]
        for frame, what in ((base_frame, "base_frame"), (tip_frame, "tip_frame"), (chisel_link, "chisel_link")):
            if frame not in names:
                raise ValueError(f"{urdf_path}: {what} {frame!r} is not a link; links: {', '.join(names)}")
        for cyl in cylinders:
            for link in (cyl.parent_link, cyl.child_link):
                if link not in names:
                    raise ValueError(f"cylinder {cyl.name!r}: link {link!r} is not in {urdf_path}")
        return cls(
            urdf_path=urdf_path,
            link_names=tuple(names),
            joint_names=joint_names,
            parent=np.array(parent),
            T_parent_origin=np.array(origins, dtype=np.float64),
            axis=np.array(axes),
            kind=np.array(kinds),
            q_index=np.array(q_index),
            joint_limits=limits,
            joint_speed_limits=speeds,
            base_index=names.index(base_frame),
            tip_index=names.index(tip_frame),
            chisel_index=names.index(chisel_link),
            cylinders=tuple(cylinders),
        )

    def fk_jax(self, q: jnp.ndarray, dq: jnp.ndarray) -> jnp.ndarray:
        """JAX-traceable FK: (..., 4) q and dq (broadcastable) -> (..., L, 4, 4) T_base_link, at q + dq."""
        q = jnp.asarray(q) + jnp.asarray(dq)
        s = jnp.where(jnp.asarray(self.q_index) >= 0, q[..., jnp.asarray(np.maximum(self.q_index, 0))], 0.0)
        local = jnp.asarray(self.T_parent_origin) @ _joint_motion(jnp.asarray(self.kind), jnp.asarray(self.axis), s)
        T_root = [local[..., 0, :, :]]
        for i in range(1, len(self.link_names)):  # unrolled at trace time: L is small and fixed
            T_root.append(T_root[self.parent[i]] @ local[..., i, :, :])
        T_root_link = jnp.stack(T_root, axis=-3)
        T_base_root = _invert(T_root_link[..., self.base_index, :, :])
        return T_base_root[..., None, :, :] @ T_root_link

    @cached_property
    def _fk_jit(self):
        return jax.jit(self.fk_jax)

    def fk(self, q: np.ndarray, dq: np.ndarray | None = None) -> np.ndarray:
        """(..., 4) q and joint offsets dq (None: zeros) -> (..., L, 4, 4) float64 T_base_link in `link_names` order."""
        q = np.asarray(q, dtype=np.float64)
        dq = np.zeros(len(self.joint_names)) if dq is None else np.asarray(dq, dtype=np.float64)
        n = len(self.joint_names)
        if q.shape[-1:] != (n,) or dq.shape[-1:] != (n,):
            raise ValueError(f"fk: q and dq must end in {n} joint values, got shapes {q.shape} and {dq.shape}")
        return np.asarray(self._fk_jit(q, dq))

    @checked
    def link_poses(
        self, q: Float[np.ndarray, " J"], dq: Float[np.ndarray, " J"] | None = None
    ) -> dict[str, Float64[np.ndarray, "4 4"]]:
        """Joint readings q and offsets dq (None: zeros) -> {link name: T_base_link at q + dq}."""
        poses = self.fk(q, dq)
        return {name: poses[..., i, :, :] for i, name in enumerate(self.link_names)}

    def tip_pose(self, q: np.ndarray, dq: np.ndarray | None = None) -> np.ndarray:
        """(..., 4) q -> (..., 4, 4) T_base_tip."""
        return self.fk(q, dq)[..., self.tip_index, :, :]

    @checked
    def cylinder_pins(
        self, q: Float[np.ndarray, "*batch J"], dq: Float[np.ndarray, " J"] | None = None
    ) -> Float64[np.ndarray, "*batch C 2 3"]:
        """Joint readings q (any batch of them) and offsets dq -> the base-frame (barrel pin, rod-end pin) of each
        cylinder."""
        poses = self.fk(q, dq)
        pins = []
        for cyl in self.cylinders:
            ends = []
            for link, point in ((cyl.parent_link, cyl.parent_point), (cyl.child_link, cyl.child_point)):
                T = poses[..., self.link_names.index(link), :, :]
                ends.append(T[..., :3, :3] @ point + T[..., :3, 3])
            pins.append(np.stack(ends, axis=-2))
        return np.stack(pins, axis=-3) if pins else np.zeros((*np.shape(q)[:-1], 0, 2, 3))

    @checked
    def joint_frame(
        self, i: int, q: Float[np.ndarray, " J"], dq: Float[np.ndarray, " J"] | None = None
    ) -> Float64[np.ndarray, "4 4"]:
        """T_base_joint: the origin frame of actuated joint i (the order of q, e.g. `Role.SWING`), which its own
        motion does not move; its axis is fixed in it."""
        link = int(np.flatnonzero(self.q_index == i)[0])
        T_base_parent = self.fk(np.asarray(q, np.float64), dq)[self.parent[link]]
        return T_base_parent @ self.T_parent_origin[link]

    @checked
    def silhouette(
        self,
        T_base_links: Mapping[str, Float[np.ndarray, "4 4"]],
        K: Float[np.ndarray, "3 3"],
        T_cam_base: Float[np.ndarray, "4 4"],
        shape: tuple[int, int],
    ) -> Bool[np.ndarray, "H W"]:
        """Where the link meshes, at the poses `T_base_links`, cover an image of `shape` with intrinsics K: the
        robot as the model says a camera sees it (triangles reaching behind the camera's near plane left out). Each
        triangle is filled on its own: a fill of them all at once would take their overlaps for holes."""
        mask = np.zeros(shape, np.uint8)
        K = np.asarray(K, np.float64)
        for name, (vertices, triangles) in self.link_meshes().items():
            T = np.asarray(T_cam_base, np.float64) @ np.asarray(T_base_links[name], np.float64)
            p_cam = vertices @ T[:3, :3].T + T[:3, 3]
            front = np.all(p_cam[triangles][..., 2] > _SILHOUETTE_NEAR_M, axis=1)
            uv = (p_cam @ K.T)[:, :2] / np.maximum(p_cam[:, 2:3], 1e-6)
            for polygon in np.rint(np.clip(uv, -1e5, 1e5) * 16).astype(np.int32)[triangles[front]]:
                cv2.fillConvexPoly(mask, polygon, 1, lineType=cv2.LINE_8, shift=4)
        return mask.view(bool)

    def raycasting_scene(self, T_base_links: Mapping[str, np.ndarray]) -> o3d.t.geometry.RaycastingScene:
        """The link meshes at the poses `T_base_links`, in the base frame, to cast camera rays at (Open3D)."""
        scene = o3d.t.geometry.RaycastingScene()
        for name, (vertices, triangles) in self.link_meshes().items():
            T = np.asarray(T_base_links[name], np.float64)
            vertices_base = (vertices @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
            scene.add_triangles(o3d.core.Tensor(vertices_base), o3d.core.Tensor(triangles.astype(np.uint32)))
        return scene

    def link_meshes(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """{link name: ((V, 3) float64 vertices in the link frame, (F, 3) int32 triangles)} of every visual mesh."""
        return self._meshes

    @cached_property
    def _meshes(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        urdf = yourdfpy.URDF.load(str(self.urdf_path), build_scene_graph=False, load_meshes=False)
        meshes = {}
        for link in urdf.robot.links:
            parts = [_visual_mesh(v, self.urdf_path.parent) for v in link.visuals]
            parts = [p for p in parts if p is not None]
            if parts:
                mesh = trimesh.util.concatenate(parts)
                meshes[link.name] = (np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int32))
        return meshes


def _invert(T: jnp.ndarray) -> jnp.ndarray:
    R_inv = jnp.swapaxes(T[..., :3, :3], -1, -2)
    t_inv = -(R_inv @ T[..., :3, 3:])
    return T.at[..., :3, :3].set(R_inv).at[..., :3, 3:].set(t_inv)


def _visual_mesh(visual: yourdfpy.Visual, urdf_dir: Path) -> trimesh.Trimesh | None:
    """One URDF visual as a trimesh in its link's frame (visual origin and scale applied)."""
    g = visual.geometry
    if g.mesh is not None:
        mesh = trimesh.load(_resolve(g.mesh.filename, urdf_dir), force="mesh")
        if g.mesh.scale is not None:
            mesh.apply_scale(np.broadcast_to(np.asarray(g.mesh.scale, dtype=np.float64), (3,)))
    elif g.box is not None:
        mesh = trimesh.creation.box(extents=g.box.size)
    elif g.cylinder is not None:
        mesh = trimesh.creation.cylinder(radius=g.cylinder.radius, height=g.cylinder.length)
    elif g.sphere is not None:
        mesh = trimesh.creation.icosphere(radius=g.sphere.radius)
    else:
        return None
    if visual.origin is not None:
        mesh.apply_transform(visual.origin)
    return mesh


def _resolve(filename: str, urdf_dir: Path) -> Path:
    """A URDF mesh path, relative to the URDF's folder; `package://pkg/rest` is rest in that folder or pkg/rest in it
    or in a folder above (ROS packages are folders named after them)."""
    filename = filename.removeprefix("file://")
    if not filename.startswith("package://"):
        return urdf_dir / filename  # an absolute filename stays absolute
    pkg, _, rest = filename.removeprefix("package://").partition("/")
    candidates = [urdf_dir / rest, *(folder / pkg / rest for folder in (urdf_dir, *urdf_dir.parents))]
    for path in candidates:
        if path.exists():
            return path
    raise FileNotFoundError(f"mesh {filename!r}: not found as {candidates[0]} nor as {pkg}/{rest} above {urdf_dir}")
