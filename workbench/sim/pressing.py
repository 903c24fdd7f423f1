"""Pressing trials in MuJoCo: the chisel driven along its axis into a settled rock layout with a constant force,
alone or with the hammer's blows on top of it.

The scene is the one `workbench.sim.physics` settled: the rocks as free bodies colliding as the convex hulls of
their meshes (same density and friction), the grate as its boxes, the floor. The hammer is reduced to what touches
the rocks: the chisel's point (a cone), its shank and the bottom of the hammer body, the sizes the machine
description gives (`ChiselShape`; the excavator's are its hammer mesh's).

The chisel keeps the orientation the reaching controller gave it (the 4-DOF arm holds its pitch) and translates on
three slide joints in its own frame: one along its axis, two across it. Along the axis the boom's actuator pushes
with a constant force; against motion in any direction the arm resists viscously, with the damping that makes the
unloaded chisel advance at `free_speed_m_s` (a hydraulic actuator on a constant current moves at about constant
speed until it stalls, then pushes with its full force). Across the axis a stiff spring holds the chisel on its
start line (`lateral_stiffness_n_m`, default 1e6 N/m: 2 mm under the full force): only the boom is driven, the
arm's other joints hold their positions, so the tip cannot wander across its axis; what moves is the rock. At 0 the
chisel is free across its axis and slides off any face inclined to it by more than the friction angle (the upper
bound on slip; `workbench eval pressing --press.lateral-stiffness-n-m 0`). Gravity on the chisel is compensated: the
force is the net push.

The percussive load (`load="percussive"`) adds the hammer's blows (`HammerPercussion`, from the machine description):
at its blow rate, while the chisel touches something (a breaker does not fire blank), the piston's momentum 2 E / v
is given to the chisel along its axis as a force over one time step. The rock feels it through the contact, spread
over the contact's time constant: a rigid-body stand-in for the stress wave that carries the blow.

The physical parameters a reviewer checks are fields here: the rocks' mass from their hulls' volume at
`rock_density_kg_m3`, rock-rock and rock-steel friction, the chisel's friction, and the contact's softness
(`contact_timeconst_s`). Contact friction between the chisel and anything is `friction` (the chisel's geoms have the
highest priority, so MuJoCo uses theirs); the grate's bars have priority over the rocks, so rock on steel slides at
`steel_friction`, rock on rock at `rock_friction`. Friction uses MuJoCo's elliptic (Coulomb)
cone with a frictional impedance ten times the normal one: with MuJoCo's defaults (pyramidal cone, ratio 1) the
soft friction constraint lets rocks creep on the bars, up to 2 cm in 5 s with no chisel at all, and under the
chisel's load much more; with these settings an untouched layout stays within about 1 mm over a trial.
Deterministic: no randomness here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.config import ChiselShape, HammerPercussion
from pipeline.geometry import make_T
from pipeline.rig import GrateSpec
from workbench.sim.physics import (
    REST_HOLD_S,
    REST_SPEED_M_S,
    REST_SPIN_RAD_S,
    SettledRock,
    floor_geom,
    mjcf_floats,
    rocks_and_grate_mjcf,
)
from workbench.sim.rocks import collision_hull


@dataclass(frozen=True)
class PressingParams:
    """The pressing trial's physics; every field is recorded with the evaluation's results."""

    force_n: float = 2000.0
    """Constant force along the chisel axis, into the rock [N] (the paper presses through the boom actuator)."""
    load: Literal["constant", "percussive"] = "constant"
    """"constant": the force alone (the paper's pressing); "percussive": the hammer's blows on top of it (the
    machine's `percussion`)."""
    friction: float = 0.5
    """Sliding friction coefficient of the chisel against rock and steel (dry rock on steel: about 0.4-0.6)."""
    rock_friction: float = 0.8
    """Sliding friction of rock on rock: Byerlee's law (Byerlee 1978, Pure Appl. Geophys. 116) gives 0.85 for most
    rocks under normal stresses below 200 MPa."""
    steel_friction: float = 0.6
    """Sliding friction of rock on the grate's steel bars."""
    rock_density_kg_m3: float = 2700.0
    """The rocks' density: their mass is their hull's volume times this (granite and most hard-rock ores: 2,600-2,800
    kg/m^3)."""
    duration_s: float = 5.0
    """How long the force is applied [s]."""
    hammer_s: float = 2.0
    """In the percussive load, how long the hammer strikes after the push [s]: an operator presses the chisel onto the
    rock first and fires once it holds, so contact is judged on the push and the hold through the blows."""
    standoff_m: float = 0.10
    """The chisel tip starts this far back from the (reached) pose along the chisel axis."""
    free_speed_m_s: float = 0.2
    """Speed of the unloaded chisel under the force: sets the arm's viscous resistance, force / free speed."""
    lateral_stiffness_n_m: float = 1.0e6
    """Spring holding the chisel on its start line across its axis [N/m]: the arm's joints other than the boom hold
    their positions, so the tip yields only by the structure's compliance (2 mm under the full force); 0: free."""
    timestep_s: float = 0.002
    """MuJoCo time step [s] (the settling simulation's)."""
    record_every_s: float = 0.01
    """Trace sampling period [s]."""
    cone: Literal["elliptic", "pyramidal"] = "elliptic"
    """MuJoCo's friction cone: "elliptic" (the Coulomb cone) or "pyramidal" (its approximation, MuJoCo's default,
    whose edges share one budget between sliding, torsional and rolling friction)."""
    impratio: float = 10.0
    """MuJoCo's ratio of frictional to normal constraint impedance. At 1 (MuJoCo's default) the soft friction
    constraint lets rocks loaded with several times their weight creep on the bars; MuJoCo advises > 1 with elliptic
    cones for friction that holds."""
    noslip_iterations: int = 0
    """MuJoCo's no-slip solver passes (0: off), another cure for creep (slower)."""
    contact_timeconst_s: float = 0.02
    """MuJoCo's contact time constant (solref[0]) for every contact: smaller is stiffer (>= 2 time steps)."""
    push_speed_m_s: float = 0.1
    """A push (`PressingScene.push`): the chisel's point moves along the push at this speed, then lifts [m/s]."""
    push_lift_m: float = 0.3
    """After the stroke the point lifts this far before the rocks are left to come to rest [m]."""
    push_settle_s: float = 3.0
    """The longest the rocks are left after the lift to come to rest [s]."""

    def __post_init__(self) -> None:
        if self.load not in ("constant", "percussive"):
            raise ValueError(f"PressingParams.load: expected 'constant' or 'percussive', got {self.load!r}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise ValueError(f"PressingParams.cone: expected 'elliptic' or 'pyramidal', got {self.cone!r}")
        positive = ("force_n", "free_speed_m_s", "duration_s", "timestep_s", "record_every_s", "impratio")
        positive += ("push_speed_m_s", "push_lift_m", "push_settle_s")
        for name in (*positive, "hammer_s", "rock_density_kg_m3"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PressingParams.{name}: expected > 0, got {getattr(self, name)}")
        for name in ("friction", "rock_friction", "steel_friction", "lateral_stiffness_n_m", "standoff_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"PressingParams.{name}: expected >= 0, got {getattr(self, name)}")
        if self.noslip_iterations < 0:
            raise ValueError(f"PressingParams.noslip_iterations: expected >= 0, got {self.noslip_iterations}")
        if self.contact_timeconst_s < 2 * self.timestep_s:
            raise ValueError(
                f"PressingParams.contact_timeconst_s: expected >= 2 time steps ({2 * self.timestep_s}), "
                f"got {self.contact_timeconst_s}"
            )


@dataclass(frozen=True, eq=False)
class PressTrace:
    """What one trial recorded, sampled every `record_every_s` (sample 0 is the start, before any step)."""

    t: np.ndarray  # (T,) [s]
    tip_base: np.ndarray  # (T, 3) chisel tip position, base frame
    target_contact: np.ndarray  # (T,) bool: a chisel geom touches the target rock
    other_contact: np.ndarray  # (T,) bool: a chisel geom touches another rock, the grate or the floor
    target_displacement_m: np.ndarray  # (T,) distance of the target rock's centre from where it started
    start_penetration_m: float  # deepest chisel overlap with anything at the start (0: clear)
    blows: int = 0  # hammer blows delivered (the percussive load)


def _point_mesh(chisel: ChiselShape, segments: int = 16) -> np.ndarray:
    """(2 * segments, 3) the chisel point: two rings, the tip's and the shank's, the point's length apart."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    low = np.c_[chisel.point_tip_radius_m * ring, np.zeros(segments)]
    high = np.c_[chisel.shank_radius_m * ring, np.full(segments, chisel.point_length_m)]
    return np.concatenate([low, high])


def pressing_mjcf(
    rocks: list[SettledRock], params: PressingParams, grate: GrateSpec, chisel: ChiselShape, floor_z_base: float = 0.0
) -> str:
    """The MJCF of the scene: floor, grate boxes, the rocks as free bodies and the machine's chisel on its slide
    joints."""
    hulls = [collision_hull(r.vertices_rock) for r in rocks]
    assets, boxes, bodies = rocks_and_grate_mjcf(
        hulls, grate, floor_z_base, params.rock_density_kg_m3, params.rock_friction, params.steel_friction
    )
    damping = params.force_n / params.free_speed_m_s
    chisel_friction = f"{params.friction} 0.005 0.0001"
    slide = f'type="slide" damping="{damping:.9g}"'
    lateral = f'{slide} stiffness="{params.lateral_stiffness_n_m:.9g}"'
    return f"""<mujoco model="pressing">
  <option timestep="{params.timestep_s}" integrator="implicitfast" cone="{params.cone}" impratio="{params.impratio}"
          noslip_iterations="{params.noslip_iterations}"/>
  <default><geom condim="6" solref="{params.contact_timeconst_s} 1"/></default>
  <asset>
{assets}
    <mesh name="point" vertex="{mjcf_floats(_point_mesh(chisel))}"/>
  </asset>
  <worldbody>
    {floor_geom(floor_z_base)}
{boxes}
{bodies}
    <body name="chisel" gravcomp="1">
      <inertial pos="0 0 0" mass="{chisel.mass_kg}" diaginertia="1 1 1"/>
      <joint name="chisel_x" axis="1 0 0" {lateral}/>
      <joint name="chisel_y" axis="0 1 0" {lateral}/>
      <joint name="chisel_axial" axis="0 0 1" {slide}/>
      <geom name="chisel_point" type="mesh" mesh="point" condim="3" priority="2" friction="{chisel_friction}"/>
      <geom name="chisel_shank" type="cylinder" fromto="0 0 {chisel.point_length_m} 0 0 {chisel.shank_top_m}"
            size="{chisel.shank_radius_m}" condim="3" priority="2" friction="{chisel_friction}"/>
      <geom name="chisel_body" type="cylinder" fromto="0 0 {chisel.body_bottom_m} 0 0 {chisel.body_top_m}"
            size="{chisel.body_radius_m}" condim="3" priority="2" friction="{chisel_friction}"/>
    </body>
  </worldbody>
</mujoco>"""


def chisel_frame(strike_axis_base: np.ndarray) -> np.ndarray:
    """(3, 3) the chisel's orientation for a strike axis: z = -axis (from the tip up into the hammer)."""
    z = -np.asarray(strike_axis_base, np.float64) / np.linalg.norm(strike_axis_base)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


class PressingScene:
    """One rock layout on a grate, built once; `press` runs a trial of `chisel` from the settled layout (the rocks
    reset every time)."""

    def __init__(
        self,
        rocks: list[SettledRock],
        grate: GrateSpec,
        chisel: ChiselShape,
        params: PressingParams | None = None,
        floor_z_base: float = 0.0,
        percussion: HammerPercussion | None = None,
    ) -> None:
        self.params = params or PressingParams()
        if self.params.load == "percussive" and percussion is None:
            raise ValueError("PressingScene: the percussive load needs the hammer's percussion (blow rate, energy)")
        self.percussion = percussion
        self.rocks = list(rocks)
        mjcf = pressing_mjcf(self.rocks, self.params, grate, chisel, floor_z_base)
        self.model = mujoco.MjModel.from_xml_string(mjcf)
        self.data = mujoco.MjData(self.model)
        self._chisel = self.model.body("chisel").id
        self._axial_dof = int(self.model.jnt_dofadr[self.model.joint("chisel_axial").id])
        self._slides = [self.model.joint(f"chisel_{a}").id for a in ("x", "y", "axial")]
        self._chisel_geoms = {self.model.geom(n).id for n in ("chisel_point", "chisel_shank", "chisel_body")}
        self._rock_geoms = [self.model.geom(f"rock{i}").id for i in range(len(self.rocks))]
        self._rock_bodies = [self.model.body(f"rock{i}").id for i in range(len(self.rocks))]
        self._rock_qpos = [int(self.model.jnt_qposadr[self.model.joint(f"rock{i}").id]) for i in range(len(self.rocks))]

    def _reset(self, tip_base: np.ndarray, R_base_chisel: np.ndarray) -> None:
        self.model.body_pos[self._chisel] = tip_base
        self.model.body_quat[self._chisel] = Rotation.from_matrix(R_base_chisel).as_quat(scalar_first=True)
        mujoco.mj_resetData(self.model, self.data)
        for adr, rock in zip(self._rock_qpos, self.rocks, strict=True):
            T = rock.T_base_rock
            self.data.qpos[adr : adr + 3] = T[:3, 3]
            self.data.qpos[adr + 3 : adr + 7] = Rotation.from_matrix(T[:3, :3]).as_quat(scalar_first=True)
        mujoco.mj_forward(self.model, self.data)

    def _contacts(self, target_geom: int) -> tuple[bool, bool, float]:
        """(chisel touches the target, chisel touches anything else, deepest chisel penetration [m])."""
        target = other = False
        depth = 0.0
        for c in self.data.contact[: self.data.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if g1 in self._chisel_geoms or g2 in self._chisel_geoms:
                if c.dist > 0:  # within the margin only, not touching
                    continue
                if target_geom in (g1, g2):
                    target = True
                else:
                    other = True
                depth = max(depth, -float(c.dist))
        return target, other, depth

    def press(self, tip_start_base: np.ndarray, strike_axis_base: np.ndarray, target: int) -> PressTrace:
        """Push the chisel, tip starting at `tip_start_base`, along `strike_axis_base` for `duration_s` (in the
        percussive load, then `hammer_s` more with the hammer's blows).

        `target` is the index (into the scene's rocks) of the rock the pose was meant for.
        """
        p = self.params
        self._reset(np.asarray(tip_start_base, np.float64), chisel_frame(strike_axis_base))
        target_geom, target_body = self._rock_geoms[target], self._rock_bodies[target]
        start_centre = self.data.xpos[target_body].copy()
        every = max(1, round(p.record_every_s / p.timestep_s))
        blow = self.percussion if p.load == "percussive" else None
        n = round((p.duration_s + (p.hammer_s if blow else 0.0)) / p.timestep_s) // every
        t, tip = np.zeros(n + 1), np.zeros((n + 1, 3))
        on_target, on_other, moved = np.zeros(n + 1, bool), np.zeros(n + 1, bool), np.zeros(n + 1)
        on_target[0], on_other[0], start_depth = self._contacts(target_geom)
        tip[0] = self.data.xpos[self._chisel]
        blows = 0
        for k in range(1, n + 1):
            for _ in range(every):
                force = p.force_n
                # After the push a blow falls due each time t * rate passes an integer; it fires only against
                # something (no geom is -1: every chisel contact counts as "something else").
                now_s, next_s = self.data.time, self.data.time + p.timestep_s
                due = blow is not None and next_s > p.duration_s
                if due and int(next_s * blow.blow_rate_hz) > int(now_s * blow.blow_rate_hz) and self._contacts(-1)[1]:
                    force += blow.impulse_n_s / p.timestep_s
                    blows += 1
                self.data.qfrc_applied[self._axial_dof] = -force  # along -z of the chisel: into the rock
                mujoco.mj_step(self.model, self.data)
            t[k] = self.data.time
            tip[k] = self.data.xpos[self._chisel]
            on_target[k], on_other[k], _ = self._contacts(target_geom)
            moved[k] = np.linalg.norm(self.data.xpos[target_body] - start_centre)
        return PressTrace(t, tip, on_target, on_other, moved, start_depth, blows)

    def push(self, start_base: np.ndarray, direction_base: np.ndarray, travel_m: float) -> list[SettledRock]:
        """Drive a vertical chisel's point from `start_base` along `direction_base` (horizontal) for `travel_m`, lift
        it `push_lift_m`, leave the rocks up to `push_settle_s` to come to rest, and return them where they lie.

        The point follows its path on stiff springs on all three slides (`lateral_stiffness_n_m`, or 1e6 N/m where
        that is 0): the arm moves the point where it is commanded, whatever the rock pushes back with."""
        p = self.params
        up = np.array([0.0, 0.0, 1.0])
        R = chisel_frame(-up)
        self._reset(np.asarray(start_base, np.float64), R)
        stiffness = self.model.jnt_stiffness[self._slides].copy()
        adr = self.model.jnt_qposadr[self._slides]
        direction = np.asarray(direction_base, np.float64) / np.linalg.norm(direction_base)
        stroke_steps = max(1, round(travel_m / p.push_speed_m_s / p.timestep_s))
        lift_steps = max(1, round(p.push_lift_m / p.push_speed_m_s / p.timestep_s))
        path = [travel_m * min(1.0, k / stroke_steps) * direction for k in range(1, stroke_steps + 1)]
        path += [travel_m * direction + p.push_lift_m * k / lift_steps * up for k in range(1, lift_steps + 1)]
        try:
            self.model.jnt_stiffness[self._slides] = p.lateral_stiffness_n_m or 1.0e6
            for offset in path:
                self.model.qpos_spring[adr] = R.T @ offset
                mujoco.mj_step(self.model, self.data)
            still_s = 0.0
            for _ in range(round(p.push_settle_s / p.timestep_s)):
                mujoco.mj_step(self.model, self.data)
                velocities = self.data.cvel[self._rock_bodies].reshape(-1, 6)  # (angular, linear) per rock
                slow = np.linalg.norm(velocities[:, 3:], axis=1).max(initial=0.0) < REST_SPEED_M_S
                slow &= np.linalg.norm(velocities[:, :3], axis=1).max(initial=0.0) < REST_SPIN_RAD_S
                still_s = still_s + p.timestep_s if slow else 0.0
                if still_s >= REST_HOLD_S:
                    break
        finally:
            self.model.jnt_stiffness[self._slides] = stiffness
            self.model.qpos_spring[adr] = 0.0
        return [
            dataclasses.replace(rock, T_base_rock=make_T(self.data.xmat[b].reshape(3, 3), self.data.xpos[b].copy()))
            for rock, b in zip(self.rocks, self._rock_bodies, strict=True)
        ]
