"""Inverse kinematics: round trips through FK (with joint offsets), what the 4-DOF arm cannot reach, limits, shapes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.config import ReachabilityParams, load_machine
from pipeline.kinematics import HammerIK
from pipeline.robot import Robot

MACHINE = Path(__file__).parents[2] / "workbench" / "sim" / "assets" / "excavator" / "machine.yaml"
PARAMS = ReachabilityParams()
DQ = np.array([0.02, -0.015, 0.01, -0.03])
DOWN = np.array([0.0, 0.0, -1.0])


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot.from_machine(load_machine(MACHINE))


@pytest.fixture(scope="module")
def ik(robot: Robot) -> HammerIK:
    return HammerIK(robot, DQ)


def _tip_and_axis(robot: Robot, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) readings -> (N, 3) tip and (N, 3) chisel axis (hammer joint origin -> tip), straight from FK."""
    T = robot.fk(q, dq)
    hammer = robot.chisel_index
    tip = T[:, robot.tip_index, :3, 3]
    d = tip - T[:, hammer, :3, 3]
    return tip, d / np.linalg.norm(d, axis=1, keepdims=True)


def _over_grate(robot: Robot, n: int, dq: np.ndarray, seed: int = 0) -> np.ndarray:
    """(n, 4) random in-limit readings whose tip is in the band over the grate (base frame)."""
    lo, hi = robot.joint_limits.T
    q = np.random.default_rng(seed).uniform(lo, hi, (40_000, 4)) - dq
    p, _ = _tip_and_axis(robot, q, dq)
    inside = (p[:, 0] > 1.2) & (p[:, 0] < 2.8) & (np.abs(p[:, 1]) < 0.9) & (p[:, 2] > 0.3) & (p[:, 2] < 1.2)
    assert inside.sum() >= n
    return q[inside][:n]


def _angle(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, axis=-1))


def test_round_trip_through_fk_with_offsets(robot: Robot, ik: HammerIK) -> None:
    q_true = _over_grate(robot, 16, DQ)
    p, a = _tip_and_axis(robot, q_true, DQ)
    sol = ik.solve(p, a, np.zeros(4), PARAMS)
    assert sol.q.shape == (16, 4) and sol.q.dtype == np.float64
    assert sol.reachable.all()
    # The returned q are readings: FK at q + dq, not at q, must land on the pose.
    p_got, a_got = _tip_and_axis(robot, sol.q, DQ)
    np.testing.assert_array_less(np.linalg.norm(p_got - p, axis=1), 1e-3)
    np.testing.assert_array_less(_angle(a_got, a), 5e-3)
    np.testing.assert_allclose(sol.position_error_m, np.linalg.norm(p_got - p, axis=1), atol=1e-9)
    np.testing.assert_allclose(sol.axis_error_rad, _angle(a_got, a), atol=1e-6)
    p_no_offsets, _ = _tip_and_axis(robot, sol.q, np.zeros(4))
    assert np.median(np.linalg.norm(p_no_offsets - p, axis=1)) > 0.02


def test_reading_that_reaches_is_kept(robot: Robot, ik: HammerIK) -> None:
    """Of the solutions that reach a pose, the one nearest the current reading wins (the least motion)."""
    q_true = _over_grate(robot, 8, DQ, seed=1)
    p, a = _tip_and_axis(robot, q_true, DQ)
    sol = ik.solve(p, a, q_true, PARAMS)
    np.testing.assert_allclose(sol.q, q_true, atol=1e-6)


def test_target_out_of_reach(ik: HammerIK) -> None:
    sol = ik.solve(np.array([[10.0, 0.0, 0.5], [2.0, 0.0, 0.6]]), np.array([DOWN, DOWN]), np.zeros(4), PARAMS)
    np.testing.assert_array_equal(sol.reachable, [False, True])
    assert sol.position_error_m[0] > 5.0


def test_axis_out_of_the_swing_plane_is_unreachable(ik: HammerIK) -> None:
    """The swing sets the arm's plane: a strike axis tilted sideways out of it is unreachable, beyond the tolerance
    (0.02 rad, 1.15 deg), even where the position and a vertical strike are reachable."""
    p = np.array([2.0, 0.3, 0.6])
    bearing = np.arctan2(p[1], p[0])
    sideways = np.array([-np.sin(bearing), np.cos(bearing), 0.0])
    axes = np.array([np.cos(t) * DOWN + np.sin(t) * sideways for t in np.deg2rad([0.0, 0.5, 2.0, 30.0, 90.0])])
    sol = ik.solve(np.tile(p, (5, 1)), axes, np.zeros(4), PARAMS)
    np.testing.assert_array_equal(sol.reachable, [True, True, False, False, False])
    assert sol.axis_error_rad[3] > np.deg2rad(25.0)
    # A radial tilt of the same 30 deg stays in the swing plane, and is reachable there.
    radial = np.array([np.cos(bearing), np.sin(bearing), 0.0])
    tilted = np.cos(np.deg2rad(30.0)) * DOWN + np.sin(np.deg2rad(30.0)) * radial
    assert ik.solve(p[None], tilted[None], np.zeros(4), PARAMS).reachable[0]


