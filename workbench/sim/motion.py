"""Scripted hammer motions: parked at home, sweeping over the grate, and reach-strike-return cycles.

Waypoints are chisel-tip positions solved to joint angles with a small numerical IK (the hammer kept close to
vertical, as an operator would hold it), then interpolated smoothly in joint space at the frame rate.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from pipeline.robot import Robot

FRAME_PERIOD_S = 0.1  # sources deliver 10 Hz, the paper's target rate


def chisel_axis_world(T_links: dict[str, np.ndarray], robot: Robot) -> np.ndarray:
    """(3,) unit vector from the chisel link's origin (the hammer joint) to the chisel tip: the direction the chisel
    strikes."""
    d = T_links[robot.link_names[robot.tip_index]][:3, 3] - T_links[robot.link_names[robot.chisel_index]][:3, 3]
    return d / np.linalg.norm(d)


def solve_tip_ik(robot: Robot, p_tip_base: np.ndarray, q_seed: np.ndarray) -> np.ndarray:
    """(4,) joint angles within limits putting the chisel tip at `p_tip_base` with the chisel pointing down."""
    limits = robot.joint_limits

    def residual(q: np.ndarray) -> np.ndarray:
        T = robot.link_poses(q)
        down = chisel_axis_world(T, robot) - np.array([0.0, 0.0, -1.0])
        return np.concatenate([T[robot.link_names[robot.tip_index]][:3, 3] - p_tip_base, 0.3 * down])

    q0 = np.clip(q_seed, limits[:, 0] + 1e-6, limits[:, 1] - 1e-6)
    sol = least_squares(residual, q0, bounds=(limits[:, 0], limits[:, 1]), xtol=1e-10, ftol=1e-10)
    return sol.x


def _smoothstep(s: np.ndarray) -> np.ndarray:
    return s * s * (3.0 - 2.0 * s)


def interpolate(waypoints: np.ndarray, frames_per_leg: np.ndarray, n_frames: int) -> np.ndarray:
    """(n_frames, 4) joint angles moving through `waypoints` (W, 4), leg i taking frames_per_leg[i] frames.

    Ease in and out on each leg (no velocity jumps at waypoints); the path repeats if n_frames is longer.
    """
    legs = []
    for a, b, n in zip(waypoints[:-1], waypoints[1:], frames_per_leg, strict=True):
        s = _smoothstep(np.arange(n) / n)[:, None]
        legs.append(a + s * (b - a))
    cycle = np.concatenate(legs)
    return cycle[np.arange(n_frames) % len(cycle)]


def parked(home_q: np.ndarray, n_frames: int) -> np.ndarray:
    return np.repeat(home_q[None], n_frames, axis=0)


def sweep(
    robot: Robot, home_q: np.ndarray, grate_centre_top: np.ndarray, grate_size_m: float, n_frames: int
) -> np.ndarray:
    """Back-and-forth passes at 0.6 m over the grate, occluding it from both cameras in turn."""
    h = 0.4 * grate_size_m
    c = grate_centre_top + np.array([0.0, 0.0, 0.6])
    corners = [c + np.array([dx, dy, 0.0]) for dx, dy in ((-h, -h), (-h, h), (0.0, h), (0.0, -h), (h, -h), (h, h))]
    q = home_q
    waypoints = [home_q]
    for p in corners:
        q = solve_tip_ik(robot, p, q)
        waypoints.append(q)
    waypoints.append(home_q)
    return interpolate(np.array(waypoints), np.full(len(waypoints) - 1, 12), n_frames)


def strike_cycle(robot: Robot, home_q: np.ndarray, targets_base: np.ndarray, n_frames: int) -> np.ndarray:
    """For each target (K, 3): from home to 0.35 m above it, down onto it, a short hold, back up, home."""
    waypoints, legs = [home_q], []
    for p in targets_base:
        above = solve_tip_ik(robot, p + np.array([0.0, 0.0, 0.35]), waypoints[-1])
        contact = solve_tip_ik(robot, p, above)
        waypoints += [above, contact, contact, above, home_q]
        legs += [12, 6, 4, 6, 12]
    if not legs:
        return parked(home_q, n_frames)
    return interpolate(np.array(waypoints), np.array(legs), n_frames)
