"""The CLI, run in this process: a file the user gave that cannot be used (a bag among them) is one line naming the
file and what is wrong, exit code 1; a recording and the sample bag play through `workbench run`."""

from __future__ import annotations

import inspect
import itertools
from collections.abc import Callable
from pathlib import Path

import docstring_parser
import numpy as np
import pytest
import yaml

from workbench.cli import ALL_COMMANDS, joined_arg_lines, joined_help_texts, joined_lines, main
from workbench.sim.source import default_rig
from workbench.sinks.bag import read_output_bag
from workbench.sources import SourceArgs
from workbench.sources.bag import open_bag_source

LAB = default_rig()


def _rig_without_a_chisel(tmp: Path) -> Path:
    """The lab's rig with a machine.yaml that gives no chisel shape."""
    machine = yaml.safe_load(LAB.machine.read_text())
    del machine["chisel"]
    machine.update(
        urdf=str(LAB.machine.parent / machine["urdf"]), cylinders=str(LAB.machine.parent / machine["cylinders"])
    )
    (tmp / "machine.yaml").write_text(yaml.safe_dump(machine))
    rig = yaml.safe_load(LAB.path.read_text())
    rig.update(machine="machine.yaml", grate={k: v for k, v in rig["grate"].items() if k != "model"})
    (tmp / "rig.yaml").write_text(yaml.safe_dump(rig))
    return tmp / "rig.yaml"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (lambda tmp: ["run", "--params", str(tmp / "missing.yaml")], "missing.yaml: cannot read"),
        (lambda tmp: ["run", "--replay", str(tmp)], "meta.json: missing"),
        (
            lambda tmp: ["eval", "pressing", "--rig", str(_rig_without_a_chisel(tmp))],
            "machine.chisel: the pressing trials need the chisel's shape",
        ),
        (lambda tmp: ["eval", "pressing", "--rocks", "3", "--on-end-rocks", "4"], "--on-end-rocks: between 0 and"),
    ],
)
def test_an_unusable_file_is_one_line_not_a_traceback(tmp_path: Path, capsys, args, message) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(args(tmp_path))
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith("workbench: error: ") and message in err
    assert "Traceback" not in err


@pytest.mark.slow
def test_run_replays_a_recording_that_record_wrote(
    tmp_path: Path, capsys, run_cli: Callable[[list[str]], int], logged_values: Callable[..., dict[str, list]]
) -> None:
    """`workbench record` 3 frames, then `workbench run --replay` them: the recorded frames are stepped and logged
    in order (the swing joint logged at each one's reading), and the run's parameters are written beside its .rrd;
    with `--record-bulk-max-hz`, the images and clouds of fewer frames and the poses of all."""
    from workbench.sim.source import SimSource

    recording = tmp_path / "rocks-1"
    assert run_cli(["record", "--scenario", "rocks-1", "--frames", "3", "--out", str(recording)]) == 0
    rrd = tmp_path / "replay.rrd"
    assert run_cli(["run", "--replay", str(recording), "--rrd", str(rrd)]) == 0
    printed = capsys.readouterr().out
    assert f"source: recording {recording}" in printed and "frames: 3 ok, 0 failed" in printed
    assert rrd.with_suffix(".params.yaml").exists()
    values = logged_values(rrd)
    assert len(values["/world/aux/left/image/rgb"]) == len(values["/world/poses/ranked"]) == 3
    swing = [row["Transform3D:quaternion"][0][0] for row in values["/world/robot/joints/swing"]]  # xyzw about z
    recorded = [frame.q[0] for frame in SimSource("rocks-1", 3, 0)]  # the frames `record` rendered
    np.testing.assert_allclose([q[2] for q in swing], np.sin(np.array(recorded) / 2), atol=1e-7)

    # The same frames (stamped 0.1 s apart) with the recording's bulk at 5 Hz: the images of every other one.
    rrd = tmp_path / "bulk.rrd"
    assert run_cli(["run", "--replay", str(recording), "--rrd", str(rrd), "--record-bulk-max-hz", "5"]) == 0
    assert f"recording: {rrd} (images, maps and clouds at most 5 Hz)" in capsys.readouterr().out
    values = logged_values(rrd)
    assert len(values["/world/aux/left/image/rgb"]) == len(values["/world/aux/stacks/scene"]) == 2
    assert len(values["/world/poses/ranked"]) == len(values["/world/aux/rocks"]) == 3


