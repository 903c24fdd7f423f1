"""The RTMDet-Ins ONNX loader on a small graph with mmdeploy's output layout: dets (1, N, 5), labels (1, N),
masks (1, N, H, W)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from pipeline.image_segmentation import load_instance_model  # noqa: E402
from pipeline.onnx_rtmdet import OnnxRTMDetIns  # noqa: E402

SIZE = 64


def _build(
    path: Path, dets: np.ndarray, labels: np.ndarray, masks: np.ndarray, names=("dets", "labels", "masks")
) -> Path:
    """A graph whose outputs are constants plus 0 * mean(input) (so that the input is used and its shape checked)."""
    nodes = [
        helper.make_node("ReduceMean", ["input"], ["m"], keepdims=0),
        helper.make_node("Mul", ["m", "zero"], ["z"]),
        helper.make_node("Add", ["dets_c", "z"], [names[0]]),
        helper.make_node("Identity", ["labels_c"], [names[1]]),
        helper.make_node("Add", ["masks_c", "z"], [names[2]]),
    ]
    inits = [
        numpy_helper.from_array(np.zeros((), np.float32), "zero"),
        numpy_helper.from_array(dets.astype(np.float32), "dets_c"),
        numpy_helper.from_array(labels.astype(np.int64), "labels_c"),
        numpy_helper.from_array(masks.astype(np.float32), "masks_c"),
    ]
    n, h, w = masks.shape[1:]
    graph = helper.make_graph(
        nodes,
        "rtmdet_ins_stub",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, SIZE, SIZE])],
        [
            helper.make_tensor_value_info(names[0], TensorProto.FLOAT, [1, n, 5]),
            helper.make_tensor_value_info(names[1], TensorProto.INT64, [1, n]),
            helper.make_tensor_value_info(names[2], TensorProto.FLOAT, [1, n, h, w]),
        ],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _stub(tmp_path: Path, mask_size: int = SIZE, names=("dets", "labels", "masks")) -> Path:
    dets = np.array([[[4, 4, 20, 20, 0.9], [10, 10, 40, 40, 0.8], [30, 30, 60, 60, 0.5], [0, 0, 63, 63, 0.95]]])
    labels = np.array([[0, 0, 0, 1]])
    masks = np.zeros((1, 4, SIZE, SIZE), np.float32)
    masks[0, 0, 4:20, 4:20] = 0.9  # instance A
    masks[0, 1, 10:40, 10:40] = 0.7  # B overlaps A; A (higher score) keeps the overlap
    masks[0, 1, 50:60, 50:60] = 0.9  # outside B's box: cut
    masks[0, 2, 30:60, 30:60] = 0.9  # score 0.5: dropped
    masks[0, 3, 0:8, 40:60] = 0.9  # class 1
    if mask_size != SIZE:
        step = SIZE // mask_size
        masks = masks[:, :, ::step, ::step]
    return _build(tmp_path / "rtmdet.onnx", dets, labels, masks, names)


def test_loader_reads_layout_threshold_order_and_boxes(tmp_path: Path) -> None:
    model = OnnxRTMDetIns(_stub(tmp_path), classes=[0])
    assert model.input_size == SIZE
    (inst,) = model.predict(np.zeros((1, SIZE, SIZE, 3), np.uint8), 0.75, 0.5)
    assert inst.labels.shape == (SIZE, SIZE)
    assert inst.scores.tolist() == pytest.approx([0.9, 0.8])  # label 1 = the most confident
    assert (inst.labels == 1).sum() == 16 * 16
    assert (inst.labels == 2).sum() == 30 * 30 - 10 * 10  # B minus A's overlap, nothing outside its box
    assert inst.labels[55, 55] == 0
    assert inst.centres_px[0] == pytest.approx([12.0, 12.0])


def test_loader_all_classes_batch_and_low_resolution_masks(tmp_path: Path) -> None:
    model = OnnxRTMDetIns(_stub(tmp_path, mask_size=SIZE // 4))
    out = model.predict(np.zeros((2, SIZE, SIZE, 3), np.uint8), 0.75, 0.5)  # batch 2 through a batch-1 graph
    assert len(out) == 2
    assert out[0].scores.tolist() == pytest.approx([0.95, 0.9, 0.8])
    # The class-1 detection's 8x20 mask, sampled at 16x16 and upsampled (bilinear): about the same pixels.
    assert abs(int((out[0].labels == 1).sum()) - 8 * 20) <= 20 and (out[0].labels[1:7, 42:58] == 1).all()


def test_loader_positional_outputs_and_factory(tmp_path: Path) -> None:
    path = _stub(tmp_path, names=("out0", "out1", "out2"))
    model = load_instance_model(path)
    assert isinstance(model, OnnxRTMDetIns)
    (inst,) = model.predict(np.zeros((1, SIZE, SIZE, 3), np.uint8), 0.85, 0.5)
    assert inst.scores.tolist() == pytest.approx([0.95, 0.9])


def test_loader_rejects_non_square_input(tmp_path: Path) -> None:
    graph = helper.make_graph(
        [helper.make_node("Identity", ["input"], [n]) for n in ("dets", "labels", "masks")],
        "bad",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, 32, 64])],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in ("dets", "labels", "masks")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, str(tmp_path / "bad.onnx"))
    with pytest.raises(ValueError, match="square"):
        OnnxRTMDetIns(tmp_path / "bad.onnx")
