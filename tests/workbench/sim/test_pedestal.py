"""The committed pedestal breaker: up to date, loadable, FK as yourdfpy's, meshes, reach over its grate, parking,
chisel and cylinders, and different enough from the excavator to test the pipeline on another machine."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
import yourdfpy

from pipeline.config import MachineDescription, load_machine
from pipeline.robot import Robot, Role
from workbench.sim import excavator, pedestal
from workbench.sim.motion import chisel_axis_world, solve_tip_ik

# The second rig's grate, in the pedestal's base frame: a square whose top is above the floor.
GRATE_CENTRE_TOP_BASE = np.array([2.4, 0.0, 0.5])
GRATE_SIZE_M = 1.2
MAX_TILT_RAD = np.deg2rad(20.0)
# Working poses the reach check starts its IK from (swing turned to the target): slew, boom, stick, breaker [deg].
IK_SEEDS_DEG = ((0.0, -35.0, 100.0, 20.0), (0.0, -50.0, 125.0, 45.0), (0.0, -25.0, 80.0, 0.0))


@pytest.fixture(scope="module")
def pedestal_machine() -> MachineDescription:
    return load_machine(pedestal.ASSET_DIR / "machine.yaml")


@pytest.fixture(scope="module")
def pedestal_robot(pedestal_machine: MachineDescription) -> Robot:
    return Robot.from_machine(pedestal_machine)


def test_committed_assets_match_the_generator(tmp_path: Path) -> None:
    pedestal.generate(tmp_path)
    for name in ("pedestal.urdf", "cylinders.yaml", "machine.yaml"):
        assert (tmp_path / name).read_text() == (pedestal.ASSET_DIR / name).read_text(), f"{name} is stale"
    fresh_meshes = sorted(p.name for p in (tmp_path / "meshes").iterdir())
    assert fresh_meshes == sorted(p.name for p in (pedestal.ASSET_DIR / "meshes").iterdir())
    for name in fresh_meshes:
        a, b = trimesh.load(tmp_path / "meshes" / name), trimesh.load(pedestal.ASSET_DIR / "meshes" / name)
        assert a.faces.shape == b.faces.shape, f"{name} is stale"
        np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-6, err_msg=f"{name} is stale")


def test_machine_loads_with_its_own_names_and_home(pedestal_machine: MachineDescription, pedestal_robot: Robot) -> None:
    assert pedestal_machine.joint_names == ("slew", "boom_pivot", "stick_pivot", "breaker_pivot")
    assert pedestal_robot.joint_names == pedestal_machine.joint_names
    assert pedestal_robot.link_names[pedestal_robot.base_index] == "pedestal"
    assert pedestal_robot.link_names[pedestal_robot.tip_index] == "chisel_point"
    assert pedestal_robot.link_names[pedestal_robot.chisel_index] == "breaker"
    np.testing.assert_allclose(pedestal_machine.home_q, pedestal.HOME_Q, atol=1e-11)
    lo, hi = pedestal_robot.joint_limits.T
    assert np.all((lo < pedestal_machine.home_q) & (np.asarray(pedestal_machine.home_q) < hi))
    assert pedestal_machine.chisel.body_radius_m == pedestal.CHISEL_SHAPE["body_radius_m"]


def test_fk_matches_yourdfpy_on_every_link(pedestal_robot: Robot) -> None:
    urdf = yourdfpy.URDF.load(str(pedestal_robot.urdf_path), load_meshes=False)
    lo, hi = pedestal_robot.joint_limits.T
    qs = np.random.default_rng(0).uniform(lo, hi, (300, 4))
    poses = pedestal_robot.fk(qs)
    base = pedestal_robot.link_names[pedestal_robot.base_index]
    pos_err, rot_err = 0.0, 0.0
    for q, T in zip(qs, poses, strict=True):
        urdf.update_cfg(dict(zip(pedestal_robot.joint_names, q, strict=True)))
        for i, link in enumerate(pedestal_robot.link_names):
            ref = urdf.get_transform(link, base)
            pos_err = max(pos_err, np.abs(T[i, :3, 3] - ref[:3, 3]).max())
            rot_err = max(rot_err, np.abs(T[i, :3, :3] - ref[:3, :3]).max())
    assert pos_err < 1e-5
    assert rot_err < 1e-6


def test_link_meshes_are_watertight_and_not_boxes(pedestal_robot: Robot) -> None:
    meshes = pedestal_robot.link_meshes()
    assert set(meshes) == set(pedestal.LINK_MESHES)
    for name, (vertices, triangles) in meshes.items():
        mesh = trimesh.Trimesh(vertices, triangles)
        assert mesh.is_watertight, name
        assert 200 <= len(triangles) <= 5000, name
        assert mesh.volume < 0.8 * mesh.bounding_box_oriented.volume, name


def test_chisel_shape_is_the_breaker_meshs(pedestal_machine: MachineDescription, pedestal_robot: Robot) -> None:
    """The pressing trials' chisel is the breaker mesh's, in the tip frame (z up the chisel): sliced across the
    chisel, the mesh is as wide as the point, the shank and the body say."""
    shape = pedestal_machine.chisel
    mesh = trimesh.Trimesh(*pedestal_robot.link_meshes()["breaker"])
    mesh.apply_transform(np.linalg.inv(pedestal_robot.T_parent_origin[pedestal_robot.tip_index]))  # T_tip_breaker
    assert mesh.bounds[0, 2] == pytest.approx(0.0, abs=1e-6)

    def radius_at(z: float) -> float:
        section = mesh.section(plane_origin=(0.0, 0.0, z), plane_normal=(0.0, 0.0, 1.0))
        return float(np.hypot(section.vertices[:, 0], section.vertices[:, 1]).max())

    for z in np.linspace(0.1, 0.9, 5) * shape.point_length_m:
        cone = shape.point_tip_radius_m + (shape.shank_radius_m - shape.point_tip_radius_m) * z / shape.point_length_m
        assert radius_at(z) == pytest.approx(cone, abs=1e-3), z
    for z in np.linspace(shape.point_length_m, shape.shank_top_m, 5)[1:-1]:
        assert radius_at(z) == pytest.approx(shape.shank_radius_m, abs=1e-3), z
    body = [radius_at(z) for z in np.linspace(shape.body_bottom_m, shape.body_top_m, 9)[1:-1]]
    assert max(body) == pytest.approx(shape.body_radius_m, abs=0.01)
    assert min(body) > 2 * shape.shank_radius_m


def _reach(robot: Robot, p_tip_base: np.ndarray) -> tuple[float, float]:
    """(tip position error [m], chisel tilt from straight down [rad]) of the best IK solution from the seeds, each
    within the joint limits."""
    lo, hi = robot.joint_limits.T
    best = (np.inf, np.inf)
    for seed_deg in IK_SEEDS_DEG:
        seed = np.deg2rad(seed_deg)
        seed[Role.SWING] = np.arctan2(p_tip_base[1], p_tip_base[0])
        q = solve_tip_ik(robot, p_tip_base, seed)
        assert np.all((lo <= q) & (q <= hi)), np.rad2deg(q)
        poses = robot.link_poses(q)
        error = float(np.linalg.norm(poses[robot.link_names[robot.tip_index]][:3, 3] - p_tip_base))
        tilt = float(np.arccos(np.clip(-chisel_axis_world(poses, robot)[2], -1.0, 1.0)))
        best = min(best, (error, tilt))
        if error < 1e-4 and tilt < 1e-3:
            break
    return best


@pytest.mark.parametrize("height_above_grate", [0.0, 0.25, 0.5])
def test_chisel_reaches_the_whole_grate_near_vertical(pedestal_robot: Robot, height_above_grate: float) -> None:
    """A 7 x 7 grid over the grate's top, raised by `height_above_grate`: the tip on it, the chisel near vertical."""
    half = GRATE_SIZE_M / 2
    cx, cy, cz = GRATE_CENTRE_TOP_BASE
    failures = []
    for x in np.linspace(cx - half, cx + half, 7):
        for y in np.linspace(cy - half, cy + half, 7):
            target = np.array([x, y, cz + height_above_grate])
            error, tilt = _reach(pedestal_robot, target)
            if error > 1e-3 or tilt > MAX_TILT_RAD:
                failures.append((target.round(2), round(error, 4), round(np.rad2deg(tilt), 1)))
    assert not failures, failures


