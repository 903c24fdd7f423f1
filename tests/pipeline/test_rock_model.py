"""RockNet: shapes, decoding of centre heatmap + offsets (or the dynamic mask head) into instances, batch-norm
folding, loading weights (tests/workbench/train/test_weights.py: writing them)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pipeline.rock_model import (
    DEPTH_CLIP,
    DEPTH_MEAN_M,
    DEPTH_STD_M,
    DYNAMIC_PARAMS,
    IMAGE_MEAN,
    IMAGE_STD,
    MASK_COORD_SCALE_PX,
    MASK_FEATURES,
    MASK_HIDDEN,
    OFFSET_SCALE_PX,
    OUTPUT_STRIDE,
    RockNet,
    RockNetConfig,
    RockNetModel,
    _suppress_ties,
    cached_onnx_graph,
    decode,
    dynamic_mask_logits,
    fuse_batchnorm,
    load_model,
    normalise,
    one_torch_thread,
    output_channels,
    owner_labels,
    widened,
)
from workbench.train.weights import save_model  # the pipeline only reads weights files


def test_output_shape_is_stride_4() -> None:
    net = RockNet().eval()
    with torch.inference_mode():
        out = net(torch.zeros(2, 3, 96, 128))
    assert out.shape == (2, 4, 24, 32)


def _output_for(centres_px: list[tuple[float, float]], radius_px: float, size: int = 64) -> torch.Tensor:
    """A network output whose heatmap peaks at the centres' cells and whose foreground and offsets describe discs."""
    s = size // OUTPUT_STRIDE
    out = torch.full((1, 4, s, s), -10.0)
    cell = torch.arange(s) * OUTPUT_STRIDE + (OUTPUT_STRIDE - 1) / 2
    yy, xx = torch.meshgrid(cell, cell, indexing="ij")
    for cx, cy in centres_px:
        inside = (xx - cx) ** 2 + (yy - cy) ** 2 <= radius_px**2
        out[0, 1][inside] = 10.0
        out[0, 2][inside] = ((cx - xx) / OFFSET_SCALE_PX)[inside]
        out[0, 3][inside] = ((cy - yy) / OFFSET_SCALE_PX)[inside]
        out[0, 0, int(cy // OUTPUT_STRIDE), int(cx // OUTPUT_STRIDE)] = 3.0  # sigmoid 0.95
    return out


def test_decode_groups_pixels_by_their_offset_votes() -> None:
    # Two touching discs: the foreground is one blob, the offsets split it.
    out = _output_for([(21.5, 29.5), (37.5, 29.5)], radius_px=9.0)
    (inst,) = decode(out, RockNetConfig(), confidence_threshold=0.75)
    assert inst.labels.shape == (64, 64)
    assert len(inst.scores) == 2 and inst.scores == pytest.approx([0.9526, 0.9526], abs=1e-3)
    assert inst.labels[29, 18] != inst.labels[29, 40] and inst.labels[29, 18] > 0 and inst.labels[29, 40] > 0
    assert inst.labels[5, 5] == 0
    left = inst.labels[29, 18]
    assert (inst.labels[20:40, 10:28] == left)[inst.labels[20:40, 10:28] > 0].mean() > 0.95


def test_decode_threshold_drops_weak_peaks() -> None:
    out = _output_for([(21.5, 29.5)], radius_px=8.0)
    out[0, 0, 2, 12] = 0.0  # a second peak, sigmoid 0.5 < 0.75
    (inst,) = decode(out, RockNetConfig(), confidence_threshold=0.75)
    assert len(inst.scores) == 1
    (none,) = decode(out, RockNetConfig(), confidence_threshold=0.99)
    assert len(none.scores) == 0 and not none.labels.any()


def test_decode_saturated_plateau_is_one_peak() -> None:
    # The training target puts 1s on a rock's centre cell and its 8 neighbours: a well-trained network saturates
    # there, and every cell of the flat top equals its window's maximum. It must still be one rock.
    out = _output_for([(21.5, 29.5), (45.5, 29.5)], radius_px=9.0)
    out[0, 0, 6:9, 4:7] = 30.0  # sigmoid 1.0 in float32 on a 3x3 plateau
    out[0, 0, 6:9, 10:13] = 30.0
    (inst,) = decode(out, RockNetConfig(), confidence_threshold=0.75)
    assert len(inst.scores) == 2
    assert sorted(inst.centres_px[:, 0].tolist()) == pytest.approx([17.5, 41.5])  # the plateaus' first cells
    assert inst.labels[29, 18] != inst.labels[29, 48] and (inst.labels[29, [18, 48]] > 0).all()


def test_decode_peaks_are_torch_max_pool_peaks() -> None:
    # decode finds a window's maximum with OpenCV's dilation; the peaks must be those of torch's max_pool2d (with its
    # implicit -inf padding), on random heatmaps whose maxima also sit on the border and in quantised plateaus.
    import torch.nn.functional as F

    config = RockNetConfig()
    k, r = 2 * config.peak_radius + 1, config.peak_radius
    generator = torch.Generator().manual_seed(0)
    for trial in range(20):
        out = torch.randn((2, 4, 24, 28), generator=generator) * 3
        if trial % 2:
            out[:, 0] = torch.round(out[:, 0])  # ties: plateaus of equal cells
        found = decode(out, config, confidence_threshold=0.6, size=96)
        heat = torch.sigmoid(out[:, 0:1])
        reference = (F.max_pool2d(heat, k, 1, r) == heat) & (heat >= 0.6)
        for b, instances in enumerate(found):
            rows, cols = _suppress_ties(*torch.nonzero(reference[b, 0], as_tuple=True), heat[b, 0], r)
            cells = [(int(y), int(x)) for y, x in zip(rows, cols, strict=True)]
            decoded = [(int(cy) // OUTPUT_STRIDE, int(cx) // OUTPUT_STRIDE) for cx, cy in instances.centres_px]
            assert decoded == cells and cells  # the same peaks in the same order; random maps at 0.6 have some


def test_dynamic_mask_head_is_a_per_cell_mlp_on_features_and_coordinates_relative_to_its_peak() -> None:
    generator = torch.Generator().manual_seed(4)
    features = torch.randn((2, MASK_FEATURES, 5, 6), generator=generator)
    params = torch.randn((2, DYNAMIC_PARAMS), generator=generator)
    cells = torch.tensor([[1, 2], [4, 0]])
    logits = dynamic_mask_logits(features, params, cells)
    assert logits.shape == (2, 5, 6)
    f, h = MASK_FEATURES, MASK_HIDDEN
    for n in range(2):
        w = params[n].numpy().astype(np.float64)
        w1, w = w[: h * (f + 2)].reshape(h, f + 2), w[h * (f + 2) :]
        b1, w = w[:h], w[h:]
        w2, w = w[: h * h].reshape(h, h), w[h * h :]
        b2, w = w[:h], w[h:]
        w3, b3 = w[:h], w[h]
        for y in range(5):
            for x in range(6):
                rel = [(x - int(cells[n, 1])) * OUTPUT_STRIDE, (y - int(cells[n, 0])) * OUTPUT_STRIDE]
                v = np.concatenate([features[n, :, y, x].numpy(), np.array(rel) / MASK_COORD_SCALE_PX])
                hidden = np.maximum(w2 @ np.maximum(w1 @ v + b1, 0) + b2, 0)
                assert float(logits[n, y, x]) == pytest.approx(w3 @ hidden + b3, abs=1e-4)


def _diamond_params(radius_px: float) -> torch.Tensor:
    """Dynamic head parameters whose mask logit is radius - |dx| - |dy| (in MASK_COORD_SCALE_PX units) around the
    peak: hidden units relu(+-dx), relu(+-dy), passed through, summed with weight -1."""
    f, h = MASK_FEATURES, MASK_HIDDEN
    w1, b1 = torch.zeros(h, f + 2), torch.zeros(h)
    w1[0, f], w1[1, f], w1[2, f + 1], w1[3, f + 1] = 1.0, -1.0, 1.0, -1.0
    w2, b2 = torch.eye(h), torch.zeros(h)
    w3, b3 = -torch.ones(h), torch.tensor([radius_px / MASK_COORD_SCALE_PX])
    return torch.cat([w1.flatten(), b1, w2.flatten(), b2, w3, b3])


def test_decode_with_the_mask_head_gives_each_peak_its_mask_and_drops_duplicates() -> None:
    config = RockNetConfig(mask_head=True)
    s = 16
    out = torch.full((1, output_channels(config), s, s), -10.0)
    peaks = {(4, 4): (3.0, 14.0), (4, 9): (2.0, 14.0), (11, 11): (1.0, 10.0), (11, 12): (0.5, 12.0)}
    # Peak k's decoder features are the k-th unit vector, and the controller's k-th column is its head's parameters.
    controller = torch.nn.Conv2d(config.decoder_width, DYNAMIC_PARAMS, 1)
    torch.nn.init.zeros_(controller.weight)
    torch.nn.init.zeros_(controller.bias)
    for k, ((r, c), (logit, radius_px)) in enumerate(peaks.items()):
        out[0, 0, r, c] = logit
        out[0, 4 + MASK_FEATURES :, r, c] = 0.0
        out[0, 4 + MASK_FEATURES + k, r, c] = 1.0
        with torch.no_grad():
            controller.weight[:, k, 0, 0] = _diamond_params(radius_px)
    with pytest.raises(ValueError, match="needs its controller"):
        decode(out, config, confidence_threshold=0.6)
    (inst,) = decode(
        out, config, confidence_threshold=0.6, controller=controller
    )  # (11, 12) scores 0.62, (11, 11) 0.73
    # (11, 11) and (11, 12) draw nearly the same diamond: the weaker is a duplicate. The other two overlap little.
    assert len(inst.scores) == 3
    assert inst.scores == pytest.approx(torch.sigmoid(torch.tensor([3.0, 2.0, 1.0])).numpy(), abs=1e-4)
    centre = [(4 * r + 1.5, 4 * c + 1.5) for r, c in [(4, 4), (4, 9), (11, 11)]]
    assert inst.centres_px.tolist() == [[x, y] for y, x in centre]
    for label, (y, x) in enumerate(centre, start=1):
        assert inst.labels[round(y), round(x)] == label
    assert inst.labels[17, 5] == 1 and inst.labels[17, 1] == 0  # 12.5 and 16.5 px from the first peak (14 px)
    # Between the first two peaks (20 px apart, both 14 px diamonds) each pixel goes to the nearer: higher logit.
    assert inst.labels[17, 26] == 1 and inst.labels[17, 30] == 2
    assert inst.labels[45, 45] == 3 and inst.labels[45, 58] == 0  # the kept diamond is 10 px, not the dropped 12


def test_owner_labels_are_those_of_every_mask_upsampled_whole() -> None:
    """The crops' labels against the definition: all masks upsampled to the input, each pixel its highest's."""
    rng = np.random.default_rng(3)
    s, size, threshold = 30, 120, 0.2
    yy, xx = np.mgrid[0:s, 0:s]
    for trial in range(20):
        blobs = []
        for _ in range(int(rng.integers(1, 7))):
            cy, cx, r = rng.uniform(-3, s + 3), rng.uniform(-3, s + 3), rng.uniform(1, 9)
            blobs.append(2.0 - np.hypot(yy - cy, xx - cx) / r * 2.0 + rng.normal(0, 0.3, (s, s)))
        logits = torch.tensor(np.stack(blobs), dtype=torch.float32)
        up = F.interpolate(logits[None], size=(size, size), mode="bilinear", align_corners=False)[0]
        best, owner = up.max(dim=0)
        expected = torch.where(best >= threshold, owner + 1, 0).numpy()
        np.testing.assert_array_equal(owner_labels(logits, threshold, size), expected, err_msg=f"trial {trial}")
    assert not owner_labels(torch.full((2, s, s), -1.0), threshold, size).any()
    with pytest.raises(ValueError, match="not a multiple"):
        owner_labels(torch.zeros((1, s, s)), threshold, 100)


def test_a_net_given_the_mask_head_keeps_its_other_outputs() -> None:
    torch.manual_seed(5)
    net = RockNet(RockNetConfig(widths=(8, 8, 16, 16, 16), decoder_width=8)).eval()
    config = RockNetConfig(widths=(8, 8, 16, 16, 16), decoder_width=8, mask_head=True)
    with_head = widened(net, config).eval()
    x = torch.randn(1, 3, 64, 64)
    with torch.inference_mode():
        out = with_head(x)
        assert out.shape == (1, 4 + MASK_FEATURES + 8, 16, 16) == (1, output_channels(config), 16, 16)
        assert torch.equal(out[:, :4], net(x))
        assert torch.allclose(fuse_batchnorm(with_head)(x), out, atol=1e-4)


def test_fuse_batchnorm_keeps_outputs(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = RockNet()
    net.train()
    with torch.no_grad():
        for _ in range(3):
            net(torch.randn(2, 3, 64, 64))  # move the running statistics away from their initial values
    net.eval()
    x = torch.randn(1, 3, 64, 64)
    with torch.inference_mode():
        ref = net(x)
        fused = fuse_batchnorm(net)(x)
    assert torch.allclose(ref, fused, atol=1e-4)


def test_a_widened_net_computes_the_same_output_and_its_new_channels_learn() -> None:
    torch.manual_seed(2)
    narrow = RockNet(RockNetConfig(widths=(8, 8, 16, 16, 16), decoder_width=8))
    with torch.no_grad():
        narrow.train()
        narrow(torch.randn(2, 3, 64, 64))  # running statistics away from their initial values
    narrow.eval()
    config = RockNetConfig(widths=(8, 12, 16, 24, 32), decoder_width=12)
    wide = widened(narrow, config).eval()
    assert wide.config == config and wide.head.in_channels == 12
    x = torch.randn(2, 3, 64, 64)
    with torch.inference_mode():
        assert torch.equal(narrow(x), wide(x))
    wide.train()
    wide(x).square().mean().backward()
    assert wide.head.weight.grad[:, 8:].abs().sum() > 0, "the zero weights from the new channels get gradients"
    with pytest.raises(ValueError, match="at least as wide"):
        widened(narrow, RockNetConfig(widths=(8, 8, 16, 16, 8), decoder_width=8))


def test_an_rgb_net_widened_to_take_depth_ignores_it_until_trained() -> None:
    torch.manual_seed(3)
    rgb = RockNet(RockNetConfig(widths=(8, 8, 16, 16, 16), decoder_width=8)).eval()
    rgbd = widened(rgb, RockNetConfig(in_channels=4, widths=(8, 8, 16, 16, 16), decoder_width=8)).eval()
    images = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    near, far = np.full((2, 64, 64), 1.5, np.float32), np.full((2, 64, 64), np.nan, np.float32)
    with torch.inference_mode():
        x = normalise(images)
        # Equal up to float round-off: a fourth input channel may change the convolution's summation order.
        torch.testing.assert_close(rgbd(normalise(images, near)), rgb(x), rtol=0, atol=1e-5)
        torch.testing.assert_close(rgbd(normalise(images, far)), rgb(x), rtol=0, atol=1e-5)
    rgbd.train()
    rgbd(normalise(images, near)).square().mean().backward()
    assert rgbd.s2[0].weight.grad[:, 3].abs().sum() > 0, "the depth's zero weights get gradients"


def test_depth_is_normalised_with_invalid_at_the_mean_and_outliers_clipped() -> None:
    depth = np.array([[[DEPTH_MEAN_M, np.nan], [DEPTH_MEAN_M + DEPTH_STD_M, 100.0]]], np.float32)
    x = normalise(np.zeros((1, 2, 2, 3), np.uint8), depth)
    assert x.shape == (1, 4, 2, 2)
    np.testing.assert_allclose(x[0, 3].numpy(), [[0.0, 0.0], [1.0, DEPTH_CLIP]], atol=1e-6)
    rgb = np.array([[[[0, 128, 255], [10, 20, 30]]]], np.uint8)
    x = normalise(rgb)
    assert x.shape == (1, 3, 1, 2) and x.dtype == torch.float32
    expected = (rgb[0, 0].astype(np.float32) - np.float32(IMAGE_MEAN)) / np.float32(IMAGE_STD)
    np.testing.assert_array_equal(x[0, :, 0].numpy(), expected.T)
    with pytest.raises(ValueError, match="in_channels must be 3"):
        RockNet(RockNetConfig(in_channels=1))


def test_save_load_and_model_wrapper(tmp_path: Path) -> None:
    torch.manual_seed(1)
    net = RockNet(RockNetConfig(widths=(8, 8, 16, 16, 16), decoder_width=8)).eval()
    path = tmp_path / "w.pt"
    size = save_model(path, net, {"seed": 1})
    assert size == path.stat().st_size
    loaded = load_model(path)
    assert loaded.config == net.config
    x = normalise(np.zeros((1, 64, 64, 3), np.uint8))
    with torch.inference_mode():
        assert torch.allclose(net(x), loaded(x), atol=1e-2)  # float16 storage
    model = RockNetModel(path)
    out = model.predict(np.zeros((2, 64, 64, 3), np.uint8), 0.75, 0.5)
    assert len(out) == 2 and out[0].labels.shape == (64, 64)
    with pytest.raises(ValueError, match="multiple of 32"):
        model.predict(np.zeros((1, 60, 60, 3), np.uint8), 0.75, 0.5)


def test_the_decoding_runs_on_one_torch_thread_and_the_count_is_restored(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "w.pt"
    save_model(path, RockNet(RockNetConfig(widths=(8, 8, 16, 16, 16), decoder_width=8)).eval(), {"seed": 1})
    model = RockNetModel(path, runtime="torch")
    threads_in_decode: list[int] = []

    def recording_decode(*args: object, **kwargs: object) -> list:
        threads_in_decode.append(torch.get_num_threads())
        return decode(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr("pipeline.rock_model.decode", recording_decode)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        model.predict(np.zeros((1, 64, 64, 3), np.uint8), 0.75, 0.5)
        assert threads_in_decode == [1]
        assert torch.get_num_threads() == 2
        with pytest.raises(RuntimeError), one_torch_thread():
            raise RuntimeError
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_weights_carry_their_input_size(tmp_path: Path) -> None:
    net = RockNet(RockNetConfig(widths=(8, 8, 16, 16, 16), decoder_width=8)).eval()
    path = tmp_path / "w.pt"
    save_model(path, net, {"seed": 1})
    model = RockNetModel(path)
    assert model.input_size is None and not model.fixed_input_size  # older weights: the parameters' size
    save_model(path, net, {"seed": 1, "input_size": 640})
    assert RockNetModel(path).input_size == 640


def test_the_onnx_runtime_computes_what_torch_does_and_its_export_is_cached(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    torch.manual_seed(2)
    net = RockNet(RockNetConfig(in_channels=4, widths=(8, 8, 16, 16, 16), decoder_width=8, mask_head=True)).eval()
    path = tmp_path / "w.pt"
    save_model(path, net, {"seed": 2})
    on_torch, on_ort = (RockNetModel(path, runtime=r) for r in ("torch", "onnxruntime"))
    assert (on_torch.runs_on, on_ort.runs_on) == ("torch on cpu", "onnxruntime on CPUExecutionProvider")
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (2, 96, 96, 3), dtype=np.uint8)
    depth = (2.5 + rng.random((2, 96, 96))).astype(np.float32)
    x = normalise(images, depth)
    with torch.inference_mode():
        np.testing.assert_allclose(on_ort.forward(x).numpy(), on_torch.forward(x).numpy(), atol=1e-4)
    a, b = (m.predict(images, 0.1, 0.5, depth) for m in (on_torch, on_ort))
    for i, j in zip(a, b, strict=True):
        assert np.array_equal(i.labels, j.labels) and np.allclose(i.scores, j.scores, atol=1e-5)
    cache = tmp_path / "cache"
    graph = cached_onnx_graph(path, on_torch.net, cache)
    (cached,) = cache.iterdir()
    assert cached.suffix == ".onnx" and cached.read_bytes() == graph  # no partial file left
    cached.write_bytes(b"kept")  # a second load reads the cache, not a new export
    assert cached_onnx_graph(path, on_torch.net, cache) == b"kept"
    monkeypatch.setattr("pipeline.rock_model.ONNX_CACHE_DIR", cache)
    with torch.inference_mode():  # the damaged graph kept is exported again
        np.testing.assert_allclose(RockNetModel(path).forward(x).numpy(), on_torch.forward(x).numpy(), atol=1e-4)
    assert cached.read_bytes() == graph
    with pytest.raises(ValueError, match="runtime"):
        RockNetModel(path, runtime="tensorrt")
