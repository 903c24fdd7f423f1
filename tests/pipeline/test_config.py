import dataclasses
import json
import math
import typing

import numpy as np
import pytest

from pipeline.config import (
    AcquisitionParams,
    ConfigError,
    PipelineParams,
    RobotCalibration,
    WorkspaceParams,
    from_dict,
    load_machine,
    load_params,
    load_robot_calibration,
    read_mapping,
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
        # TOML has no null: a field at None is left out, and reads back as its default (None). JSON's scalars and
        # arrays are TOML's (true/false, not Python's True/False).
        lines = [
            f"[{section}]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in values.items() if v is not None)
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


# A valid workspace section for the cases that break one of its rules (it has no defaults).
WORKSPACE = (
    "{r_min_m: 0.9, r_max_m: 3.3, theta_min_rad: -1, theta_max_rad: 1, floor_offset_m: -0.36, roof_offset_m: 2.4"
)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        # What loaded and ran, silently giving nothing.
        ("self_filter: {link_padding_m: -1}", "self_filter.link_padding_m: expected >= 0, got -1.0"),
        (
            "acquisition: {min_depth_m: 0.9, max_depth_m: 0.5}",
            "acquisition.min_depth_m (0.9) must be below acquisition.max_depth_m (0.5)",
        ),
        (f"workspace: {WORKSPACE.replace('3.3', '0.5')}}}", "workspace: expected 0 <= r_min_m < r_max_m"),
        ("reachability: {position_tolerance_m: -1}", "reachability.position_tolerance_m: expected > 0, got -1.0"),
        ("grizzly: {voxel_m: 0}", "grizzly.voxel_m: expected > 0, got 0.0"),
        ("rock_segmentation: {eps_m: -1}", "rock_segmentation.eps_m: expected > 0, got -1.0"),
        ("pose_generation: {sources: [pcl, lidar]}", "pose_generation.sources[1]: expected 'pcl', 'img'; got 'lidar'"),
        # What loaded, then failed at every step.
        ("acquisition: {stride: 0}", "acquisition.stride: expected >= 1, got 0"),
        ("bilateral: {kernel_size: 0}", "bilateral.kernel_size: expected an odd size >= 1, got 0"),
        ("bilateral: {kernel_size: 4}", "bilateral.kernel_size: expected an odd size >= 1, got 4"),
        ("background: {k: 0}", "background.k and background.lambda_frames: expected >= 1, got 0 and 10"),
        ("pose_generation: {normal_radius_m: 0}", "pose_generation.normal_radius_m: expected > 0, got 0.0"),
        # The other rule families: counts, shares, ranges, planes, ROIs, non-finite numbers.
        ("rock_segmentation: {min_points: 0}", "rock_segmentation.min_points: expected >= 1, got 0"),
        ("rock_segmentation: {split_crease_m: -0.01}", "split_crease_m: expected >= 0 (0 disables the split)"),
        (
            "rock_segmentation: {min_extent_m: 2.0}",
            "rock_segmentation.min_extent_m (2.0) must be below rock_segmentation.max_extent_m (1.5)",
        ),
        ("acquisition: {flying_pixel_threshold_m: -0.1}", "flying_pixel_threshold_m: expected >= 0 (0 disables it)"),
        ("background: {v_th: 1.5}", "background.v_th: expected a share in [0, 1]"),
        ("pose_generation: {normal_max_neighbours: 2}", "pose_generation.normal_max_neighbours: expected >= 3"),
        ("pose_generation: {centroid_region_fraction: 0}", "centroid_region_fraction: expected a fraction in (0, 1]"),
        ("prioritisation: {distance_epsilon_m: 0}", "prioritisation.distance_epsilon_m: expected > 0"),
        ("image_segmentation: {mask_threshold: 0}", "image_segmentation.mask_threshold: expected a probability"),
        ("image_segmentation: {rois: [[left, 9, 0, 3, 5]]}", "image_segmentation.rois (left): expected x0 < x1"),
        (f"workspace: {WORKSPACE}, floor_normal: [0, 0, 2]}}", "workspace.floor_normal: expected a unit vector"),
        (
            f"workspace: {WORKSPACE}, z_min_m: 3}}",
            "workspace.floor_offset_m + workspace.z_min_m (2.64) must be below workspace.roof_offset_m (2.4)",
        ),
        ("acquisition: {max_depth_m: .inf}", "params.acquisition.max_depth_m: expected a finite number"),
    ],
)
def test_values_that_make_a_stage_fail_or_empty_are_refused_at_load(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text + "\n")
    with pytest.raises(ConfigError) as e:
        load_params(path)
    assert str(path) in str(e.value) and message in str(e.value)


