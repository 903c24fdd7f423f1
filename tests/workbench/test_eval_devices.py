"""The eval commands' device check: where a suite computes is printed before it starts, and a device that is not here
stops the command before any of its units runs, naming each library the suite would use."""

from __future__ import annotations

import pytest

from workbench.cli import main

ALL = ("jax", "torch", "onnxruntime")
SUITES = [  # (arguments, the function that starts the suite's units, the libraries the suite computes with)
    (["eval", "self-filter"], "workbench.eval.distributed.run_units", ("jax",)),
    (["eval", "occlusion"], "workbench.eval.distributed.run_units", ("jax",)),
    (["eval", "segmentation"], "workbench.eval.segmentation.run_units", ("jax",)),
    (["eval", "segmentation", "--branch", "img"], "workbench.eval.image_segmentation.run_units", ALL),
    (["eval", "poses", "--sources", "pcl"], "workbench.eval.poses.run_units", ("jax",)),
    (["eval", "poses"], "workbench.eval.poses.run_units", ALL),
    (["eval", "pressing", "--methods", "ours:pcl"], "workbench.eval.pressing.run_units", ("jax",)),
    (["eval", "pressing"], "workbench.eval.pressing.run_units", ALL),
    (["eval", "faults"], "workbench.eval.faults.run_units", ("jax",)),
]


class Started(Exception):
    """A suite's units were started."""


def _started(*args: object, **kwargs: object) -> None:
    raise Started


@pytest.mark.parametrize(("args", "units", "libraries"), SUITES, ids=[" ".join(s[0][1:]) for s in SUITES])
def test_cuda_where_a_library_of_the_suite_lacks_it_stops_the_command_first(
    args, units, libraries, cuda_machine, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    cuda_machine()
    monkeypatch.setattr(units, _started)
    with pytest.raises(SystemExit) as exit_info:
        main([*args, "--pipeline.compute.device", "cuda"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 1 and "device 'cuda'" in err
    assert {lib for lib in ALL if f"{lib}: no CUDA for {lib}" in err} == set(libraries)


@pytest.mark.parametrize(("args", "units", "libraries"), SUITES[:1] + SUITES[3:4], ids=["self-filter", "img"])
def test_a_suite_prints_where_it_computes_before_its_units_start(
    args, units, libraries, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    monkeypatch.setattr(units, _started)
    with pytest.raises(Started):
        main([*args, "--pipeline.compute.device", "cpu"])
    devices = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("devices: "))
    assert [part.split()[0] for part in devices.removeprefix("devices: ").split("; ")] == list(libraries)
    assert devices.startswith("devices: jax cpu (")