def test_cli_bad_bags_exit_1_with_the_message_and_no_traceback(tmp_path, bag_format, capsys, bags, run_cli):
    events = bags.synthetic(bag_format, 2)
    events.drop(bags.RIGHT.depth)
    missing = bags.write(events, tmp_path / "missing", bag_format)
    truncated = bags.write(bags.synthetic(bag_format, 3), tmp_path / "truncated", bag_format)
    data = bags.data_file(truncated).read_bytes()
    bags.data_file(truncated).write_bytes(data[: len(data) // 2])
    rrd = str(tmp_path / "x.rrd")
    for path, message in (
        (missing, f"topic {bags.RIGHT.depth} (right depth) is not in the bag"),
        (truncated, "truncated"),
    ):
        code, err = run_cli(["run", "--source", f"bag:{path}", "--rrd", rrd]), capsys.readouterr().err
        assert code == 1 and "workbench: error: " in err and message in err and "Traceback" not in err, err
    assert not Path(rrd).exists()


def test_cli_bad_source_and_existing_output_bag(tmp_path, capsys, run_cli):
    code, err = run_cli(["run", "--source", "rosbag:x.mcap"]), capsys.readouterr().err
    assert code == 1 and "expected bag:PATH" in err
    (tmp_path / "out.mcap").write_bytes(b"")
    code, err = run_cli(["record", "--frames", "1", "--out", str(tmp_path / "out.mcap")]), capsys.readouterr().err
    assert code == 1 and "exists already, not overwriting" in err and "Traceback" not in err


@pytest.mark.slow
def test_run_plays_the_sample_and_writes_its_outputs_with_the_input_stamps(tmp_path, sample_bag):
    from workbench.cli import run

    out = tmp_path / "outputs.bag"  # ROS 1 out of a ROS 2 bag: the formats are independent
    assert run(SourceArgs(source=f"bag:{sample_bag}"), rrd=tmp_path / "sample.rrd", out_bag=out) == 0
    source = open_bag_source(sample_bag, LAB)
    stamps = [source.stamp_ns(f.index) for f in source]
    poses, clouds = read_output_bag(out)
    assert [p.stamp_ns for p in poses] == [c.stamp_ns for c in clouds] == stamps
    assert {p.frame_id for p in poses + clouds} == {"base"}
    assert all(len(c.cloud) > 1000 for c in clouds)
    assert (tmp_path / "sample.params.yaml").exists()


def test_ctrl_c_in_a_command_without_its_own_handler_ends_without_a_traceback(monkeypatch, capsys, run_cli):
    import workbench.cli as cli

    def interrupted(**_) -> int:
        raise KeyboardInterrupt

    monkeypatch.setitem(cli.GROUPS["rig"], "new", interrupted)
    assert run_cli(["rig", "new"]) == 130
    assert capsys.readouterr().err == "workbench: interrupted\n"


def test_a_negative_live_view_rate_is_refused_before_anything_starts() -> None:
    with pytest.raises(SystemExit, match=r"--live-view-max-hz -1\.0: expected 0"):
        main(["run", "--serve", "--live-view-max-hz", "-1"])


def test_a_negative_recording_bulk_rate_is_refused_before_anything_starts() -> None:
    with pytest.raises(SystemExit, match=r"--record-bulk-max-hz -2\.0: expected 0"):
        main(["run", "--record-bulk-max-hz", "-2"])


def test_an_arguments_wrapped_lines_are_joined_for_the_help() -> None:
    """Continuation lines join their entry; a paragraph break in an entry and the other sections stay as written."""
    tail = "    b: four\n\n        five.\n\nReturns:\n    six\n    seven"
    doc = "Do a thing.\n\nArgs:\n    a: one two\n        three.\n" + tail
    assert joined_arg_lines(doc) == "Do a thing.\n\nArgs:\n    a: one two three.\n" + tail
    joined_help_texts()
    for command in ALL_COMMANDS:
        for param in docstring_parser.parse(inspect.getdoc(command) or "").params:
            assert "\n" not in (param.description or ""), (command.__name__, param.arg_name)


def _early_line_breaks(help_text: str) -> list[tuple[str, str]]:
    """Each help line, with the word after it, that ends before its box's edge although that word would fit there:
    a line break the help text itself carried, not one wrapping made. Boxes are drawn (a terminal) or blank."""
    rows = [line.strip("│") for line in help_text.splitlines()]

    def is_help(row: str) -> bool:  # a flag's help lines are indented below the flag
        return bool(row.strip()) and len(row) - len(row.lstrip()) >= 6

    return [
        (row.rstrip(), below.split()[0])
        for row, below in itertools.pairwise(rows)
        if is_help(row) and is_help(below) and len(row.rstrip()) + 1 + len(below.split()[0]) < len(row)
    ]


@pytest.mark.parametrize("command", ["bench", "run"])
def test_a_fields_wrapped_docstring_wraps_only_at_the_help_boxs_edge(
    command: str, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A field docstring's lines are joined (a paragraph break stays), so --help breaks them only where they wrap."""
    assert joined_lines("one two\n    three.\n\n    four\n five") == "one two three.\n\nfour five"
    monkeypatch.setenv("COLUMNS", "120")  # one column of boxes
    with pytest.raises(SystemExit):
        main([command, "--help"])
    help_text = capsys.readouterr().out
    assert sum(line.startswith(("  --", "│ --")) for line in help_text.splitlines()) > 50
    assert _early_line_breaks(help_text) == []
