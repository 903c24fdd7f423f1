"""The simulated sites' rig files (workbench/sim/rigs.py): committed as generated, and each a site whose cameras
see its whole grate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.geometry import invert, project
from pipeline.rig import load_rig
from workbench.sim import rigs


def test_committed_rig_files_match_the_generator(tmp_path: Path) -> None:
    for written in rigs.generate(tmp_path):
        committed = rigs.RIGS_DIR / written.name
        assert written.read_text() == committed.read_text(), f"{committed} is stale: run python -m workbench.sim.rigs"


@pytest.mark.parametrize("site", rigs.SITES, ids=lambda s: s.name)
def test_every_camera_sees_the_whole_grate_inside_its_roi(site: rigs.SiteLayout) -> None:
    rig = load_rig(rigs.RIGS_DIR / f"{site.name}.yaml")
    corners_base = rig.grate.corners_base()
    for camera in rig.cameras:
        T_cam_base = invert(rig.T_base_aux @ camera.T_aux_cam)
        uv, z = project(camera.K, T_cam_base, corners_base)
        x0, y0, x1, y1 = camera.roi
        assert np.all(z > 0), camera.name
        assert np.all((uv[:, 0] >= x0) & (uv[:, 0] < x1) & (uv[:, 1] >= y0) & (uv[:, 1] < y1)), camera.name


def test_the_sites_differ_in_machine_grate_and_cameras() -> None:
    lab, pedestal = (load_rig(rigs.RIGS_DIR / f"{s.name}.yaml") for s in rigs.SITES)
    assert lab.machine != pedestal.machine
    assert lab.grate.size_m != pedestal.grate.size_m and lab.grate.opening_m != pedestal.grate.opening_m
    assert not np.allclose(lab.grate.T_base_grizzly, pedestal.grate.T_base_grizzly)
    assert set(lab.camera_names).isdisjoint(pedestal.camera_names)
    assert lab.cameras[0].width_px != pedestal.cameras[0].width_px
