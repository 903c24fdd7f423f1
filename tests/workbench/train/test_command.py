"""`workbench train-segmenter`: its flags and help come from TrainParams; it refuses impossible widths before
rendering any data; a user's images are split for validation."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import tyro

from pipeline.rock_model import load_model_with_meta
from workbench.train.coco import ROCK_CATEGORY, load_coco
from workbench.train.command import split_images, train_segmenter
from workbench.train.params import TrainParams
from workbench.train.weights import save_model


def test_the_help_is_generated_from_train_params(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit):
        tyro.cli(train_segmenter, args=["--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    for field in dataclasses.fields(TrainParams):
        assert f"--{field.name.replace('_', '-')} " in help_text, "today's flag names, no prefix"
    assert "Passes over the training set. (default: 12)" in help_text
    assert "AdamW weight decay. (default: 0.0001)" in help_text


def test_train_segmenter_refuses_widths_narrower_than_its_init_before_it_renders_data(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from pipeline.rock_model import RockNet, RockNetConfig

    init = tmp_path / "w.pt"
    save_model(init, RockNet(RockNetConfig(widths=(8, 8, 16, 16, 16), decoder_width=8)))
    data_dir = tmp_path / "data"
    assert train_segmenter(data_dir=data_dir, init=init, widths=(8, 8, 16, 16, 8)) == 2
    assert train_segmenter(data_dir=data_dir, decoder_width=0) == 2
    assert "at least (8, 8, 16, 16, 16) / 8" in capsys.readouterr().out
    assert not data_dir.exists()


def test_a_user_s_images_are_split_for_validation(coco_file: Path) -> None:
    images = load_coco(coco_file, categories=["rock"])
    train_set, val_set = split_images(images, 0.5, seed=0)
    assert len(train_set) == 1 and len(val_set) == 1


def test_train_segmenter_trains_on_a_user_s_coco_file_with_the_params_given(
    tmp_path: Path, tiny_dataset, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    images = tiny_dataset()
    data = {
        "images": [
            {"id": k + 1, "file_name": f"img/{image.path.name}", "width": image.width, "height": image.height}
            for k, image in enumerate(images)
        ],
        "annotations": [
            ann | {"id": 10 * k + j} for k, image in enumerate(images) for j, ann in enumerate(image.annotations)
        ],
        "categories": [ROCK_CATEGORY],
    }
    (tmp_path / "annotations.json").write_text(json.dumps(data))
    params = TrainParams(epochs=1, batch_size=2, input_size=64, crop=64, seed=3)
    out = tmp_path / "w.pt"
    quantised = []  # the int8 graph of the new weights (tests/workbench/train/test_quantise.py tests making one)
    monkeypatch.setattr("workbench.train.command.quantise_segmenter", lambda **kw: quantised.append(kw) or 0)
    code = train_segmenter(
        data=(tmp_path / "annotations.json",), sim_configs=0, sim_val_configs=0, params=params, threads=1, out=out
    )
    assert code == 0 and "3 training images, 1 validation images" in capsys.readouterr().out
    assert [q["weights"] for q in quantised] == [out]
    meta = load_model_with_meta(out)[1]
    assert meta["train_params"] == dataclasses.asdict(params) and "confidence_threshold" in meta
