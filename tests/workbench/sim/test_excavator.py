"""The committed excavator assets: up to date, realistic meshes, reach over the grate, plausible cylinders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.optimize import least_squares

from pipeline.robot import Robot
from workbench.sim import excavator
from workbench.sim.source import default_rig

MAX_TILT_RAD = np.deg2rad(25.0)


def test_committed_assets_match_the_generator(tmp_path: Path) -> None:
    excavator.generate(tmp_path)
    for name in ("excavator.urdf", "cylinders.yaml", "machine.yaml"):
        assert (tmp_path / name).read_text() == (excavator.ASSET_DIR / name).read_text(), f"{name} is stale"
    for fresh in sorted((tmp_path / "meshes").iterdir()):
        a, b = trimesh.load(fresh), trimesh.load(excavator.ASSET_DIR / "meshes" / fresh.name)
        assert a.faces.shape == b.faces.shape, f"{fresh.name} is stale"
        np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-6, err_msg=f"{fresh.name} is stale")


def test_link_meshes_are_watertight_and_not_boxes(robot: Robot) -> None:
    meshes = robot.link_meshes()
    assert set(meshes) == {"base", "turret", "boom", "arm", "hammer"}
    for name, (vertices, triangles) in meshes.items():
        mesh = trimesh.Trimesh(vertices, triangles)
        assert mesh.is_watertight, name
        assert 200 <= len(triangles) <= 5000, name
        # A box fills its oriented bounding box; these shapes leave much of it empty.
        assert mesh.volume < 0.8 * mesh.bounding_box_oriented.volume, name


def test_home_parks_the_hammer_raised_clear_of_the_grate(robot: Robot) -> None:
    poses = robot.link_poses(excavator.HOME_Q)
    vertices, _ = robot.link_meshes()["hammer"]
    hammer = vertices @ poses["hammer"][:3, :3].T + poses["hammer"][:3, 3]
    grate = default_rig().grate
    grate_near_edge = grate.T_base_grizzly[0, 3] - grate.size_m / 2
    assert hammer[:, 0].max() < grate_near_edge
    assert poses["chisel_tip"][2, 3] > grate.T_base_grizzly[2, 3] + 0.2
    lo, hi = robot.joint_limits.T
    assert np.all((lo <= excavator.HOME_Q) & (excavator.HOME_Q <= hi))


def _solve_tip(robot: Robot, target: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Numerical IK: the chisel tip at `target` with the chisel within MAX_TILT_RAD of vertical, within limits."""
    lo, hi = robot.joint_limits.T
    margin = 1e-6

    def residual(q: np.ndarray) -> np.ndarray:
        T = robot.tip_pose(q)
        tilt = np.arccos(np.clip(T[2, 2], -1.0, 1.0))  # the tip frame's z points up along the chisel
        return np.append(T[:3, 3] - target, max(0.0, tilt - 0.8 * MAX_TILT_RAD))

    best = None
    for seed in ([0.0, 0.8, -0.6, -0.3], [0.0, 0.4, -1.0, -0.5], [0.0, 1.0, -0.2, 0.0]):
        seed = np.clip(seed, lo + margin, hi - margin)
        seed[0] = np.arctan2(target[1], target[0])
        q = least_squares(residual, seed, bounds=(lo, hi)).x
        T = robot.tip_pose(q)
        result = (np.linalg.norm(T[:3, 3] - target), np.arccos(np.clip(T[2, 2], -1.0, 1.0)), q)
        if best is None or result[0] < best[0]:
            best = result
        if best[0] < 1e-4:
            break
    return best


@pytest.mark.parametrize("height_above_grate", [0.0, 0.5])
def test_chisel_reaches_the_whole_grate_near_vertical(robot: Robot, height_above_grate: float) -> None:
    grate = default_rig().grate
    half = grate.size_m / 2
    cx, cy, cz = grate.T_base_grizzly[:3, 3]
    failures = []
    for x in np.linspace(cx - half, cx + half, 7):
        for y in np.linspace(cy - half, cy + half, 7):
            target = np.array([x, y, cz + height_above_grate])
            error, tilt, _ = _solve_tip(robot, target)
            if error > 1e-3 or tilt > MAX_TILT_RAD:
                failures.append((target.round(2), round(error, 4), round(np.rad2deg(tilt), 1)))
    assert not failures, failures


def test_cylinder_lengths_stay_plausible(robot: Robot) -> None:
    lo, hi = robot.joint_limits.T
    qs = np.random.default_rng(0).uniform(lo, hi, (2000, 4))
    pins = robot.cylinder_pins(
        np.vstack([qs, np.stack(np.meshgrid(*robot.joint_limits, indexing="ij"), -1).reshape(-1, 4)])
    )
    lengths = np.linalg.norm(pins[:, :, 1] - pins[:, :, 0], axis=-1)
    for i, cyl in enumerate(robot.cylinders):
        shortest, longest = lengths[:, i].min(), lengths[:, i].max()
        assert shortest > 0.4, cyl.name  # room for the barrel around a retracted rod
        assert longest / shortest < 1.8, cyl.name  # stroke shorter than the retracted length
        assert cyl.rod_radius < cyl.barrel_radius, cyl.name
