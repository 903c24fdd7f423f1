"""The rig file (pipeline/rig.py): what it reads, the errors that name the field, the grate's box and the workspace
derived for a rig that gives none."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import yaml

from pipeline.clouds import workspace_filter
from pipeline.config import ConfigError
from pipeline.geometry import invert, transform_points
from pipeline.rig import CameraSpec, load_rig, rig_workspace
from pipeline.robot import Role


@pytest.fixture(scope="module")
def lab_text(rig) -> str:
    return rig.path.read_text()


def write_rig(tmp_path, rig, data: dict):
    """`data` as a rig file in `tmp_path`, its machine the lab's (by absolute path)."""
    data = {**data, "machine": str(rig.machine)}
    if "grate" in data:
        data["grate"] = {k: v for k, v in data["grate"].items() if k != "model"}
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_the_lab_rig_file_reads_back_its_site(rig):
    assert rig.name == "lab" and rig.camera_names == ("left", "right")
    assert rig.machine.is_file() and rig.grate.model is not None and rig.grate.model.is_file()
    assert all(c.complete for c in rig.cameras)
    assert rig.rois() == (("left", 250, 96, 680, 520), ("right", 280, 96, 712, 520))
    np.testing.assert_array_equal(rig.robot_calibration().T_base_aux, rig.T_base_aux)
    assert rig.robot_calibration().joint_offsets == (0.0, 0.0, 0.0, 0.0)
    with pytest.raises(KeyError, match="no camera 'middle'; cameras: left, right"):
        rig.camera("middle")


def test_a_rig_for_a_bag_may_leave_the_cameras_to_it(tmp_path, rig, lab_text):
    data = yaml.safe_load(lab_text)
    data["cameras"] = [
        {"name": "left"},
        {"name": "right", "topics": {"colour": "/r/c", "depth": "/r/d", "camera_info": "/r/i"}},
    ]
    loaded = load_rig(write_rig(tmp_path, rig, data))
    assert not any(c.complete for c in loaded.cameras)
    assert loaded.camera("right").topics.depth == "/r/d" and loaded.camera("left").topics is None
    assert loaded.name == "lab"  # the file's; a file without a name is named after itself
    del data["name"]
    assert load_rig(write_rig(tmp_path, rig, data)).name == "site"


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("grate"), r"rig: missing field\(s\) grate"),
        (lambda d: d.update(cameras=[]), "rig.cameras: at least one camera"),
        (lambda d: d["cameras"][1].update(name="left"), "camera names must be unique"),
        (lambda d: d["cameras"][0].update(K=[[1, 0], [0, 1]]), r"rig.cameras\[0\] \(left\).K: expected a 3x3"),
        (lambda d: d["cameras"][0]["K"][0].__setitem__(2, 2000.0), "principal point .* outside the image"),
        (lambda d: d["cameras"][1].update(roi=[0, 0, 2000, 10]), r"rig.cameras\[1\] \(right\).roi"),
        (lambda d: d["cameras"][0].pop("height_px"), "give both width_px and height_px"),
        (lambda d: d["T_base_aux"][0].__setitem__(0, 2.0), "rig.T_base_aux"),
        (lambda d: d["grate"].update(opening_m=1.6), "do not fit in the grate's 1.5 m"),
        (lambda d: d["grate"].update(bar_width_m=0), r"rig.grate.bar_width_m: expected > 0"),
        (lambda d: d.update(cameraz=[]), "unknown field"),
        (lambda d: d["workspace"].update(r_max_m=0.5), "r_min_m < r_max_m"),
        (lambda d: d.update(calibration="robot.yaml"), "rig.calibration points to .*robot.yaml, which does not exist"),
    ],
)
def test_errors_name_the_file_and_the_field(tmp_path, rig, lab_text, edit, message):
    data = yaml.safe_load(lab_text)
    edit(data)
    path = write_rig(tmp_path, rig, data)
    with pytest.raises(ConfigError, match=message) as e:
        load_rig(path)
    assert str(path) in str(e.value)


def test_a_missing_machine_is_named(tmp_path, lab_text):
    data = yaml.safe_load(lab_text)
    (tmp_path / "site.yaml").write_text(yaml.safe_dump(data))  # ../excavator/machine.yaml: not beside tmp_path
    with pytest.raises(ConfigError, match=r"rig.machine points to .*machine.yaml, which does not exist"):
        load_rig(tmp_path / "site.yaml")


def test_the_box_filter_holds_the_grate_top_and_the_space_above(rig):
    desc = rig.grate.description()
    np.testing.assert_allclose(desc.box_half_extents, [0.75, 0.75, (1.0 + 0.03) / 2])
    np.testing.assert_allclose(desc.T_grizzly_box[:3, 3], [0.0, 0.0, (1.0 - 0.03) / 2])
    corners = transform_points(invert(rig.grate.T_base_grizzly), rig.grate.corners_base())
    np.testing.assert_allclose(np.abs(corners[:, :2]), 0.75)
    np.testing.assert_allclose(corners[:, 2], 0.0)


def test_a_rig_without_a_workspace_gets_one_that_holds_the_grate_and_leaves_out_the_machine(rig, robot):
    derived = rig_workspace(dataclasses.replace(rig, workspace=None), robot)
    assert rig_workspace(rig, robot) is rig.workspace  # the one it gives
    T_swing_base = invert(robot.joint_frame(Role.SWING, np.zeros(4), np.zeros(4)))
    T_swing_aux = T_swing_base @ rig.T_base_aux
    # The grate, from its top to a rock's height above it, is inside; the floor beside it and the cab are not.
    h = rig.grate.size_m / 2
    grid = np.stack(np.meshgrid(np.linspace(-h, h, 9), np.linspace(-h, h, 9), [0.06, 0.5]), -1).reshape(-1, 3)
    grate_aux = transform_points(invert(rig.T_base_aux) @ rig.grate.T_base_grizzly, grid).astype(np.float32)
    assert workspace_filter(grate_aux, derived, T_swing_aux).all()
    cab_base = np.array([[0.3, 0.0, 1.0], [-0.5, 0.2, 0.8]])
    floor_base = np.array([[2.0, 0.0, 0.02]])
    behind_base = np.array([[-2.0, 0.0, 1.0]])
    outside = transform_points(invert(rig.T_base_aux), np.concatenate([cab_base, floor_base, behind_base]))
    assert not workspace_filter(outside.astype(np.float32), derived, T_swing_aux).any()
    # The roof is below the cameras, whose mounts would otherwise be in the cloud.
    cameras_base = [transform_points(rig.T_base_aux @ c.T_aux_cam, np.zeros((1, 3)))[0] for c in rig.cameras]
    assert derived.roof_offset_m < min(p[2] for p in transform_points(T_swing_base, np.array(cameras_base)))


def test_camera_spec_completeness():
    assert not CameraSpec("a").complete
    assert CameraSpec("a", 4, 3, np.eye(3), np.eye(4)).complete
