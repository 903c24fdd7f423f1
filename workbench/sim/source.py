"""The simulator as a frame source: a scenario and a seed in, RGB-D frames with exact ground truth out."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.config import MachineDescription
from pipeline.frames import CameraFrame, CameraTruth, Frame, FrameTruth
from pipeline.geometry import invert, make_T, transform_points
from pipeline.rig import Rig, load_rig
from pipeline.robot import Robot
from workbench.sim.motion import FRAME_PERIOD_S, parked, strike_cycle, sweep
from workbench.sim.physics import SettledRock, settle_rocks
from workbench.sim.render import Lighting, Renderer, SimCamera
from workbench.sim.rocks import check_rock_family, rock_maker
from workbench.sim.scenarios import Scenario, parse_scenario
from workbench.sim.scene import SceneMesh, SurfaceKind
from workbench.sim.world import floor_mesh, floor_z_base, grate_meshes

DEFAULT_RIG = Path(__file__).parent / "assets" / "rigs" / "lab.yaml"
ENCODER_NOISE_RAD = 0.001  # ~0.06 deg, a 12-bit absolute encoder
ROBOT_ALBEDO = (0.85, 0.55, 0.08)  # the machine's yellow paint
CYLINDER_ALBEDO = (0.55, 0.55, 0.58)
HOSE_ALBEDO = (0.06, 0.06, 0.06)
HOSE_RADIUS_M = 0.012
HOSE_GAP_M = 0.005


@cache
def default_rig() -> Rig:
    """The simulated lab's rig (workbench/sim/assets/rigs/lab.yaml): what every command defaults to."""
    return load_rig(DEFAULT_RIG)


@dataclass(frozen=True, eq=False)
class RigTruth:
    """The real rig of a scene, and what the source reports to the pipeline about it."""

    T_base_aux: np.ndarray  # (4, 4) true aux frame in base
    dq: np.ndarray  # (4,) true joint zero offsets
    T_aux_cams_true: dict[str, np.ndarray]
    T_aux_cams_reported: dict[str, np.ndarray]


def make_rig_truth(rig: Rig, perturbed: bool, rng: np.random.Generator) -> RigTruth:
    """Camera poses are the rig's (`T_base_aux @ T_aux_cam`); with `perturbed` the reported values carry realistic
    errors.

    The aux frame is anchored to the fixed (first) camera: its reported pose in aux is set "by inspection", so an
    error in it moves the true aux frame (translation only, the paper assumes the inspected rotation is right).
    """
    names = rig.camera_names
    T_base_cams = {c.name: rig.T_base_aux @ c.T_aux_cam for c in rig.cameras}
    T_aux_fixed_reported = invert(rig.T_base_aux) @ T_base_cams[names[0]]
    dq = np.zeros(4)
    if perturbed:
        T_aux_fixed_reported = T_aux_fixed_reported.copy()
        T_aux_fixed_reported[:3, 3] += rng.uniform(-0.04, 0.04, 3)
        dq = np.concatenate([rng.uniform(-0.005, 0.005, 1), rng.uniform(-0.05, 0.05, 3)])
    T_base_aux = T_base_cams[names[0]] @ invert(T_aux_fixed_reported)
    true = {n: invert(T_base_aux) @ T_base_cams[n] for n in names}
    reported = {names[0]: T_aux_fixed_reported}
    for n in names[1:]:
        T_err = np.eye(4)
        if perturbed:
            T_err = make_T(Rotation.from_rotvec(rng.normal(0, np.deg2rad(1.5), 3)).as_matrix(), rng.normal(0, 0.03, 3))
        reported[n] = true[n] @ T_err
    return RigTruth(T_base_aux=T_base_aux, dq=dq, T_aux_cams_true=true, T_aux_cams_reported=reported)