def test_home_parks_the_breaker_beside_the_grate_and_above_it(
    pedestal_machine: MachineDescription, pedestal_robot: Robot
) -> None:
    """Parked, no moving link is over the grate (nor within a margin of it): a parked scene shows the grate whole."""
    poses = pedestal_robot.link_poses(np.asarray(pedestal_machine.home_q))
    half, margin = GRATE_SIZE_M / 2, 0.5
    for link, (vertices, _) in pedestal_robot.link_meshes().items():
        if link == pedestal_robot.link_names[pedestal_robot.base_index]:
            continue
        p_base = vertices @ poses[link][:3, :3].T + poses[link][:3, 3]
        offset = np.abs(p_base[:, :2] - GRATE_CENTRE_TOP_BASE[:2])
        assert not np.any(np.all(offset < half + margin, axis=1)), link
    vertices, _ = pedestal_robot.link_meshes()["breaker"]
    p_base = vertices @ poses["breaker"][:3, :3].T + poses["breaker"][:3, 3]
    assert p_base[:, 2].min() > GRATE_CENTRE_TOP_BASE[2] + 0.2


def test_differs_from_the_excavator_in_limits_and_base_height(pedestal_robot: Robot) -> None:
    excavator_robot = Robot.from_machine(load_machine(excavator.ASSET_DIR / "machine.yaml"))
    for role in Role:
        limits, excavator_limits = pedestal_robot.joint_limits[role], excavator_robot.joint_limits[role]
        assert not np.allclose(limits, excavator_limits, atol=0.05), role.name
    assert np.ptp(pedestal_robot.joint_limits[Role.SWING]) < np.deg2rad(220.0)
    slew_height = pedestal_robot.joint_frame(Role.SWING, np.zeros(4))[2, 3]
    assert 1.2 <= slew_height <= 1.6
    assert slew_height > excavator_robot.joint_frame(Role.SWING, np.zeros(4))[2, 3] + 0.8


