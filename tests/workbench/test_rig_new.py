"""`workbench rig new`: the starting rig it writes for a machine is one `load_rig` reads back as built, whose grate the
machine reaches and every camera sees inside its ROI, with the cameras a --cameras file places; and the pipeline runs
on it at once."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.config import ConfigError, PipelineParams
from pipeline.geometry import invert, look_at, project, transform_points
from pipeline.rig import load_rig, rig_workspace
from workbench.cli import main
from workbench.pipelines import make_pipeline
from workbench.rig_new import GrateOptions, load_robot, new_rig, rig_new, swing_axis_and_reach
from workbench.sim.source import SimSource

ASSETS = Path(__file__).resolve().parents[2] / "workbench" / "sim" / "assets"
MACHINES = {"pedestal": ASSETS / "pedestal" / "machine.yaml", "excavator": ASSETS / "excavator" / "machine.yaml"}


@pytest.fixture(scope="module", params=sorted(MACHINES))
def written(request, tmp_path_factory) -> tuple[Path, Path]:
    """(the machine, the rig `rig new` wrote for it with every default)."""
    out = tmp_path_factory.mktemp(request.param) / "site" / "site.yaml"
    assert rig_new(MACHINES[request.param], out) == 0
    return MACHINES[request.param], out


def test_the_written_rig_reads_back_as_built(written) -> None:
    machine, out = written
    rig = load_rig(out)
    built = new_rig(load_robot(machine), machine, out, GrateOptions(), None)
    assert rig.machine == machine.resolve() and rig.name == "site"
    assert rig.grate.model == out.parent / "grizzly_model.npz"
    np.testing.assert_array_equal(rig.T_world_base, np.eye(4))
    np.testing.assert_array_equal(rig.T_base_aux, rig.grate.T_base_grizzly)  # at the grate's top centre
    np.testing.assert_array_equal(rig.grate.T_base_grizzly, built.grate.T_base_grizzly)
    assert rig.camera_names == ("left", "right")
    for camera, expected in zip(rig.cameras, built.cameras, strict=True):
        np.testing.assert_array_equal(camera.K, expected.K)
        np.testing.assert_array_equal(camera.T_aux_cam, expected.T_aux_cam)
        assert camera.roi == expected.roi and camera.topics == expected.topics
    assert rig.workspace is None  # derived at each run; the file shows it commented out
    assert "# workspace:" in out.read_text()
    left, right = (rig.T_base_aux @ c.T_aux_cam for c in rig.cameras)
    assert left[1, 3] > rig.grate.T_base_grizzly[1, 3] > right[1, 3]  # left on the base's +y side


def test_every_camera_sees_the_grate_inside_its_roi(written) -> None:
    rig = load_rig(written[1])
    for camera in rig.cameras:
        uv, z = project(camera.K, invert(rig.T_base_aux @ camera.T_aux_cam), rig.grate.corners_base())
        x0, y0, x1, y1 = camera.roi
        assert np.all(z > 0), camera.name
        assert np.all((uv >= [x0, y0]) & (uv < [x1, y1])), camera.name
        assert 0 <= x0 < x1 <= camera.width_px and 0 <= y0 < y1 <= camera.height_px, camera.name


def test_the_machine_reaches_the_grate(written) -> None:
    machine, out = written
    rig = load_rig(out)
    robot = load_robot(machine)
    T_base_swing, reach = swing_axis_and_reach(robot)
    corners_swing = transform_points(invert(T_base_swing), rig.grate.corners_base())
    radii = np.hypot(corners_swing[:, 0], corners_swing[:, 1])
    workspace = rig_workspace(rig, robot)
    assert np.all(radii <= reach) and np.all(radii < workspace.r_max_m)
    assert np.all(radii > workspace.r_min_m)


def test_a_cameras_file_places_the_cameras(tmp_path: Path) -> None:
    machine = MACHINES["excavator"]
    T_base_east = look_at(np.array([2.2, -2.0, 2.5]), np.array([2.2, 0.0, 0.4]))
    K = [[600.0, 0.0, 640.0], [0.0, 600.0, 360.0], [0.0, 0.0, 1.0]]
    cameras = [
        {
            "name": "north",
            "width_px": 1280,
            "height_px": 720,
            "hfov_deg": 80.0,
            "eye_base": [2.5, 1.5, 3.0],
            "target_base": [2.2, 0.0, 0.4],
        },
        {"name": "east", "width_px": 1280, "height_px": 720, "K": K, "T_base_cam": T_base_east.tolist()},
    ]
    (tmp_path / "cameras.yaml").write_text(yaml.safe_dump({"cameras": cameras}))
    out = tmp_path / "site.yaml"
    rig_new(machine, out, tmp_path / "cameras.yaml")
    rig = load_rig(out)
    assert rig.camera_names == ("north", "east")
    north, east = rig.cameras
    T_base_north = look_at(np.array([2.5, 1.5, 3.0]), np.array([2.2, 0.0, 0.4]))
    np.testing.assert_allclose(rig.T_base_aux @ north.T_aux_cam, T_base_north, atol=1e-12)
    np.testing.assert_allclose(rig.T_base_aux @ east.T_aux_cam, T_base_east, atol=1e-12)
    np.testing.assert_array_equal(east.K, K)
    assert north.width_px == 1280 and north.K[0, 0] == pytest.approx(640 / np.tan(np.deg2rad(40)))


def test_an_unknown_camera_field_is_named(tmp_path: Path) -> None:
    camera = {"name": "north", "width_px": 960, "height_px": 600, "fov_deg": 90, "eye_base": [2, 1, 3]}
    (tmp_path / "cameras.yaml").write_text(yaml.safe_dump({"cameras": [camera]}))
    with pytest.raises(ConfigError, match=r"cameras\.yaml: cameras\[0\]: unknown field\(s\) fov_deg"):
        rig_new(MACHINES["excavator"], tmp_path / "site.yaml", tmp_path / "cameras.yaml")
    assert not (tmp_path / "site.yaml").exists()


def test_an_existing_rig_is_kept_unless_forced(tmp_path: Path, capsys) -> None:
    out = tmp_path / "site.yaml"
    out.write_text("name: mine\n")
    with pytest.raises(SystemExit) as exit_info:
        main(["rig", "new", "--machine", str(MACHINES["excavator"]), "--out", str(out)])
    assert exit_info.value.code == 1
    assert "exists; give --force" in capsys.readouterr().err and out.read_text() == "name: mine\n"
    assert rig_new(MACHINES["excavator"], out, force=True) == 0
    assert load_rig(out).name == "site"


def test_a_grate_beyond_the_reach_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="beyond the machine's reach"):
        rig_new(MACHINES["excavator"], tmp_path / "site.yaml", grate=GrateOptions(distance_m=3.5))


def test_the_cli_writes_a_rig_the_pipeline_runs_on(tmp_path: Path, capsys) -> None:
    out = tmp_path / "site.yaml"
    argv = ["rig", "new", "--machine", str(MACHINES["pedestal"]), "--out", str(out), "--grate.size-m", "1.2"]
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}" in printed and "calibrate icp" in printed and "grizzly build" in printed
    rig = load_rig(out)
    assert rig.grate.size_m == 1.2
    result = make_pipeline(rig).step(SimSource("rocks-2", 1, 0, rig).frame(0), PipelineParams())
    assert len(result.cloud_scene_aux) > 1000
