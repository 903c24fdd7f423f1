"""The simulated sites as rig files: where their machine stands, their grate, aux frame and cameras, written once by
`python -m workbench.sim.rigs` into workbench/sim/assets/rigs/ (the files the workbench reads; do not edit them).

A site is laid out as an engineer would survey it: the grate's top centre in the machine's base frame, each camera's
eye and the point it looks at. The aux frame is set at the grate's top centre, as the paper's is "by inspection"; a
camera given no ROI gets the image of the grate and of what is piled on it (`pipeline.rig.grate_roi`).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from pipeline.geometry import intrinsics_from_fov, invert, look_at, make_T
from pipeline.rig import GrateSpec, grate_roi
from workbench.files import write_bytes_atomic

RIGS_DIR = Path(__file__).parent / "assets" / "rigs"


@dataclass(frozen=True)
class SiteCamera:
    name: str
    eye_base: tuple[float, float, float]
    target_base: tuple[float, float, float]
    width_px: int = 960  # ZED X at SVGA
    height_px: int = 600
    hfov_deg: float = 92.0  # rectified
    stereo_baseline_m: float = 0.12
    roi: tuple[int, int, int, int] | None = None  # None: from the grate's image


@dataclass(frozen=True)
class SiteLayout:
    name: str
    machine: str  # relative to the rigs folder
    grate_centre_top_base: tuple[float, float, float]
    grate_size_m: float
    grate_bar_width_m: float
    grate_bar_height_m: float
    grate_opening_m: float
    cameras: tuple[SiteCamera, ...]
    grizzly_model: str | None = None  # relative to the rigs folder
    workspace: dict | None = None  # None: derived by the workbench from the machine and the site
    T_world_base: np.ndarray = field(default_factory=lambda: np.eye(4))


# The paper's scaled setup: the mini-excavator at the floor's origin, a 1.5 m grate 2 m in front of it, two ZED X on
# the roof 2.9 m up, one on each side of the machine. Its ROIs and workspace are the ones every figure so far was
# measured with.
LAB = SiteLayout(
    name="lab",
    machine="../excavator/machine.yaml",
    grate_centre_top_base=(2.0, 0.0, 0.40),
    grate_size_m=1.5,
    grate_bar_width_m=0.03,
    grate_bar_height_m=0.08,
    grate_opening_m=0.12,  # smaller than the smallest rock (0.15 m)
    cameras=(
        SiteCamera("left", (1.7, 1.0, 2.9), (2.0, 0.0, 0.40), roi=(250, 96, 680, 520)),
        SiteCamera("right", (1.7, -1.0, 2.9), (2.0, 0.0, 0.40), roi=(280, 96, 712, 520)),
    ),
    grizzly_model="../grizzly_model.npz",
    workspace={
        "r_min_m": 0.9,  # inside it: the cab and tracks
        "r_max_m": 3.3,  # the chisel's reach
        "theta_min_rad": -1.0,
        "theta_max_rad": 1.0,
        "floor_normal": [0.0, 0.0, 1.0],
        "floor_offset_m": -0.36,  # the excavator's swing frame is 0.36 m above the floor
        "z_min_m": 0.05,
        "roof_normal": [0.0, 0.0, 1.0],
        "roof_offset_m": 2.4,  # the roof cameras are 2.9 m above the floor
    },
)


# A second site, unlike the lab in every number: the pedestal breaker on its 1.4 m column beside a smaller, raised
# 1.2 m grate with heavier bars, watched by two cameras on posts beyond the grate's far corners, at another
# resolution and field of view, aimed between the grate and the machine so that they see the boom's foot pin too
# (the keypoint calibration's first step clicks it). Its ROIs and workspace are derived (`pipeline.rig.grate_roi`,
# `derived_workspace`).
PEDESTAL = SiteLayout(
    name="pedestal",
    machine="../pedestal/machine.yaml",
    grate_centre_top_base=(2.4, 0.0, 0.50),
    grate_size_m=1.2,
    grate_bar_width_m=0.04,
    grate_bar_height_m=0.10,
    grate_opening_m=0.11,
    cameras=(
        SiteCamera("cam_a", (3.8, 1.8, 3.6), (1.8, 0.0, 0.80), width_px=1024, height_px=576, hfov_deg=84.0),
        SiteCamera("cam_b", (3.8, -1.8, 3.6), (1.8, 0.0, 0.80), width_px=1024, height_px=576, hfov_deg=84.0),
    ),
    grizzly_model="../pedestal_grizzly_model.npz",
)


def _clean(a) -> list:
    """Rounded so that the file carries no float noise such as 0.30000000000000004."""
    return np.round(np.asarray(a, dtype=np.float64), 9).tolist()


def _exact(a) -> list:
    """As computed: the cameras' poses and intrinsics are the simulator's to the last bit, as they were before the
    rig files held them."""
    return np.asarray(a, dtype=np.float64).tolist()


def rig_dict(site: SiteLayout) -> dict:
    """The site as a rig file's content."""
    T_base_grizzly = make_T(np.eye(3), np.asarray(site.grate_centre_top_base, np.float64))
    T_base_aux = T_base_grizzly.copy()
    grate_spec = GrateSpec(
        T_base_grizzly, site.grate_size_m, site.grate_bar_width_m, site.grate_bar_height_m, site.grate_opening_m
    )
    cameras = []
    for cam in site.cameras:
        K = intrinsics_from_fov(cam.width_px, cam.height_px, np.deg2rad(cam.hfov_deg))
        T_base_cam = look_at(np.asarray(cam.eye_base, float), np.asarray(cam.target_base, float))
        roi = list(cam.roi or grate_roi(grate_spec, K, invert(T_base_cam), cam.width_px, cam.height_px))
        cameras.append(
            {
                "name": cam.name,
                "width_px": cam.width_px,
                "height_px": cam.height_px,
                "K": _exact(K),
                "T_aux_cam": _exact(invert(T_base_aux) @ T_base_cam),
                "stereo_baseline_m": cam.stereo_baseline_m,
                "roi": roi,
            }
        )
    grate = {
        "T_base_grizzly": _clean(T_base_grizzly),
        "size_m": site.grate_size_m,
        "bar_width_m": site.grate_bar_width_m,
        "bar_height_m": site.grate_bar_height_m,
        "opening_m": site.grate_opening_m,
    }
    if site.grizzly_model is not None:
        grate["model"] = site.grizzly_model
    out = {
        "name": site.name,
        "machine": site.machine,
        "T_world_base": _clean(site.T_world_base),
        "T_base_aux": _clean(T_base_aux),
        "grate": grate,
        "cameras": cameras,
    }
    if site.workspace is not None:
        out["workspace"] = site.workspace
    return out


def rig_text(site: SiteLayout) -> str:
    header = (
        f"# The {site.name} rig, generated by `python -m workbench.sim.rigs` (workbench/sim/rigs.py); do not edit.\n"
    )
    return header + yaml.safe_dump(rig_dict(site), sort_keys=False, default_flow_style=None)


SITES = (LAB, PEDESTAL)


def generate(out_dir: Path = RIGS_DIR) -> list[Path]:
    """Write every simulated site's rig file into `out_dir`."""
    paths = []
    for site in SITES:
        path = Path(out_dir) / f"{site.name}.yaml"
        write_bytes_atomic(path, rig_text(site).encode())
        paths.append(path)
    return paths


if __name__ == "__main__":
    for written in generate(Path(sys.argv[1]) if len(sys.argv) > 1 else RIGS_DIR):
        print(written)
