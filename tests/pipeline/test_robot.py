"""Forward kinematics against yourdfpy, conventions on a hand-written URDF, and input errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
import yourdfpy

from pipeline.config import ConfigError, MachineDescription
from pipeline.robot import Robot, load_cylinders


def _random_q(robot: Robot, n: int, seed: int = 0) -> np.ndarray:
    lo, hi = robot.joint_limits.T
    return np.random.default_rng(seed).uniform(lo, hi, (n, 4))


def test_fk_matches_yourdfpy_on_every_link(robot: Robot) -> None:
    urdf = yourdfpy.URDF.load(str(robot.urdf_path), load_meshes=False)
    qs = _random_q(robot, 1000)
    poses = robot.fk(qs)
    assert poses.shape == (1000, len(robot.link_names), 4, 4)
    pos_err, rot_err = 0.0, 0.0
    for q, T in zip(qs, poses, strict=True):
        urdf.update_cfg(dict(zip(robot.joint_names, q, strict=True)))
        for i, link in enumerate(robot.link_names):
            ref = urdf.get_transform(link, "base")
            pos_err = max(pos_err, np.abs(T[i, :3, 3] - ref[:3, 3]).max())
            rot_err = max(rot_err, np.abs(T[i, :3, :3] - ref[:3, :3]).max())
    assert pos_err < 1e-5
    assert rot_err < 1e-6


def test_batched_equals_unbatched(robot: Robot) -> None:
    qs = _random_q(robot, 5, seed=1)
    batched = robot.fk(qs)
    for q, T in zip(qs, batched, strict=True):
        np.testing.assert_allclose(robot.fk(q), T, atol=1e-12)
    assert robot.tip_pose(qs).shape == (5, 4, 4)
    assert robot.cylinder_pins(qs).shape == (5, len(robot.cylinders), 2, 3)
    poses = robot.link_poses(qs[0])
    np.testing.assert_allclose(poses["chisel_tip"], robot.tip_pose(qs[0]), atol=1e-12)
    assert set(poses) == set(robot.link_names)


def test_dq_shifts_the_configuration(robot: Robot) -> None:
    qs = _random_q(robot, 8, seed=2)
    dq = np.array([0.01, -0.02, 0.03, -0.04])
    np.testing.assert_allclose(robot.fk(qs, dq), robot.fk(qs + dq), atol=1e-12)
    np.testing.assert_allclose(robot.cylinder_pins(qs[0], dq), robot.cylinder_pins(qs[0] + dq), atol=1e-12)
    np.testing.assert_allclose(robot.fk(qs, None), robot.fk(qs, np.zeros(4)), atol=0)


def test_fk_jax_is_differentiable(robot: Robot) -> None:
    import jax
    import jax.numpy as jnp

    q = jnp.asarray(_random_q(robot, 1, seed=3)[0])
    grad = jax.jit(jax.grad(lambda dq: robot.fk_jax(q, dq)[robot.tip_index, 2, 3]))(jnp.zeros(4))
    eps = 1e-6
    numeric = [(robot.tip_pose(q + eps * e)[2, 3] - robot.tip_pose(q - eps * e)[2, 3]) / (2 * eps) for e in np.eye(4)]
    np.testing.assert_allclose(grad, numeric, atol=1e-6)


def test_link_meshes_are_in_link_frames(robot: Robot) -> None:
    meshes = robot.link_meshes()
    assert set(meshes) == {"base", "turret", "boom", "arm", "hammer"}
    vertices, triangles = meshes["hammer"]
    assert vertices.dtype == np.float64 and triangles.dtype == np.int32
    assert vertices[:, 2].min() == pytest.approx(-0.85, abs=1e-4)  # the chisel point is at the tip frame's origin


TWO_LINKS = """<?xml version="1.0"?>
<robot name="pin">
  <link name="root"/>
  <link name="a">
    <visual><origin xyz="0 0 0.5" rpy="0 0 0"/><geometry><box size="0.2 0.4 1.0"/></geometry></visual>
  </link>
  <link name="b"/>
  <joint name="j1" type="revolute">
    <parent link="root"/><child link="a"/>
    <origin xyz="1 0 0" rpy="0 0 1.5707963267948966"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="2" effort="1" velocity="1"/>
  </joint>
  <joint name="j2" type="prismatic">
    <parent link="a"/><child link="b"/>
    <origin xyz="0 0 1" rpy="0 0 0"/><axis xyz="2 0 0"/>
    <limit lower="0" upper="0.5" effort="1" velocity="1"/>
  </joint>
  {extra}