def test_returned_q_within_limits(robot: Robot, ik: HammerIK) -> None:
    rng = np.random.default_rng(2)
    p = rng.uniform([-4.0, -4.0, -1.0], [4.0, 4.0, 3.0], (16, 3))
    a = rng.normal(size=(16, 3))
    lo, hi = robot.joint_limits.T
    readings = rng.uniform(lo - 1.0, hi + 1.0, (16, 4))  # seeds outside the limits too
    sol = ik.solve(p, a, readings, PARAMS)
    model = sol.q + DQ
    assert np.all((model >= lo - 1e-12) & (model <= hi + 1e-12))
    assert not sol.reachable.all()
    assert np.all(np.isfinite(sol.position_error_m)) and np.all(np.isfinite(sol.axis_error_rad))


def test_padding_does_not_change_results(robot: Robot, ik: HammerIK) -> None:
    """3 poses run padded to 32, 40 padded to 64: the padding rows and the bucket leave the real poses' results."""
    q_true = _over_grate(robot, 40, DQ, seed=3)
    p, a = _tip_and_axis(robot, q_true, DQ)
    few = ik.solve(p[:3], a[:3], np.zeros(4), PARAMS)
    more = ik.solve(p, a, np.zeros(4), PARAMS)
    np.testing.assert_allclose(few.q, more.q[:3], atol=1e-12)
    np.testing.assert_array_equal(few.reachable, more.reachable[:3])


def test_no_poses(ik: HammerIK) -> None:
    sol = ik.solve(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(4), PARAMS)
    assert sol.q.shape == (0, 4)
    assert sol.reachable.shape == sol.position_error_m.shape == sol.axis_error_rad.shape == (0,)
    assert sol.reachable.dtype == bool


def test_shape_errors_name_the_argument(robot: Robot, ik: HammerIK) -> None:
    p, a = np.zeros((2, 3)), np.tile(DOWN, (2, 1))
    with pytest.raises(ValueError, match=r"positions_base must have shape \(N, 3\)"):
        ik.solve(np.zeros((2, 2)), a, np.zeros(4), PARAMS)
    with pytest.raises(ValueError, match=r"strike_axes_base must have shape \(2, 3\)"):
        ik.solve(p, a[:1], np.zeros(4), PARAMS)
    with pytest.raises(ValueError, match="q_seed must have shape"):
        ik.solve(p, a, np.zeros(3), PARAMS)
    with pytest.raises(ValueError, match="axes non-zero"):
        ik.solve(p, np.zeros((2, 3)), np.zeros(4), PARAMS)
    with pytest.raises(ValueError, match=r"joint_offsets must have shape \(4,\)"):
        HammerIK(robot, np.zeros(3))


TELESCOPIC = """<?xml version="1.0"?>
<robot name="telescopic">
  <link name="root"/><link name="slew"/><link name="jib"/><link name="stick"/><link name="breaker"/><link name="point"/>
  <joint name="turn" type="revolute">
    <parent link="root"/><child link="slew"/>
    <origin xyz="0.2 -0.1 0.5" rpy="0 0 0.3"/><axis xyz="0 0 1"/>
    <limit lower="-1.5" upper="1.5" effort="1" velocity="1"/>
  </joint>
  <joint name="lift" type="revolute">
    <parent link="slew"/><child link="jib"/>
    <origin xyz="0.4 0 0.3" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-0.3" upper="1.2" effort="1" velocity="1"/>
  </joint>
  <joint name="extend" type="prismatic">
    <parent link="jib"/><child link="stick"/>
    <origin xyz="1.2 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="0" upper="1.0" effort="1" velocity="1"/>
  </joint>
  <joint name="tilt" type="revolute">
    <parent link="stick"/><child link="breaker"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.5" upper="2.5" effort="1" velocity="1"/>
  </joint>
  <joint name="point_joint" type="fixed">
    <parent link="breaker"/><child link="point"/><origin xyz="0.1 0 -0.6" rpy="0 0 0"/>
  </joint>
</robot>
"""


def test_another_machine(tmp_path: Path) -> None:
    """Nothing about the excavator is built in: a telescopic machine with a rotated swing frame and an offset
    chisel round-trips too."""
    path = tmp_path / "telescopic.urdf"
    path.write_text(TELESCOPIC)
    robot = Robot.from_urdf(path, ("turn", "lift", "extend", "tilt"), tip_frame="point", base_frame="root")
    dq = np.array([0.01, -0.02, 0.03, 0.02])
    lo, hi = robot.joint_limits.T
    q_true = np.random.default_rng(4).uniform(lo + 0.05, hi - 0.05, (8, 4)) - dq
    p, a = _tip_and_axis(robot, q_true, dq)
    sol = HammerIK(robot, dq).solve(p, a, np.zeros(4), PARAMS)
    assert sol.reachable.all()
    p_got, a_got = _tip_and_axis(robot, sol.q, dq)
    np.testing.assert_array_less(np.linalg.norm(p_got - p, axis=1), 1e-3)
    np.testing.assert_array_less(_angle(a_got, a), 5e-3)
    with pytest.raises(ValueError, match="in that order"):
        HammerIK(Robot.from_urdf(path, ("lift", "turn", "extend", "tilt"), "point", "root"), np.zeros(4))