class RobotPoser:
    """The machine's surfaces posed at a configuration: link meshes and hydraulic cylinders (barrel and rod)."""

    def __init__(self, robot: Robot, sections: int = 16) -> None:
        self.robot = robot
        self.link_meshes = {name: m for name, m in robot.link_meshes().items() if len(m[0])}
        # A unit cylinder along z from z=0 to z=1, scaled and aligned per frame between the two pins.
        a = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
        ring = np.stack([np.cos(a), np.sin(a)], axis=1)
        self._unit_vertices = np.concatenate(
            [np.c_[ring, np.zeros(sections)], np.c_[ring, np.ones(sections)], [[0, 0, 0], [0, 0, 1]]]
        )
        i, j = np.arange(sections), (np.arange(sections) + 1) % sections
        n = sections
        self._unit_triangles = np.concatenate(
            [
                np.c_[i, j, i + n],
                np.c_[j, j + n, i + n],
                np.c_[np.full(n, 2 * n), j, i],
                np.c_[np.full(n, 2 * n + 1), i + n, j + n],
            ]
        ).astype(np.int32)

    def _cylinder(self, p0: np.ndarray, p1: np.ndarray, radius: float) -> np.ndarray:
        axis = p1 - p0
        length = float(np.linalg.norm(axis))
        z = axis / length
        helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z], axis=1)
        return (self._unit_vertices * np.array([radius, radius, length])) @ R.T + p0

    def meshes(self, q_model: np.ndarray) -> list[SceneMesh]:
        """Posed robot surfaces for the nominal model at `q_model` (the real machine's configuration)."""
        T = self.robot.link_poses(q_model)
        out = [
            SceneMesh(f"robot/{name}", SurfaceKind.ROBOT, transform_points(T[name], v), f, ROBOT_ALBEDO, 0, 0.2, 0.15)
            for name, (v, f) in self.link_meshes.items()
        ]
        for cyl, (p_barrel, p_rod) in zip(self.robot.cylinders, self.robot.cylinder_pins(q_model), strict=True):
            barrel_end = p_barrel + 0.6 * (p_rod - p_barrel)
            parts = [("barrel", p_barrel, barrel_end, cyl.barrel_radius), ("rod", p_barrel, p_rod, cyl.rod_radius)]
            # Hydraulic hoses feed each cylinder. They are in no machine model, as on the real machine, so the
            # self-filter's padding has something to cover: two hoses, on perpendicular sides of the barrel.
            axis = (p_rod - p_barrel) / np.linalg.norm(p_rod - p_barrel)
            lateral = T[cyl.parent_link][:3, 1]
            for k, direction in enumerate((np.cross(axis, lateral), lateral)):
                offset = (cyl.barrel_radius + HOSE_GAP_M + HOSE_RADIUS_M) * direction / np.linalg.norm(direction)
                parts.append((f"hose_{k}", p_barrel + offset, barrel_end + offset, HOSE_RADIUS_M))
            for part, p0, p1, r in parts:
                albedo = HOSE_ALBEDO if part.startswith("hose") else CYLINDER_ALBEDO
                mesh = SceneMesh(
                    f"robot/{cyl.name}/{part}",
                    SurfaceKind.ROBOT,
                    self._cylinder(p0, p1, r),
                    self._unit_triangles,
                    albedo,
                    0,
                    0.1,
                    0.05,
                )
                out.append(mesh)
        return out


STRIKE_TOLERANCE_M = 0.005  # the chisel tip this close to a rock's top has struck it


