"""Each parameter declared once: the CLI's flags, their help and choices, and the GUI's sliders come from the
parameter dataclasses, and `--params FILE` sets the defaults the `--pipeline` flags override."""

from __future__ import annotations

import dataclasses
import typing

import pytest
import tyro

from pipeline.config import TUNABLES, ConfigError, PipelineParams, PrioritisationParams, field_range, from_dict
from workbench.cli import COMMANDS, GROUPS, main, params_file_argument, with_pipeline_defaults
from workbench.eval.pressing import METHOD_NAMES, METHODS
from workbench.eval.review import SUITE_NAMES, SuiteName
from workbench.files import write_yaml_atomic


def _help(argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--help"])
    assert exit_info.value.code == 0
    return " ".join(capsys.readouterr().out.split())  # the help's line wrapping left out


def test_eval_pressing_flags_and_help_are_the_physics_dataclasses(capsys) -> None:
    text = _help(["eval", "pressing"], capsys)
    # PressingParams.force_n's docstring is the flag's help, its default the dataclass's; the same for the reaching
    # error and the outcome classification, each under its own prefix.
    assert "--press.force-n FLOAT Constant force along the chisel axis, into the rock [N]" in text
    assert "(default: 2000.0)" in text
    assert "--reach.position-sigma-m FLOAT Standard deviation of the tip position error, per axis [m]" in text
    assert "--outcome.sphere-radius-m FLOAT The paper's slip sphere about the target pose [m]" in text
    assert "--press.cone {elliptic,pyramidal}" in text  # a Literal's choices


def test_a_params_file_sets_the_defaults_that_pipeline_flags_override(tmp_path, capsys) -> None:
    base = PipelineParams(prioritisation=PrioritisationParams(lambda_volume=4.0))
    path = tmp_path / "params.yaml"
    write_yaml_atomic(path, base)
    assert params_file_argument(["run", "--params", str(path)]) == path
    assert params_file_argument(["run", f"--params={path}"]) == path and params_file_argument(["run"]) is None
    text = _help(["run", "--params", str(path)], capsys)
    assert "--pipeline.prioritisation.lambda-volume FLOAT lambda_3: weight of rock volume. (default: 4.0)" in text

    seen = []

    def command(pipeline: PipelineParams = PipelineParams()) -> int:
        seen.append(pipeline)
        return 0

    commands = with_pipeline_defaults({"x": command, "other": lambda: 0}, base)
    assert commands["other"]() == 0  # commands without pipeline parameters are left as they are
    flags = ["x", "--pipeline.prioritisation.lambda-distance", "2.5"]
    assert tyro.extras.subcommand_cli_from_dict(commands, args=flags) == 0
    assert seen[0].prioritisation.lambda_volume == 4.0 and seen[0].prioritisation.lambda_distance == 2.5
    assert dataclasses.replace(seen[0].prioritisation, lambda_distance=1.0) == base.prioritisation


def test_a_choice_outside_its_literal_is_refused_by_the_cli_and_by_a_file(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--pipeline.bilateral.implementation", "cuda"])
    assert exit_info.value.code != 0 and "cuda" in capsys.readouterr().err
    with pytest.raises(ConfigError, match=r"pose_generation\.sources\[1\]: expected 'pcl', 'img'; got 'lidar'"):
        from_dict(PipelineParams, {"pose_generation": {"sources": ["pcl", "lidar"]}})


def test_the_choices_lists_name_what_the_code_has() -> None:
    assert set(METHOD_NAMES) == set(METHODS)
    assert typing.get_args(SuiteName) == SUITE_NAMES


def test_the_guis_sliders_are_the_fields_declared_tunable() -> None:
    assert len(TUNABLES) == len({t.path for t in TUNABLES}) >= 20
    for tunable in TUNABLES:
        section, name = tunable.path.split(".")
        section_type = typing.get_type_hints(PipelineParams)[section]
        r = field_range(section_type, name)
        assert r is not None and (tunable.min, tunable.max, tunable.step, tunable.label) == (
            r.low,
            r.high,
            r.step,
            r.label,
        )
        assert tunable.integer == (typing.get_type_hints(section_type)[name] is int)
        default = getattr(getattr(PipelineParams(), section), name)
        assert tunable.min <= default <= tunable.max, tunable.path
    assert field_range(PrioritisationParams, "distance_epsilon_m") is None  # not every parameter is tunable


def test_every_command_with_pipeline_parameters_takes_the_file_too() -> None:
    import inspect

    commands = {**COMMANDS, **{f"{g} {c}": f for g, group in GROUPS.items() for c, f in group.items()}}
    for name, command in commands.items():
        parameters = inspect.signature(command).parameters
        if "pipeline" in parameters:
            assert "params" in parameters, name
            assert isinstance(parameters["pipeline"].default, PipelineParams), name


def test_only_commands_that_run_the_pipeline_read_their_params_file_first(tmp_path, capsys) -> None:
    """`gui --params FILE` names the file its app writes: it need not exist (a missing file for `run` is an error,
    tests/workbench/test_cli.py)."""
    text = _help(["gui", "--params", str(tmp_path / "new.yaml")], capsys)
    assert "--params" in text


def test_a_params_file_a_section_refuses_is_one_line_not_a_traceback(tmp_path, capsys) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("acquisition:\n  min_depth_m: 0.9\n  max_depth_m: 0.5\n")
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--params", str(path)])
    err = capsys.readouterr().err
    assert exit_info.value.code == 1 and "Traceback" not in err
    assert err.strip() == (
        f"workbench: error: {path}: acquisition.min_depth_m (0.9) must be below acquisition.max_depth_m (0.5)"
    )
    # A flag is checked by the same section: tyro shows the rule in its (wrapped, boxed) error panel and exits.
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--pipeline.acquisition.stride", "0"])
    err = " ".join(capsys.readouterr().err.replace("\u2502", " ").split())
    assert exit_info.value.code != 0 and "acquisition.stride: expected >= 1, got 0" in err