def test_numbers_from_the_cli_or_code_are_checked_finite_too():
    with pytest.raises(ConfigError, match=r"acquisition\.max_depth_m: expected a finite number, got nan"):
        AcquisitionParams(max_depth_m=math.nan)
    with pytest.raises(ConfigError, match=r"workspace\.roof_normal: expected a finite number"):
        WorkspaceParams(0.9, 3.3, -1.0, 1.0, -0.36, 2.4, roof_normal=(0.0, 0.0, math.inf))


def _sections() -> dict[str, type]:
    """Each parameters section of PipelineParams by name (the workspace's class out of its `| None`)."""
    hints = typing.get_type_hints(PipelineParams)
    return {
        name: next(t for t in (*typing.get_args(tp), tp) if dataclasses.is_dataclass(t)) for name, tp in hints.items()
    }


def test_the_defaults_load():
    """Each section is checked when it is made, so building the defaults and reading them back runs every check
    (the workspace has none: it is the rig's, and tests/pipeline/test_rig.py loads the lab's)."""
    defaults = PipelineParams()
    assert from_dict(PipelineParams, to_dict(defaults)) == defaults


@pytest.mark.parametrize("end", ["low", "high"])
def test_every_slider_end_is_a_valid_value(end):
    """A section with all its sliders at their lows (or highs) together: related pairs (theta_hard <= theta_soft) go
    to the same end, so each slider's range lies within what its section accepts."""
    tuned = 0
    for section in _sections().values():
        hints = typing.get_type_hints(section)
        ends = {
            f.name: hints[f.name](getattr(f.metadata["range"], end))
            for f in dataclasses.fields(section)
            if "range" in f.metadata
        }
        if ends:
            section(**ends)  # raises ConfigError naming the field that its slider's end breaks
            tuned += len(ends)
    assert tuned >= 20


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "acquisition:\n  stride: 2\nacquisition:\n  stride: 3\n",
            "duplicate key 'acquisition' on line 3 (first on line 1)",
        ),
        (
            "acquisition:\n  stride: 2\n  min_depth_m: 0.2\n  stride: 3\n",
            "duplicate key 'stride' on line 4 (first on line 2)",
        ),
    ],
)
def test_a_duplicate_key_at_any_depth_is_an_error(tmp_path, text, message):
    path = tmp_path / "dup.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_params(path)
    assert str(path) in str(e.value) and message in str(e.value)
    toml = tmp_path / "dup.toml"
    toml.write_text("[acquisition]\nstride = 2\nstride = 3\n")  # tomllib refuses it itself
    with pytest.raises(ConfigError, match="line 3"):
        load_params(toml)


def test_a_merge_key_may_be_overridden(tmp_path):
    path = tmp_path / "merge.yaml"
    path.write_text("base: &b {x: 1, y: 2}\nmerged:\n  <<: *b\n  x: 3\n")
    assert read_mapping(path)["merged"] == {"x": 3, "y": 2}


def test_a_file_that_is_not_utf8_names_the_byte(tmp_path):
    path = tmp_path / "latin1.yaml"
    path.write_bytes("# réglages\nacquisition: {stride: 2}\n".encode("latin-1"))
    with pytest.raises(ConfigError, match=r"latin1\.yaml: not UTF-8 text \(byte 0xe9 at offset 3\)"):
        load_params(path)


def test_the_machine_and_calibration_files_are_read_the_same_way(tmp_path):
    path = tmp_path / "cal.yaml"
    path.write_text(
        "T_base_aux: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\njoint_offsets: [0, 0, 0, 0]\n" * 2
    )
    with pytest.raises(ConfigError, match=r"cal\.yaml: .*duplicate key 'T_base_aux' on line 3"):
        load_robot_calibration(path)
    with pytest.raises(ConfigError, match=r"cal\.yaml: .*duplicate key"):
        load_machine(path)