class SimSource:
    """Frames of a named scenario on a rig (default: the lab), deterministic for (scenario, seed, rig, rocks); each
    frame is rendered on demand.

    `rock_family` overrides the scenario's (its `:FAMILY` suffix); `rock_meshes`, a folder of STL/OBJ/PLY files,
    replaces the procedural rocks with those meshes (`workbench.sim.rocks.MeshRocks`). In `strike-cycle`, the
    simulated controller reports each rock top it strikes (`strikes`, `take_visited`), as a machine's controller
    reports the poses it visited. `rocks` replaces the seed's settled layout with one given (rocks moved by a
    simulated push, `workbench.sim.pressing.PressingScene.push`); the rest of the scene stays the seed's. Else the
    last `on_end` of the seed's rocks are stood on their ends (`workbench.sim.physics.settle_rocks`).
    """

    def __init__(
        self,
        scenario: str | Scenario,
        n_frames: int,
        seed: int = 0,
        rig: Rig | None = None,
        rock_family: str | None = None,
        rock_meshes: Path | None = None,
        rocks: list[SettledRock] | None = None,
        on_end: int = 0,
    ) -> None:
        self.scenario = parse_scenario(scenario) if isinstance(scenario, str) else scenario
        if rock_family is not None:
            self.scenario = dataclasses.replace(self.scenario, rock_family=check_rock_family(rock_family))
        self.n_frames = n_frames
        self.seed = seed
        self.rig = rig or default_rig()
        if incomplete := [c.name for c in self.rig.cameras if not c.complete]:
            raise ValueError(
                f"rig {self.rig.name}: the simulator needs each camera's size, K and T_aux_cam: {incomplete}"
            )
        prefix = "" if self.rig.path == DEFAULT_RIG.resolve() else f"{self.rig.name}:"
        label = self.scenario.label if rock_meshes is None else f"{self.scenario.name}:meshes={Path(rock_meshes).name}"
        layout = ":moved" if rocks is not None else f":on-end-{on_end}" if on_end else ""
        self.name = f"sim:{prefix}{label}:seed{seed}{layout}"
        self.machine: MachineDescription = self.rig.machine_description()
        self.robot = Robot.from_machine(self.machine)
        rng = np.random.default_rng(seed)
        self.rig_truth = make_rig_truth(self.rig, self.scenario.perturbed, rng)
        floor_z = floor_z_base(self.rig)
        make = rock_maker(self.scenario.rock_family, rock_meshes)
        self.rocks = (
            settle_rocks(self.scenario.n_rocks, seed, self.rig.grate, floor_z, make, on_end) if rocks is None else rocks
        )
        static = [floor_mesh(self.rig), *grate_meshes(self.rig.grate, floor_z), *(r.scene_mesh() for r in self.rocks)]
        self.cameras = [
            SimCamera(c.name, c.K, c.width_px, c.height_px, self.rig.T_base_aux @ c.T_aux_cam, c.stereo_baseline_m)
            for c in self.rig.cameras
        ]
        self.renderer = Renderer(self.cameras, static, Lighting.random(rng))
        self.poser = RobotPoser(self.robot)
        self.q_true = self._trajectory()
        # frame index -> the point the chisel tip reached at that frame (base frame), at the first frame on it.
        self.strikes: dict[int, np.ndarray] = self._strikes() if self.scenario.motion == "strike-cycle" else {}
        self._visited_upto = -1
        self._encoder_noise = rng.normal(0.0, ENCODER_NOISE_RAD, self.q_true.shape)
        self._render_seed = int(rng.integers(2**31))
        self._rock_truth = tuple(r.truth() for r in self.rocks)

    def _trajectory(self) -> np.ndarray:
        home_q = np.asarray(self.machine.home_q, dtype=np.float64)
        if self.scenario.motion == "sweep":
            centre_top = np.asarray(self.rig.grate.T_base_grizzly, np.float64)[:3, 3]
            return sweep(self.robot, home_q, centre_top, self.rig.grate.size_m, self.n_frames)
        if self.scenario.motion == "strike-cycle":
            return strike_cycle(self.robot, home_q, self._rock_tops(), self.n_frames)
        return parked(home_q, self.n_frames)

    def _rock_tops(self) -> np.ndarray:
        """(K, 3) each rock's highest vertex in the base frame: what the strike cycle aims at."""
        return np.array([v[np.argmax(v[:, 2])] for v in (r.vertices_base() for r in self.rocks)]).reshape(-1, 3)

    def _strikes(self) -> dict[int, np.ndarray]:
        tops, tip = self._rock_tops(), self.robot.link_names[self.robot.tip_index]
        strikes, touching = {}, False
        for index, q in enumerate(self.q_true):
            distances = np.linalg.norm(tops - self.robot.link_poses(q)[tip][:3, 3], axis=1)
            on_a_rock = len(tops) > 0 and distances.min() < STRIKE_TOLERANCE_M
            if on_a_rock and not touching:
                strikes[index] = tops[int(np.argmin(distances))].copy()
            touching = on_a_rock
        return strikes

    def take_visited(self, frame: Frame) -> list[np.ndarray]:
        """The points struck at frames up to `frame` not handed over yet (base frame), oldest first; a frame seen
        again (the source iterated anew) hands its strikes over again."""
        if frame.index <= self._visited_upto:
            self._visited_upto = frame.index - 1
        out = [p for i, p in sorted(self.strikes.items()) if self._visited_upto < i <= frame.index]
        self._visited_upto = frame.index
        return out

    def __len__(self) -> int:
        return self.n_frames

    def __iter__(self) -> Iterator[Frame]:
        for index in range(self.n_frames):
            yield self.frame(index)

    def frame(self, index: int) -> Frame:
        """Render frame `index` (independent of the others: same index, same frame)."""
        q_true = self.q_true[index]
        stamp = index * FRAME_PERIOD_S
        rng = np.random.default_rng([self._render_seed, index])
        renders = self.renderer.render(self.poser.meshes(q_true), rng, pose_key=q_true.tobytes())
        cameras, truths = [], []
        for cam, r in zip(self.cameras, renders, strict=True):
            cameras.append(
                CameraFrame(
                    cam.name, r.rgb, r.depth_m, cam.K.copy(), self.rig_truth.T_aux_cams_reported[cam.name], stamp
                )
            )
            truths.append(
                CameraTruth(
                    r.robot_mask,
                    r.rock_ids,
                    r.depth_ideal_m,
                    r.depth_robot_free_m,
                    self.rig_truth.T_aux_cams_true[cam.name],
                )
            )
        truth = FrameTruth(
            cameras=tuple(truths),
            q_true=q_true.copy(),
            dq_true=self.rig_truth.dq.copy(),
            T_base_aux=self.rig_truth.T_base_aux.copy(),
            T_base_grizzly=np.array(self.rig.grate.T_base_grizzly, np.float64),
            rocks=self._rock_truth,
        )
        q_measured = q_true - self.rig_truth.dq + self._encoder_noise[index]
        return Frame(index=index, stamp=stamp, cameras=tuple(cameras), q=q_measured, truth=truth)
