"""`workbench quantise-segmenter`: the int8 graph computes close to the float network, names the weights it came from,
and is refused beside other weights; the shipped one belongs to the shipped weights."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.image_segmentation import DEFAULT_WEIGHTS
from pipeline.rock_model import (
    RockNet,
    RockNetConfig,
    RockNetModel,
    int8_graph_path,
    int8_session,
    normalise,
    onnx_graph,
    weights_digest,
)
from workbench.train.quantise import quantise_segmenter, quantised_graph
from workbench.train.weights import save_model


def _inputs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    images = rng.integers(0, 255, (n, 64, 64, 3), dtype=np.uint8)
    return images, (2.5 + rng.random((n, 64, 64))).astype(np.float32)


def test_an_int8_graph_computes_near_the_float_network_and_is_refused_beside_other_weights(tmp_path: Path) -> None:
    torch.manual_seed(3)
    net = RockNet(RockNetConfig(in_channels=4, widths=(8, 8, 16, 16, 16), decoder_width=8)).eval()
    path = tmp_path / "w.pt"
    save_model(path, net, {"seed": 3})
    with pytest.raises(FileNotFoundError, match="quantise-segmenter --weights"):
        RockNetModel(path, runtime="onnxruntime-int8")

    rng = np.random.default_rng(0)
    batches = [normalise(*_inputs(rng, 2)).numpy() for _ in range(4)]
    on_float = RockNetModel(path, runtime="onnxruntime")
    int8_graph_path(path).write_bytes(quantised_graph(onnx_graph(on_float.net, 4), batches, weights_digest(path)))
    on_int8 = RockNetModel(path, runtime="onnxruntime-int8")
    x = normalise(*_inputs(rng, 2))
    with torch.inference_mode():
        exact, quantised = on_float.forward(x).numpy(), on_int8.forward(x).numpy()
    assert quantised.shape == exact.shape
    # uint8 activations: errors of a few of their steps, against outputs spread over a few units.
    assert np.corrcoef(exact.ravel(), quantised.ravel())[0, 1] > 0.98

    save_model(path, RockNet(net.config).eval(), {"seed": 4})  # new weights beside the old graph
    with pytest.raises(ValueError, match="quantised from other weights"):
        int8_session(path)


def test_the_shipped_int8_graph_is_of_the_shipped_weights() -> None:
    int8_session(DEFAULT_WEIGHTS)


def test_quantise_segmenter_refuses_missing_weights_and_no_configs(tmp_path: Path) -> None:
    assert quantise_segmenter(weights=tmp_path / "none.pt") == 2
    assert quantise_segmenter(configs=0) == 2
