"""How the workbench builds what the pipeline needs from a rig: the pipeline of its machine, grate and cameras."""

from __future__ import annotations

import logging
from pathlib import Path

from pipeline.config import RobotCalibration
from pipeline.rig import Rig, load_rig, rig_workspace
from pipeline.robot import Robot
from pipeline.runner import Pipeline

log = logging.getLogger("workbench")


def resolve_rig(path: Path | None) -> Rig:
    """The rig file at `path`, or the simulated lab's (every command's default)."""
    from workbench.sim.source import default_rig

    return load_rig(path) if path is not None else default_rig()


def make_pipeline(rig: Rig, calibration: RobotCalibration | None = None, image_branch: bool = False) -> Pipeline:
    """The pipeline for a rig: its machine (robot slices read from, or written to, the workbench's cache), its
    calibration (`calibration` in place of the rig's), its grate with its model, its workspace and its cameras' ROIs.
    With `image_branch`, the image branch is a second segmentation source ("img"; its model is loaded at its first
    step from `image_segmentation.model` of the parameters). It is off unless asked for: its worker (inference, masked
    clouds, the img rocks' poses) takes CPU from the pipeline and slows the poses output where the cores are few
    (`workbench bench --image-branch` measures it; docs/experiments/performance.md)."""
    from pipeline.grizzly_model import load_grizzly_model
    from pipeline.image_segmentation import ImageSegmenter
    from workbench.slices_cache import load_or_build_slices

    robot = Robot.from_machine(rig.machine_description())
    calibration = calibration or rig.robot_calibration()
    model = None
    if rig.grate.model is not None and rig.grate.model.exists():
        model = load_grizzly_model(rig.grate.model)
    else:
        log.warning(
            "rig %s: no grizzly model at %s: the rocks cloud keeps the grate (run `workbench grizzly build --rig`)",
            rig.name,
            rig.grate.model,
        )
    segmenters = (ImageSegmenter(),) if image_branch else ()
    return Pipeline(
        robot,
        calibration,
        lambda n: load_or_build_slices(robot, n),
        rig.grate.description(),
        model,
        segmenters,
        workspace=rig_workspace(rig, robot, calibration.joint_offsets),
        rois=rig.rois(),
    )
