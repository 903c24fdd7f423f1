"""Fixtures shared by every test: the simulated lab's rig, its excavator (machine description and robot) and
pipelines for it.

Session-scoped where the object is immutable and costly to build (the robot parses its URDF and meshes); a pipeline
holds state across frames, so tests get a factory that builds a new one each time.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

# Every call checks the shapes the pipeline's signatures declare (pipeline/shapes.py): set before pipeline is imported.
os.environ.setdefault("PIPELINE_CHECK_SHAPES", "1")

if TYPE_CHECKING:
    from pipeline.config import MachineDescription
    from pipeline.rig import Rig
    from pipeline.robot import Robot
    from pipeline.runner import Pipeline


@pytest.fixture(scope="session")
def rig() -> Rig:
    """The simulated lab's rig: the site every command defaults to."""
    from workbench.sim.source import default_rig

    return default_rig()


@pytest.fixture(scope="session")
def machine_path(rig: Rig) -> Path:
    """The lab's machine.yaml (the simulated excavator)."""
    return rig.machine


@pytest.fixture(scope="session")
def machine(rig: Rig) -> MachineDescription:
    return rig.machine_description()


@pytest.fixture(scope="session")
def robot(machine: MachineDescription) -> Robot:
    from pipeline.robot import Robot

    return Robot.from_machine(machine)


@pytest.fixture(scope="session")
def new_pipeline(rig: Rig) -> Callable[..., Pipeline]:
    """`new_pipeline(image_branch=False)`: a new workbench pipeline for the lab at its nominal calibration, as
    `workbench run` builds it."""
    from workbench.pipelines import make_pipeline

    def build(image_branch: bool = False) -> Pipeline:
        return make_pipeline(rig, image_branch=image_branch)

    return build


def _run_cli(argv: list[str]) -> int:
    from workbench.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    return exit_info.value.code


@pytest.fixture(scope="session")
def run_cli() -> Callable[[list[str]], int]:
    """`run_cli(argv)`: `workbench ARGV` run in this process (as the console script runs it), its exit status; what
    it printed is capsys's."""
    return _run_cli


CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]


def _missing_browser() -> str | None:
    """What the browser tests lack to run, or None."""
    if not Path(CHROMIUM).exists() and not shutil.which("chromium"):
        return f"no {CHROMIUM} (Debian's chromium; `./wb test` installs it where it runs as root)"
    if importlib.util.find_spec("playwright") is None:
        return "playwright (pip) is not installed"
    return None


@pytest.fixture
def browser():
    """A headless Chromium (Debian's, driven by pip's playwright, WebGL by SwiftShader). Without it a test skips, but
    fails under CI (CI set), so that a green suite there includes the browser tests."""
    missing = _missing_browser()
    if missing is not None and os.environ.get("CI"):
        pytest.fail(f"the browser tests cannot run under CI: {missing}")
    if missing is not None:
        pytest.skip(missing)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def cuda_machine(monkeypatch: pytest.MonkeyPatch):
    """`cuda_machine(*libraries)`: a machine where those libraries have CUDA, the others not (pipeline/devices.py)."""
    from pipeline import devices

    def with_cuda(*libraries: str) -> None:
        gaps = {
            lib: (lambda: None) if lib in libraries else (lambda lib=lib: f"no CUDA for {lib}") for lib in devices._GAPS
        }
        monkeypatch.setattr(devices, "_GAPS", gaps)
        devices._on_cuda.cache_clear()

    yield with_cuda
    devices._on_cuda.cache_clear()