def test_cylinder_pins_lie_on_their_links(pedestal_robot: Robot) -> None:
    meshes = {name: trimesh.Trimesh(*mesh) for name, mesh in pedestal_robot.link_meshes().items()}
    assert [c.name for c in pedestal_robot.cylinders] == ["boom_cylinder", "stick_cylinder", "breaker_cylinder"]
    for cyl in pedestal_robot.cylinders:
        for link, point in ((cyl.parent_link, cyl.parent_point), (cyl.child_link, cyl.child_point)):
            assert meshes[link].contains(point[None])[0], (cyl.name, link)


def test_cylinders_stroke_monotonically_within_plausible_lengths(pedestal_robot: Robot) -> None:
    """Each cylinder drives the joint after its parent link: its length runs one way over that joint's range (no
    dead centre), with room for the barrel and a stroke shorter than the retracted length."""
    lo, hi = pedestal_robot.joint_limits.T
    for role, cyl in zip((Role.BOOM, Role.ARM, Role.HAMMER), pedestal_robot.cylinders, strict=True):
        qs = np.tile((lo + hi) / 2, (200, 1))
        qs[:, role] = np.linspace(lo[role], hi[role], 200)
        pins = pedestal_robot.cylinder_pins(qs)[:, pedestal_robot.cylinders.index(cyl)]
        lengths = np.linalg.norm(pins[:, 1] - pins[:, 0], axis=-1)
        steps = np.diff(lengths)
        assert np.all(steps > 0) or np.all(steps < 0), cyl.name
        assert lengths.min() > 0.4, cyl.name
        assert lengths.max() / lengths.min() < 1.8, cyl.name
        assert cyl.rod_radius < cyl.barrel_radius, cyl.name
