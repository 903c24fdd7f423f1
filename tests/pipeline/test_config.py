import dataclasses

import numpy as np
import pytest

from pipeline.config import (
    ConfigError,
    PipelineParams,
    RobotCalibration,
    from_dict,
    load_params,
    load_robot_calibration,
    to_dict,
)
from workbench.files import write_yaml_atomic


def test_defaults_are_the_papers_values():
    p = PipelineParams()
    assert p.acquisition.stride == 2
    assert (p.bilateral.kernel_size, p.bilateral.sigma_space_px, p.bilateral.sigma_range_mm) == (7, 5.0, 20.0)
    assert (p.pose_generation.min_cluster_points, p.pose_generation.theta_soft_rad) == (10, 0.5618)
    assert p.pose_generation.theta_hard_rad == 0.3618
    pr = p.prioritisation
    assert (pr.lambda_distance, pr.lambda_temporal, pr.lambda_volume, pr.lambda_last_visited, pr.t_max) == (
        1,
        2,
        3,
        5,
        15,
    )
    assert (p.image_segmentation.input_size, p.image_segmentation.confidence_threshold) == (None, None)


def test_params_are_frozen_and_replaced_not_mutated():
    p = PipelineParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.acquisition.stride = 3  # type: ignore[misc]
    q = dataclasses.replace(p, acquisition=dataclasses.replace(p.acquisition, stride=4))
    assert (p.acquisition.stride, q.acquisition.stride) == (2, 4)


@pytest.mark.parametrize("suffix", [".yaml", ".toml"])
def test_round_trip_through_files(tmp_path, suffix):
    p = PipelineParams()
    p = dataclasses.replace(p, prioritisation=dataclasses.replace(p.prioritisation, lambda_volume=4.5, t_max=9))
    path = tmp_path / f"params{suffix}"
    if suffix == ".yaml":
        write_yaml_atomic(path, p)
    else:
        # TOML has no null: a field at None is left out, and reads back as its default (None).
        lines = [
            f"[{section}]\n" + "".join(f"{k} = {v!r}\n" for k, v in values.items() if v is not None)
            for section, values in to_dict(p).items()
            if values is not None  # the workspace: None, the rig's
        ]
        path.write_text("\n".join(lines))
    assert load_params(path) == p


def test_partial_file_keeps_defaults(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("pose_generation:\n  theta_soft_rad: 0.6\n")
    p = load_params(path)
    assert p.pose_generation.theta_soft_rad == 0.6
    assert p.pose_generation.theta_hard_rad == 0.3618


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "pose_generation:\n  theta_soft_rad: abc\n",
            "params.pose_generation.theta_soft_rad: expected a finite number",
        ),
        ("acquisition:\n  stride: 2.5\n", "params.acquisition.stride: expected an integer"),
        ("acquisition:\n  strid: 2\n", "params.acquisition: unknown field(s) strid"),
        ("bogus: 1\n", "params: unknown field(s) bogus"),
        ("acquisition: 3\n", "params.acquisition: expected a mapping"),
        ("acquisition: [\n", "not valid YAML"),
    ],
)
def test_bad_entries_name_the_field(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_params(path)
    assert message in str(e.value)
    assert str(path) in str(e.value)


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_params(tmp_path / "nope.yaml")
    (tmp_path / "p.json").write_text("{}")
    with pytest.raises(ConfigError, match="unknown format"):
        load_params(tmp_path / "p.json")


def test_robot_calibration_file(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [2.0, 0.1, 0.4]
    path = tmp_path / "cal.yaml"
    write_yaml_atomic(path, RobotCalibration(T, (0.0, 0.01, -0.02, 0.03)))
    cal = load_robot_calibration(path)
    np.testing.assert_array_equal(cal.T_base_aux, T)
    assert cal.joint_offsets == (0.0, 0.01, -0.02, 0.03)
    path.write_text("T_base_aux: [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n")
    with pytest.raises(ConfigError, match="rigid transform"):
        load_robot_calibration(path)
    with pytest.raises(ConfigError, match=r"calibration\.joint_offsets: expected 4 entries"):
        from_dict(RobotCalibration, {"T_base_aux": np.eye(4).tolist(), "joint_offsets": [0, 0]}, "calibration")
