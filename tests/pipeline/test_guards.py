"""The guards (pipeline/guards.py): a site that would leave an output empty is named, and an output that stays empty
is reported once per run of empty frames, by the pipeline's step as by the functions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from support.frames import a_frame_later

from pipeline.config import PipelineParams
from pipeline.frames import CameraFrame
from pipeline.geometry import make_T
from pipeline.guards import EmptyOutputWatch, site_warnings
from pipeline.rig import rig_workspace
from pipeline.runner import Pipeline


@pytest.fixture(scope="module")
def site(rig, robot):
    """The lab's grate, workspace, aux frame, swing frame and cameras (as frames of a source would give them)."""
    grizzly = rig.grate.description()
    T_swing_aux = np.linalg.inv(robot.joint_frame(0, np.zeros(4))) @ rig.T_base_aux
    cameras = [
        CameraFrame(
            name=c.name,
            rgb=np.zeros((c.height_px, c.width_px, 3), np.uint8),
            depth_m=np.zeros((c.height_px, c.width_px), np.float32),
            K=c.K,
            T_aux_cam=c.T_aux_cam,
            stamp=0.0,
        )
        for c in rig.cameras
    ]
    return grizzly, rig_workspace(rig, robot), rig.T_base_aux, T_swing_aux, cameras


@pytest.fixture(scope="module")
def frames(rig):
    from workbench.sim.source import SimSource

    source = SimSource("rocks-2", 5, 0, rig)
    return [source.frame(i) for i in range(5)]


def everywhere(points_base):
    return np.ones(len(points_base), bool)


def test_the_lab_passes(site):
    assert site_warnings(*site, everywhere) == []


def test_a_workspace_without_the_grate_is_named(site):
    grizzly, workspace, *rest = site
    small = dataclasses.replace(workspace, r_min_m=0.0, r_max_m=0.3)
    assert site_warnings(grizzly, small, *rest, everywhere) == [
        "the workspace excludes the whole grate: the robot-free cloud holds none of it"
    ]
    narrow = dataclasses.replace(workspace, theta_min_rad=0.0)
    (warning,) = site_warnings(grizzly, narrow, *rest, everywhere)
    assert warning.startswith("the workspace leaves out part of the grate: it keeps ")


def test_a_camera_that_looks_away_is_named(site):
    *head, cameras = site
    turned = make_T(np.diag([1.0, -1.0, -1.0]), np.zeros(3))  # its optical axis now points up, away from the grate
    away = dataclasses.replace(cameras[1], T_aux_cam=cameras[1].T_aux_cam @ turned)
    warnings = site_warnings(*head, [cameras[0], away], everywhere)
    assert warnings == [f"camera {away.name} sees no part of the grate (check its K and T_aux_cam)"]


def test_a_grate_out_of_reach_is_named(site):
    assert site_warnings(*site, lambda p: np.zeros(len(p), bool)) == [
        "the machine cannot reach the grate: no point of its top is reachable with the chisel down"
    ]
    (warning,) = site_warnings(*site, lambda p: p[:, 1] > 0.5)
    assert warning.startswith("the machine reaches only ") and "of the grate's top" in warning


def test_an_empty_output_is_said_once_per_run_and_when_it_recovers():
    watch = EmptyOutputWatch(frames=3)
    said = [watch.update(i, {"rocks cloud": n}) for i, n in enumerate([5, 0, 0, 0, 0, 0, 7, 0, 0])]
    assert said == [
        [],
        [],
        [],
        ["the rocks cloud has been empty for 3 frames (since frame 1)"],
        [],
        [],
        ["the rocks cloud has points again after 5 empty frames"],
        [],
        [],
    ]


def test_the_step_says_what_the_guards_found(new_pipeline, rig, robot, frames):
    pipeline: Pipeline = new_pipeline()
    params = PipelineParams(workspace=dataclasses.replace(rig_workspace(rig, robot), r_min_m=0.0, r_max_m=0.3))
    warnings = [pipeline.step(f, params).warnings for f in frames]
    assert "the workspace excludes the whole grate: the robot-free cloud holds none of it" in warnings[0]
    assert all("workspace" not in w for later in warnings[1:] for w in later)  # said once, not every frame
    assert "the robot-free cloud has been empty for 5 frames (since frame 0)" in warnings[4]
    later = a_frame_later(frames[-1])
    fixed = pipeline.step(later, PipelineParams()).warnings
    assert fixed[0] == "the site's checks pass again: the workspace, the cameras and the reach"
