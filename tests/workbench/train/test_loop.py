"""The training loop: a tiny run writes weights (widened from its init, with a mask head or the depth added), and
the confidence threshold chosen on validation reaches the pipeline."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.rock_model import RockNet, RockNetConfig, RockNetModel, load_model, load_model_with_meta
from workbench.train.loop import choose_threshold
from workbench.train.samples import SegmentationSamples, _stack
from workbench.train.weights import save_model


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def test_train_runs_and_writes_weights(tmp_path: Path, tiny_dataset, train_tiny) -> None:
    images = tiny_dataset()
    out = tmp_path / "w.pt"
    history = train_tiny(images, out)
    assert len(history) == 1 and out.exists()
    assert {"train_total", "val_ap50", "val_ap50_95", "val_exact_count_pct", "val_loss"} <= history[0].keys()
    meta = load_model_with_meta(out)[1]
    assert meta["train_params"]["crop"] == 64 and meta["input_size"] == 64, "the weights say how they were trained"


def test_train_widens_its_init_weights_to_the_config_it_is_given(tmp_path: Path, tiny_dataset, train_tiny) -> None:
    images = tiny_dataset()
    init = tmp_path / "narrow.pt"
    save_model(init, RockNet(RockNetConfig(widths=(8, 8, 16, 16, 16), decoder_width=8)))
    out = tmp_path / "wide.pt"
    config = RockNetConfig(widths=(8, 12, 16, 24, 32), decoder_width=12)
    train_tiny(images, out, init=init, config=config)
    assert load_model(out).config == config


def test_train_gives_init_weights_without_a_mask_head_one(tmp_path: Path, tiny_dataset, train_tiny) -> None:
    images = tiny_dataset()
    config = RockNetConfig(widths=(8, 8, 16, 16, 16), decoder_width=8, mask_head=True)
    init = tmp_path / "plain.pt"
    save_model(init, RockNet(RockNetConfig(widths=(8, 8, 16, 16, 16), decoder_width=8)))
    out = tmp_path / "masks.pt"
    train_tiny(images, out, init=init, config=config)
    assert load_model(out).config.mask_head
    x, _, _ = _stack([SegmentationSamples(images, 64, augment=False).sample(0)])
    (found,) = RockNetModel(out).predict(x, 0.0, 0.5)
    assert found.labels.shape == (64, 64)


def test_the_chosen_threshold_is_the_best_on_validation_and_reaches_the_pipeline(
    tmp_path: Path, tiny_dataset, train_tiny
) -> None:
    images = tiny_dataset()
    out = tmp_path / "w.pt"
    train_tiny(images, out)
    assert RockNetModel(out).confidence_threshold == 0.75, "without a choice, the paper's"
    assert RockNetModel(out).input_size == 64, "the weights say the input size they were trained at"
    chosen = choose_threshold(out, images[3:], 64, candidates=(0.01, 0.5, 0.99))
    scan = chosen["scan"]
    key = lambda t: (scan[t]["exact_count_pct"], scan[t]["ap50"] or 0.0, t)  # noqa: E731
    assert chosen["confidence_threshold"] == max(scan, key=key)
    meta = load_model_with_meta(out)[1]
    assert meta["confidence_threshold"] == chosen["confidence_threshold"]
    assert meta["epoch"] == 1, "the training's meta is kept"
    assert RockNetModel(out).confidence_threshold == chosen["confidence_threshold"]


def test_an_rgbd_model_is_trained_from_rgb_weights_and_needs_depth_to_predict(
    tmp_path: Path, tiny_dataset, train_tiny
) -> None:
    images = tiny_dataset(depth=True)
    init = tmp_path / "rgb.pt"
    rgb_config = RockNetConfig(widths=(8, 8, 16, 16, 16), decoder_width=8)
    save_model(init, RockNet(rgb_config))
    out = tmp_path / "rgbd.pt"
    rgbd = dataclasses.replace(rgb_config, in_channels=4)
    history = train_tiny(images, out, init=init, config=rgbd)
    assert "val_ap50" in history[0]
    model = RockNetModel(out)
    assert model.uses_depth and model.net.config == rgbd
    rgb = np.zeros((2, 64, 64, 3), np.uint8)
    assert len(model.predict(rgb, 0.75, 0.5, depth_m=np.full((2, 64, 64), 2.5, np.float32))) == 2
    with pytest.raises(ValueError, match="need depth of shape"):
        model.predict(rgb, 0.75, 0.5)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine's torch has CUDA")
def test_training_on_cuda_without_it_names_torch_before_it_starts(tmp_path: Path, tiny_dataset) -> None:
    from pipeline.config import ConfigError
    from workbench.train.loop import train
    from workbench.train.params import TrainParams

    images = tiny_dataset()
    params = TrainParams(epochs=1, batch_size=2, input_size=64, crop=64, device="cuda")
    with pytest.raises(ConfigError, match="torch: no CUDA device"):
        train(images[:3], images[3:], tmp_path / "w.pt", params, progress=False, log=lambda s: None)
    assert not (tmp_path / "w.pt").exists()