</robot>
"""


def _write(tmp_path: Path, extra: str = "") -> Path:
    path = tmp_path / "pin.urdf"
    path.write_text(TWO_LINKS.replace("{extra}", extra))
    return path


def test_convention_pin_hand_computed(tmp_path: Path) -> None:
    robot = Robot.from_urdf(_write(tmp_path), ("j1", "j2"), tip_frame="b", base_frame="root")
    np.testing.assert_allclose(robot.joint_limits, [[-1, 2], [0, 0.5]])
    poses = robot.link_poses(np.array([np.pi / 2, 0.3]))
    # a: 90 deg from the origin rpy plus 90 deg from j1, so its x axis points along -x of root.
    np.testing.assert_allclose(poses["a"], [[-1, 0, 0, 1], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], atol=1e-12)
    # b: 1 m up from a, then 0.3 m along a's (normalised) x axis, i.e. root -x.
    np.testing.assert_allclose(poses["b"][:3, 3], [0.7, 0.0, 1.0], atol=1e-12)
    vertices, _ = robot.link_meshes()["a"]
    np.testing.assert_allclose(vertices.min(axis=0), [-0.1, -0.2, 0.0], atol=1e-12)
    # Expressed in a non-root base frame, the base itself is the identity.
    robot_a = Robot.from_urdf(_write(tmp_path), ("j1", "j2"), tip_frame="b", base_frame="a")
    np.testing.assert_allclose(robot_a.link_poses(np.array([0.4, 0.3]))["a"], np.eye(4), atol=1e-12)


def test_non_fixed_joint_must_be_actuated(tmp_path: Path) -> None:
    extra = '<link name="c"/><joint name="j3" type="revolute"><parent link="b"/><child link="c"/><axis xyz="0 1 0"/>'
    extra += '<limit lower="0" upper="1" effort="1" velocity="1"/></joint>'
    with pytest.raises(ValueError, match="'j3' is revolute but not among the actuated joints"):
        Robot.from_urdf(_write(tmp_path, extra), ("j1", "j2"), tip_frame="b", base_frame="root")
    with pytest.raises(ValueError, match="joint 'nope' not found"):
        Robot.from_urdf(_write(tmp_path), ("j1", "nope"), tip_frame="b", base_frame="root")
    with pytest.raises(ValueError, match="tip_frame 'tip' is not a link"):
        Robot.from_urdf(_write(tmp_path), ("j1", "j2"), tip_frame="tip", base_frame="root")


def test_wrong_q_length(robot: Robot) -> None:
    with pytest.raises(ValueError, match="must end in 4 joint values"):
        robot.fk(np.zeros(3))
    with pytest.raises(ValueError, match="must end in 4 joint values"):
        robot.tip_pose(np.zeros(4), dq=np.zeros(5))


def test_cylinder_file_errors_name_the_field(machine: MachineDescription, tmp_path: Path) -> None:
    good = load_cylinders(machine.cylinders)
    assert [c.name for c in good] == ["boom_cylinder", "arm_cylinder", "hammer_cylinder"]
    path = tmp_path / "cylinders.yaml"
    path.write_text(
        "cylinders:\n- {name: c, parent_link: a, parent_point: [0, 0, 0], child_link: b, rod_radius: 0.1}\n"
    )
    with pytest.raises(ConfigError, match=r"cylinders\[0\]\.child_point: expected 3 numbers"):
        load_cylinders(path)
    path.write_text(
        "cylinders:\n- {name: c, parent_link: a, parent_point: [0, 0, 0], child_link: b, child_point: [1, 0, 0],"
        " barrel_radius: -1, rod_radius: 0.1}\n"
    )
    with pytest.raises(ConfigError, match=r"cylinders\[0\]\.barrel_radius: expected a positive number"):
        load_cylinders(path)
    path.write_text(
        "cylinders:\n- {name: c, parent_link: root, parent_point: [0, 0, 0], child_link: nowhere,"
        " child_point: [1, 0, 0], barrel_radius: 0.1, rod_radius: 0.1}\n"
    )
    with pytest.raises(ValueError, match="cylinder 'c': link 'nowhere'"):
        Robot.from_urdf(_write(tmp_path), ("j1", "j2"), "b", "root", load_cylinders(path))


def test_package_mesh_paths_resolve(tmp_path: Path) -> None:
    package = tmp_path / "my_robot"
    (package / "urdf").mkdir(parents=True)
    (package / "meshes").mkdir()
    trimesh.creation.icosphere(radius=0.5).export(package / "meshes" / "ball.stl")
    urdf = package / "urdf" / "r.urdf"
    urdf.write_text(
        '<robot name="r"><link name="root"><visual><origin xyz="1 0 0" rpy="0 0 0"/>'
        '<geometry><mesh filename="package://my_robot/meshes/ball.stl" scale="2 2 2"/></geometry></visual></link>'
        '<link name="tip"/><joint name="j" type="continuous"><parent link="root"/><child link="tip"/>'
        '<axis xyz="0 0 1"/></joint></robot>'
    )
    robot = Robot.from_urdf(urdf, ("j",), tip_frame="tip", base_frame="root")
    vertices, _ = robot.link_meshes()["root"]
    np.testing.assert_allclose(vertices.min(axis=0), [0.0, -1.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(robot.joint_limits, [[-np.inf, np.inf]])


def test_the_silhouette_is_where_camera_rays_meet_the_meshes(robot: Robot, rig) -> None:
    """The meshes filled triangle by triangle cover the pixels whose rays meet them (Open3D ray casting), but for
    the outline's pixels: no holes where triangles overlap (a fill of them all at once would make those holes)."""
    from pipeline.geometry import invert
    from pipeline.o3d import o3d

    camera = rig.cameras[0]
    K = np.asarray(camera.K, np.float64).copy()
    K[:2] /= 4  # a quarter-size image: a few thousand pixels on the arm
    h, w = camera.height_px // 4, camera.width_px // 4
    T_base_links = robot.link_poses(np.array([0.3, 0.2, -0.6, 0.1]))
    T_cam_base = invert(rig.T_base_aux @ camera.T_aux_cam)
    silhouette = robot.silhouette(T_base_links, K, T_cam_base, (h, w))
    v, u = np.mgrid[0:h, 0:w]
    directions = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T
    T_base_cam = invert(T_cam_base)
    rays = np.concatenate([np.broadcast_to(T_base_cam[:3, 3], directions.shape), directions @ T_base_cam[:3, :3].T], 1)
    hit = np.isfinite(
        robot.raycasting_scene(T_base_links).cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    )
    hit = hit.reshape(h, w)
    assert hit.sum() > 1000
    differ = silhouette != hit
    outline = hit ^ cv2.erode(hit.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    outline |= cv2.dilate(hit.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & ~hit
    assert not (differ & ~outline).any(), int((differ & ~outline).sum())
