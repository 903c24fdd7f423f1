"""The simulator as a COCO dataset: each image's sensor depth is written with it; a config without a resting layout
is skipped, not the dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from workbench.ros.messages import metres_to_millimetres
from workbench.train.coco import load_coco
from workbench.train.sim_data import generate_sim_dataset


def test_the_simulator_dataset_holds_each_image_s_sensor_depth(tmp_path: Path) -> None:
    from workbench.sim.source import SimSource

    path = generate_sim_dataset(tmp_path / "sim", [100], log=lambda s: None)  # config 100: rocks-7, 2 frames
    images = load_coco(path)
    assert len(images) == 4 and all(image.depth_path is not None for image in images)
    frame = SimSource("rocks-7", 84, 100).frame(0)
    left = next(image for image in images if image.camera == "left")
    np.testing.assert_array_equal(left.depth_mm(), metres_to_millimetres(frame.cameras[0].depth_m))


def test_a_config_without_a_resting_layout_is_skipped_not_the_dataset(tmp_path: Path, monkeypatch) -> None:
    import workbench.sim.source as sim_source
    from workbench.sim.physics import UnsettledLayoutError

    real = sim_source.SimSource

    def source(scenario: str, frames: int, seed: int, rig=None, *rocks):
        if seed == 101:
            raise UnsettledLayoutError(f"settle_rocks: no resting layout (seed {seed})")
        return real(scenario, frames, seed, rig, *rocks)

    monkeypatch.setattr(sim_source, "SimSource", source)
    lines: list[str] = []
    path = generate_sim_dataset(tmp_path / "sim", [101, 100], log=lines.append)
    images = load_coco(path)
    assert len(images) == 4 and all(image.path.name.startswith("00100_") for image in images)
    assert json.loads(path.read_text())["info"] == {"skipped_seeds": [101]}
    assert "seed 101" in lines[0] and "skipped" in lines[0] and "no resting layout" in lines[0]
    assert sorted(p.name for p in path.parent.iterdir()) == ["annotations.json", "depth", "images"]
