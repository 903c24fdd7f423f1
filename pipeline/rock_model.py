"""The image branch's rock instance segmenter: a small CenterNet-style network and its decoding to instance masks.

Why this design for rocks (cf. Rocky-CenterNet, which detects rocks by their centres): a rock is one compact blob,
so "where are the centres" plus "which centre does each rock pixel belong to" describes an instance fully, without
anchors, boxes or per-instance mask heads. The network predicts, at stride 4 of the square input:
- a centre heatmap (sigmoid): a Gaussian bump at each rock's interior centre (the mask pixel farthest from its
  boundary, which lies inside even a rock split in two by the arm); its peaks are the detections and their scores;
- a foreground logit: rock or not;
- a 2-vector per pixel: the offset from that pixel to its rock's centre, in units of OFFSET_SCALE_PX input pixels.
Decoding (Panoptic-DeepLab's grouping): peaks = local maxima of the heatmap over a (2 r + 1)^2 window that reach
the confidence threshold; the foreground and offsets are upsampled (bilinear) to the input resolution; each
foreground pixel votes for the centre its offset points to and joins the nearest confident peak within
`max_vote_distance_px` of that vote. Touching rocks are separated by the offsets, which change direction across the
contact line, not by a foreground gap.

With `RockNetConfig.mask_head`, each peak draws its own mask instead (CondInst's dynamic mask head): the network
also outputs a shared map of MASK_FEATURES mask features and its decoder features, from which a 1x1 controller makes,
at each peak only (`peak_params`), the DYNAMIC_PARAMS weights of three 1x1 layers; a peak's weights, applied to the
mask features and to each cell's coordinates relative to the peak, give its mask logits. Grouping by votes loses a
rock seen only as a sliver beside the rock on top of it (its pixels' offsets point at the neighbour's centre, so its
peak keeps a few pixels), where a mask drawn from the sliver's own peak need not. A second peak on a rock that draws
the rock's mask again is dropped as a duplicate by the masks' IoU (`mask_nms_iou`); one that draws only a part of it
(a rock the arm or another rock cuts in two) is not.

RGB-D weights (`RockNetConfig.in_channels` 4) also take the sensor depth registered to the image, letterboxed like
it (nearest pixel) and normalised to a fourth input channel: the image alone does not always show where a rock ends
and the one beside it begins when both have the same colour and texture, while the depth steps there.

The encoder is a plain VGG/ResNet-like stack (3x3 conv + BN + ReLU, stride 2 at each level, residual blocks at
1/8-1/32 and a dilated context block) with an FPN-style decoder back to 1/4; ~0.4 M parameters at the default
widths, ~0.7 GMAC at 480x480. The shipped weights are wider (`widened` from default-width ones: 16-160 channels,
decoder 48, ~1.2 M parameters), RGB-D and with the mask head; docs/experiments/segmenter.md has the runs that made
them. Batch norms are folded into the convolutions at load time (`fuse_batchnorm`).
"""

from __future__ import annotations

import copy
import hashlib
import io
import os
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pipeline.image_segmentation import PAPER_CONFIDENCE_THRESHOLD, Instances, onnx_session_options

OFFSET_SCALE_PX = 32.0  # offsets are predicted in units of this many input pixels
OUTPUT_STRIDE = 4
IMAGE_MEAN = (0.485 * 255, 0.456 * 255, 0.406 * 255)  # RGB normalisation of the input
IMAGE_STD = (0.229 * 255, 0.224 * 255, 0.225 * 255)
# Depth normalisation of RGB-D models, fixed like the RGB one (so that a random training crop sees the values the
# whole input does): about the sensor depth's median and spread inside the simulator's ROIs on the validation
# configs [m] (docs/experiments/segmenter.md has the figures).
DEPTH_MEAN_M = 2.9
DEPTH_STD_M = 0.5
DEPTH_CLIP = 4.0  # normalised depth is clipped to +-this (flying pixels, far background)
ONNX_CACHE_DIR = Path(__file__).resolve().parents[1] / ".cache" / "onnx"  # beside JAX's compiled kernels
INT8_WEIGHTS_KEY = "weights_sha256"  # an int8 graph's metadata entry naming the weights it was quantised from
Runtime = Literal["onnxruntime", "onnxruntime-int8", "torch"]


@dataclass(frozen=True)
class RockNetConfig:
    """Architecture of a RockNet (stored with its weights)."""

    in_channels: int = 3
    """3: RGB; 4: RGB and the sensor depth registered to it (RGB-D), normalised by `normalise`."""
    widths: tuple[int, int, int, int, int] = (16, 24, 48, 64, 96)
    """Channels at strides 2, 4, 8, 16 and 32."""
    decoder_width: int = 32
    """Channels of the decoder and heads at strides 4-16."""
    peak_radius: int = 2
    """Half-window of the heatmap's local-maximum test [output cells]: peaks closer than this merge."""
    max_vote_distance_px: float = 24.0
    """A foreground pixel joins the nearest peak only if its vote lands within this distance of it [input px]."""
    mask_head: bool = False
    """Whether each peak gets its own mask from a dynamic mask head (CondInst) instead of the offsets' votes."""
    mask_nms_iou: float = 0.5
    """With the mask head: a peak whose mask overlaps a higher peak's by more than this IoU is a duplicate."""

    @property
    def uses_depth(self) -> bool:
        """Whether the net takes the depth as its fourth input (RGB-D)."""
        return self.in_channels == 4


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class _Residual(nn.Module):
    def __init__(self, channels: int, dilation: int = 1) -> None:
        super().__init__()
        self.a = _conv(channels, channels, dilation=dilation)
        self.b = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation, bias=False), nn.BatchNorm2d(channels)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.b(self.a(x)))


MASK_FEATURES = 8  # channels of the mask head's shared feature map
MASK_HIDDEN = 8  # channels of the dynamic mask head's two hidden 1x1 layers
MASK_COORD_SCALE_PX = 64.0  # the dynamic head's relative coordinates are in units of this many input pixels
_DYNAMIC_SHAPES = (
    (MASK_HIDDEN, MASK_FEATURES + 2),
    (MASK_HIDDEN,),
    (MASK_HIDDEN, MASK_HIDDEN),
    (MASK_HIDDEN,),
    (1, MASK_HIDDEN),
    (1,),
)
DYNAMIC_PARAMS = sum(int(np.prod(shape)) for shape in _DYNAMIC_SHAPES)  # 169


def output_channels(config: RockNetConfig) -> int:
    """Channels of a RockNet's output: heatmap, foreground and offset (4), then with the mask head its shared mask
    features and the decoder features the controller turns into a peak's dynamic head parameters."""
    return 4 + (MASK_FEATURES + config.decoder_width if config.mask_head else 0)


def peak_params(
    output: torch.Tensor, controller: nn.Conv2d, b: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor
) -> torch.Tensor:
    """(B, output_channels, s, s) output of a net with the mask head, its 1x1 `controller` and (N,) cells (image,
    row, col) -> (N, DYNAMIC_PARAMS) the dynamic head's parameters there: the controller applied at those cells only,
    not as a convolution over the whole map, of which the few peaks need a handful of cells."""
    features = output[b, 4 + MASK_FEATURES :, rows, cols]  # (N, decoder_width)
    return F.linear(features, controller.weight.flatten(1), controller.bias)


def dynamic_mask_logits(features: torch.Tensor, params: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """CondInst's dynamic mask head. (N, F, h, w) shared mask features of each instance's image, (N, DYNAMIC_PARAMS)
    parameters predicted at each instance's peak and (N, 2) the peak's (row, col) cell -> (N, h, w) mask logits:
    three 1x1 layers (ReLU between) whose weights are that instance's own, applied to the features and to each
    cell's coordinates relative to the peak [MASK_COORD_SCALE_PX input px]."""
    n, _, h, w = features.shape
    rows = torch.arange(h, dtype=features.dtype, device=features.device)
    cols = torch.arange(w, dtype=features.dtype, device=features.device)
    scale = OUTPUT_STRIDE / MASK_COORD_SCALE_PX
    cells = cells.to(features.dtype)
    rel_x = ((cols[None, None, :] - cells[:, 1, None, None]) * scale).expand(n, h, w)
    rel_y = ((rows[None, :, None] - cells[:, 0, None, None]) * scale).expand(n, h, w)
    x = torch.cat([features, rel_x[:, None], rel_y[:, None]], dim=1).flatten(2)  # (N, F + 2, h w)
    weights = torch.split(params, [int(np.prod(shape)) for shape in _DYNAMIC_SHAPES], dim=1)
    for layer in range(3):
        weight = weights[2 * layer].reshape(n, *_DYNAMIC_SHAPES[2 * layer])
        x = torch.bmm(weight, x) + weights[2 * layer + 1][:, :, None]
        if layer < 2:
            x = F.relu(x)
    return x.reshape(n, h, w)


class RockNet(nn.Module):
    """(B, C, S, S) normalised RGB (and depth, C = 4) -> (B, output_channels, S/4, S/4): heatmap logit, foreground
    logit, offset (dx, dy) [, mask features, decoder features (`peak_params` turns them into a peak's mask head)]."""

    def __init__(self, config: RockNetConfig | None = None) -> None:
        super().__init__()
        config = config or RockNetConfig()
        self.config = config
        w2, w4, w8, w16, w32 = config.widths
        d = config.decoder_width
        if config.in_channels not in (3, 4):
            raise ValueError(f"RockNet: in_channels must be 3 (RGB) or 4 (RGB-D), got {config.in_channels}")
        self.s2 = _conv(config.in_channels, w2, 2)
        self.s4 = nn.Sequential(_conv(w2, w4, 2), _conv(w4, w4))
        self.s8 = nn.Sequential(_conv(w4, w8, 2), _Residual(w8))
        self.s16 = nn.Sequential(_conv(w8, w16, 2), _Residual(w16))
        self.s32 = nn.Sequential(_conv(w16, w32, 2), _Residual(w32, dilation=2))
        self.lat16 = nn.Conv2d(w16, d, 1)
        self.lat8 = nn.Conv2d(w8, d, 1)
        self.lat4 = nn.Conv2d(w4, d, 1)
        self.top = nn.Conv2d(w32, d, 1)
        self.smooth16 = _conv(d, d)
        self.smooth8 = _conv(d, d)
        self.smooth4 = _conv(d, d)
        self.head = nn.Conv2d(d, 4, 1)
        nn.init.constant_(self.head.bias, 0.0)
        with torch.no_grad():
            self.head.bias[0] = -2.19  # prior 0.1 on the heatmap (CenterNet)
        self.mask_features: nn.Module | None = None
        self.controller: nn.Conv2d | None = None
        if config.mask_head:
            self.mask_features = nn.Sequential(
                _conv(d, 2 * MASK_FEATURES), nn.Conv2d(2 * MASK_FEATURES, MASK_FEATURES, 1)
            )
            self.controller = nn.Conv2d(d, DYNAMIC_PARAMS, 1)
            nn.init.normal_(self.controller.weight, std=0.01)
            nn.init.constant_(self.controller.bias, 0.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c4 = self.s4(self.s2(x))
        c8 = self.s8(c4)
        c16 = self.s16(c8)
        c32 = self.s32(c16)
        p = self.top(c32)
        p = self.smooth16(self.lat16(c16) + F.interpolate(p, size=c16.shape[-2:], mode="nearest"))
        p = self.smooth8(self.lat8(c8) + F.interpolate(p, size=c8.shape[-2:], mode="nearest"))
        p = self.smooth4(self.lat4(c4) + F.interpolate(p, size=c4.shape[-2:], mode="nearest"))
        if self.mask_features is None:
            return self.head(p)
        return torch.cat([self.head(p), self.mask_features(p), p], dim=1)


def fuse_batchnorm(model: nn.Module) -> nn.Module:
    """Fold every Conv2d + BatchNorm2d pair of the nn.Sequentials into the convolution (inference only), in place."""
    for module in model.modules():
        if not isinstance(module, nn.Sequential):
            continue
        children = list(module.children())
        for i in range(len(children) - 1):
            conv, bn = children[i], children[i + 1]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
                fused = nn.Conv2d(
                    conv.in_channels,
                    conv.out_channels,
                    conv.kernel_size,
                    conv.stride,
                    conv.padding,
                    conv.dilation,
                    bias=True,
                )
                fused.weight.data = conv.weight.data * scale[:, None, None, None]
                fused.bias.data = (bias - bn.running_mean) * scale + bn.bias
                module[i] = fused
                module[i + 1] = nn.Identity()
    return model


def at_least_as_wide(config: RockNetConfig, base: RockNetConfig) -> bool:
    """Whether `config` has at least `base`'s channels at every level, in the decoder and at its input (so `widened`
    can grow `base` into it)."""
    new = (config.in_channels, *config.widths, config.decoder_width)
    old = (base.in_channels, *base.widths, base.decoder_width)
    return len(new) == len(old) and all(n >= o for n, o in zip(new, old, strict=True))


def widened(net: RockNet, config: RockNetConfig) -> RockNet:
    """`net` with the (wider or equal) channel counts of `config`, computing the same output: each old tensor fills
    the leading slice of the new one, the weights from new input channels into old output channels are zero and the
    new output channels start from the default initialisation. Training then grows the new channels from there, so
    a wider model is fine-tuned from a narrower one's weights instead of trained from scratch. A depth input added
    to an RGB net (in_channels 3 -> 4) is such a new input channel: it starts with no effect on the output."""
    old = net.config
    if not at_least_as_wide(config, old):
        raise ValueError(f"widened: {config} must be at least as wide as {old} at every level")
    wide = RockNet(config)
    state = {k: v.clone() for k, v in wide.state_dict().items()}
    with torch.no_grad():
        for name, value in net.state_dict().items():
            target = state[name]
            if target.ndim == 0:
                target.copy_(value)
                continue
            if target.ndim == 4:  # (out, in, k, k): new inputs must not reach the old outputs
                target[: value.shape[0], value.shape[1] :] = 0.0
            target[tuple(slice(0, n) for n in value.shape)] = value
    wide.load_state_dict(state)
    return wide


def normalise(images: np.ndarray, depth_m: np.ndarray | None = None) -> torch.Tensor:
    """(B, S, S, 3) uint8 RGB [and (B, S, S) float32 depth in metres, NaN invalid] -> (B, 3 [4], S, S) float32
    normalised tensor; invalid depth becomes 0 (the mean). Written channel by channel into one array, which costs
    less than torch's permute, cast and concatenation of the whole batch."""
    b, h, w, _ = images.shape
    x = np.empty((b, 3 if depth_m is None else 4, h, w), np.float32)
    for c in range(3):
        np.subtract(images[..., c], np.float32(IMAGE_MEAN[c]), out=x[:, c], dtype=np.float32)
        x[:, c] /= np.float32(IMAGE_STD[c])
    if depth_m is not None:
        d = np.clip((np.asarray(depth_m, np.float32) - DEPTH_MEAN_M) / DEPTH_STD_M, -DEPTH_CLIP, DEPTH_CLIP)
        x[:, 3] = np.nan_to_num(d, nan=0.0)
    return torch.from_numpy(x)


def _suppress_ties(
    rows: torch.Tensor, cols: torch.Tensor, heat: torch.Tensor, radius: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """(P,) cells that equal their window's maximum -> those left after greedy suppression (by decreasing score)
    of the ones within `radius` cells (Chebyshev) of a kept one. A max-pool test alone keeps every cell of a flat
    top (a saturated heatmap, whose plateau of 1s is the training target), i.e. several peaks per rock."""
    if len(rows) < 2:
        return rows, cols
    order = torch.argsort(heat[rows, cols], descending=True, stable=True)
    rows, cols = rows[order], cols[order]
    near = torch.maximum((rows[:, None] - rows[None]).abs(), (cols[:, None] - cols[None]).abs()) <= radius
    keep = torch.ones(len(rows), dtype=torch.bool)
    for i in range(len(rows)):  # over the few peaks above the threshold, not over pixels
        if keep[i]:
            keep[i + 1 :] &= ~near[i, i + 1 :]
    return rows[keep], cols[keep]


def _mask_nms(masks: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """(P, h, w) boolean masks by decreasing score -> (P,) which to keep: greedily, those whose IoU with every kept
    higher one is at most `iou_threshold` (two peaks on one rock predict the same mask)."""
    flat = masks.flatten(1).float()
    inter = flat @ flat.T
    area = flat.sum(1)
    iou = inter / (area[:, None] + area[None] - inter).clamp(min=1.0)
    keep = torch.ones(len(masks), dtype=torch.bool)
    for i in range(len(masks)):  # over the few peaks, not over pixels
        if keep[i]:
            keep[i + 1 :] &= iou[i, i + 1 :] <= iou_threshold
    return keep & (area > 0)


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """torch on one intra-op thread inside the block, as many as before after it. The decoding is many small ops,
    which cost more CPU in torch's thread pool than they save in time (docs/experiments/performance.md)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def decode(
    output: torch.Tensor,
    config: RockNetConfig,
    confidence_threshold: float,
    mask_threshold: float = 0.5,
    size: int | None = None,
    controller: nn.Conv2d | None = None,
) -> list[Instances]:
    """(B, output_channels, s, s) network output -> per image the instances at the input resolution (size = 4 s by
    default). Without the mask head, each foreground pixel joins the peak its offset votes for; with it (the net's
    `controller` then needed), each peak has its own mask, duplicates are suppressed (`mask_nms_iou`) and a pixel
    that several masks claim goes to the one whose logit is highest there."""
    if config.mask_head and controller is None:
        raise ValueError("decode: a RockNet with the mask head needs its controller")
    size = size or output.shape[-1] * OUTPUT_STRIDE
    heat = torch.sigmoid(output[:, 0:1])
    k = 2 * config.peak_radius + 1
    # The window's maximum by OpenCV's dilation (out-of-image cells count for nothing, as max_pool2d's implicit -inf
    # padding does): the same values as torch's max_pool2d, faster (docs/experiments/segmenter.md).
    window = np.ones((k, k), np.uint8)
    pooled = torch.from_numpy(np.stack([cv2.dilate(h, window) for h in heat[:, 0].numpy()]))[:, None]
    peaks = (pooled == heat) & (heat >= confidence_threshold)
    out = []
    for b in range(output.shape[0]):
        rows, cols = _suppress_ties(*torch.nonzero(peaks[b, 0], as_tuple=True), heat[b, 0], config.peak_radius)
        if config.mask_head:
            rows, cols, labels = _peak_mask_labels(output, b, rows, cols, controller, config, mask_threshold, size)
        centres = np.stack(
            [
                cols.numpy() * OUTPUT_STRIDE + (OUTPUT_STRIDE - 1) / 2,
                rows.numpy() * OUTPUT_STRIDE + (OUTPUT_STRIDE - 1) / 2,
            ],
            axis=1,
        ).astype(np.float32)
        if not config.mask_head:
            labels = _vote_labels(output[b], centres, config, mask_threshold, size)
        scores = heat[b, 0, rows, cols].numpy().astype(np.float32)
        out.append(Instances(labels, scores, centres.reshape(-1, 2)))
    return out


def _vote_labels(
    output: torch.Tensor, centres: np.ndarray, config: RockNetConfig, mask_threshold: float, size: int
) -> np.ndarray:
    """One image's (4, s, s) output and its peaks' (P, 2) centres [input px] -> the (size, size) label image of the
    foreground pixels whose offsets vote within `max_vote_distance_px` of a centre (label i + 1: peak i)."""
    labels = np.zeros((size, size), np.int32)
    # Foreground probability and offsets at the input resolution (align_corners=False: cell i covers pixels
    # [4 i, 4 i + 4), its centre at 4 i + 1.5).
    up = F.interpolate(output[None, 1:4], size=(size, size), mode="bilinear", align_corners=False)[0]
    ys, xs = torch.nonzero(torch.sigmoid(up[0]) >= mask_threshold, as_tuple=True)
    if len(centres) and len(ys):
        votes = torch.stack([xs.float(), ys.float()], 1) + up[1:3, ys, xs].T * OFFSET_SCALE_PX
        best, nearest = torch.cdist(votes, torch.from_numpy(centres)).min(dim=1)
        keep = best <= config.max_vote_distance_px
        labels[ys[keep].numpy(), xs[keep].numpy()] = nearest[keep].numpy() + 1
    return labels


def _peak_mask_labels(
    output: torch.Tensor,
    b: int,
    rows: torch.Tensor,
    cols: torch.Tensor,
    controller: nn.Conv2d,
    config: RockNetConfig,
    mask_threshold: float,
    size: int,
) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """Image `b` of the (B, C, s, s) output and its peaks (by decreasing score) -> the peaks left after mask NMS and
    the (size, size) label image of their masks (label i + 1: peak i)."""
    labels = np.zeros((size, size), np.int32)
    if len(rows) == 0:
        return rows, cols, labels
    features = output[b, 4 : 4 + MASK_FEATURES][None].expand(len(rows), -1, -1, -1)
    params = peak_params(output, controller, torch.full_like(rows, b), rows, cols)
    logits = dynamic_mask_logits(features, params, torch.stack([rows, cols], 1))
    threshold = float(np.log(mask_threshold / (1.0 - mask_threshold)))
    keep = _mask_nms(logits >= threshold, config.mask_nms_iou)
    rows, cols, logits = rows[keep], cols[keep], logits[keep]
    return rows, cols, owner_labels(logits, threshold, size)


def owner_labels(logits: torch.Tensor, threshold: float, size: int) -> np.ndarray:
    """(P, s, s) mask logits, by decreasing score -> the (size, size) label image of their bilinear upsampling
    (align_corners=False, size a multiple of s): each pixel the first peak whose upsampled logit is highest there
    (label i + 1: peak i), where that logit reaches `threshold`, else 0.

    A peak's logits are upsampled only over its cells that reach `threshold` and a cell around them: bilinear weights
    are convex, so elsewhere its upsampled logit is below `threshold` and can be no pixel's label. Upsampling every
    mask to the whole input took a third to a half of the decoding's time (docs/experiments/performance.md); the
    crops give the same labels."""
    n, h, w = logits.shape
    if size % h or size % w:
        raise ValueError(f"owner_labels: size {size} is not a multiple of the logits' {h}x{w}")
    sy, sx = size // h, size // w
    logits = logits.detach()
    labels = np.zeros((size, size), np.int32)
    best = np.full((size, size), -np.inf, np.float32)
    above = (logits >= threshold).numpy()
    for k in range(n):
        rows, cols = np.flatnonzero(above[k].any(axis=1)), np.flatnonzero(above[k].any(axis=0))
        if not len(rows):
            continue
        r0, r1 = max(int(rows[0]) - 1, 0), min(int(rows[-1]) + 2, h)
        c0, c1 = max(int(cols[0]) - 1, 0), min(int(cols[-1]) + 2, w)
        # The margin cell keeps the crop's own border clamping off the pixels that can reach the threshold.
        crop = logits[k, r0:r1, c0:c1][None, None]
        up = F.interpolate(crop, size=(sy * (r1 - r0), sx * (c1 - c0)), mode="bilinear", align_corners=False)
        window = np.s_[sy * r0 : sy * r1, sx * c0 : sx * c1]
        up = up[0, 0].numpy()
        higher = up > best[window]  # strictly: a tie stays with the earlier peak, as with torch's max
        best[window][higher] = up[higher]
        labels[window][higher] = k + 1
    labels[best < threshold] = 0
    return labels


def load_model_with_meta(path: Path, fuse: bool = True) -> tuple[RockNet, dict]:
    """A RockNet from a weights file, in eval mode (batch norms folded when `fuse`), and the `meta` written with it
    (epoch, seed, input_size, history, confidence_threshold). The file is a torch.save'd dict: "config" (the
    RockNetConfig as a dict), "state_dict" (floats as float16) and "meta"; workbench/train writes it."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    cfg = blob["config"]
    model = RockNet(RockNetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()}))
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in blob["state_dict"].items()})
    model.eval()
    return (fuse_batchnorm(model) if fuse else model), dict(blob.get("meta") or {})


def load_model(path: Path, fuse: bool = True) -> RockNet:
    """A RockNet from a weights file (`load_model_with_meta`), in eval mode (batch norms folded when `fuse`)."""
    return load_model_with_meta(path, fuse)[0]


def onnx_graph(net: RockNet, in_channels: int) -> bytes:
    """The network's forward pass as an ONNX graph (batch and input side left free), exported by torch's
    TorchScript-based exporter; the decoding stays in torch, which the graph's output feeds."""
    buffer = io.BytesIO()
    example = torch.zeros(1, in_channels, 64, 64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's notes on tracing a module in eval mode
        torch.onnx.export(
            net,
            (example,),
            buffer,
            input_names=["input"],
            output_names=["output"],
            dynamic_axes={"input": {0: "batch", 2: "height", 3: "width"}, "output": {0: "batch", 2: "h", 3: "w"}},
            opset_version=17,
            dynamo=False,
        )
    return buffer.getvalue()


def weights_digest(path: Path) -> str:
    """The SHA-256 of a weights file: what an int8 graph records as the weights it was quantised from."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def int8_graph_path(weights: Path) -> Path:
    """Where the int8 graph of the weights at `weights` lives: beside them, as `<stem>.int8.onnx`."""
    return Path(weights).with_name(Path(weights).stem + ".int8.onnx")


def int8_session(weights: Path, options: Any = None, providers: Sequence[str] | None = None) -> Any:
    """An onnxruntime session of the int8 graph beside `weights` (`workbench quantise-segmenter` writes it), checked
    to be quantised from those very weights: a graph of other weights would run silently with the wrong numbers."""
    graph_path = int8_graph_path(weights)
    if not graph_path.is_file():
        raise FileNotFoundError(
            f"image_segmentation.runtime onnxruntime-int8: {graph_path} does not exist; "
            f"run `workbench quantise-segmenter --weights {weights}` to make it"
        )
    import onnxruntime as ort

    session = ort.InferenceSession(graph_path.read_bytes(), options, providers=providers)
    if session.get_modelmeta().custom_metadata_map.get(INT8_WEIGHTS_KEY) != weights_digest(weights):
        raise ValueError(
            f"image_segmentation.runtime onnxruntime-int8: {graph_path} was quantised from other weights than "
            f"{weights}; run `workbench quantise-segmenter --weights {weights}` again"
        )
    return session


def cached_onnx_graph(path: Path, net: RockNet, cache_dir: Path, refresh: bool = False) -> bytes:
    """`onnx_graph` of the weights at `path`, kept in `cache_dir` under the weights' and torch's digest: exporting
    takes seconds on a loaded machine, reading the kept graph milliseconds. Written atomically; `refresh` exports
    again over a kept graph (one onnxruntime could not load)."""
    digest = hashlib.sha256(Path(path).read_bytes() + torch.__version__.encode()).hexdigest()[:16]
    cached = cache_dir / f"rocknet-{digest}.onnx"
    if cached.is_file() and not refresh:
        return cached.read_bytes()
    graph = onnx_graph(net, net.config.in_channels)
    cache_dir.mkdir(parents=True, exist_ok=True)
    partial = cached.with_suffix(f".{os.getpid()}.part")
    partial.write_bytes(graph)
    os.replace(partial, cached)
    return graph


class RockNetModel:
    """A RockNet as the image branch's InstanceModel: any input size that is a multiple of 32, by default the one its
    weights record (their meta's "input_size"; weights without one: the parameters', or the paper's). RGB-D
    weights (in_channels 4) take the depth too. `runtime` "onnxruntime" runs the network's forward pass as its ONNX
    export with onnxruntime's graph optimisations (faster on a CPU, docs/experiments/performance.md);
    "onnxruntime-int8" the int8 graph kept beside the weights (`int8_session`), faster again; "torch" runs it in
    torch. `providers` are onnxruntime's execution providers, `torch_device` torch's device (pipeline/devices.py);
    the decoding runs on the CPU either way."""

    fixed_input_size = False

    def __init__(
        self,
        path: Path,
        num_threads: int | None = None,
        runtime: Runtime = "onnxruntime",
        providers: Sequence[str] = ("CPUExecutionProvider",),
        torch_device: str = "cpu",
    ) -> None:
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        self.net, meta = load_model_with_meta(path)
        self.torch_device = torch_device
        # The decoding (the mask head's controller with it) runs on the CPU, torch's forward pass on `torch_device`.
        on_device = runtime == "torch" and torch_device != "cpu"
        self._forward_net = copy.deepcopy(self.net).to(torch_device) if on_device else self.net
        self.confidence_threshold = float(meta.get("confidence_threshold", PAPER_CONFIDENCE_THRESHOLD))
        self.input_size = int(meta["input_size"]) if meta.get("input_size") else None
        self.uses_depth = self.net.config.uses_depth
        self.runtime = runtime
        self._session = None
        if runtime in ("onnxruntime", "onnxruntime-int8"):
            import onnxruntime as ort

            options = onnx_session_options(num_threads)

            def session(refresh: bool) -> ort.InferenceSession:
                graph = cached_onnx_graph(path, self.net, ONNX_CACHE_DIR, refresh)
                return ort.InferenceSession(graph, options, providers=list(providers))

            if runtime == "onnxruntime-int8":
                self._session = int8_session(path, options, list(providers))
            else:
                try:
                    self._session = session(refresh=False)
                except Exception:  # a damaged kept graph (onnxruntime raises its own, unexported, error types)
                    self._session = session(refresh=True)
        elif runtime != "torch":
            raise ValueError(
                f"RockNetModel: runtime must be 'onnxruntime', 'onnxruntime-int8' or 'torch', got {runtime!r}"
            )

    @property
    def runs_on(self) -> str:
        """What runs the network, on what: torch's device, or the execution providers onnxruntime's session took
        (it leaves out, with a logged error, a provider that fails to load)."""
        if self._session is None:
            return f"torch on {self.torch_device}"
        return f"{self.runtime} on {', '.join(self._session.get_providers())}"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, S, S) normalised input -> the network's (B, output_channels, S/4, S/4) output."""
        if self._session is None:
            return self._forward_net(x.to(self.torch_device)).cpu()
        return torch.from_numpy(self._session.run(None, {"input": x.numpy()})[0])

    def predict(
        self,
        inputs: np.ndarray,
        confidence_threshold: float,
        mask_threshold: float,
        depth_m: np.ndarray | None = None,
    ) -> list[Instances]:
        """(B, S, S, 3) uint8 RGB [, (B, S, S) float32 depth, which RGB-D weights need] -> per input its instances
        at (S, S)."""
        if inputs.shape[1] % 32 or inputs.shape[2] % 32:
            raise ValueError(f"RockNet: input side must be a multiple of 32, got {inputs.shape[1:3]}")
        if self.uses_depth and (depth_m is None or depth_m.shape != inputs.shape[:3]):
            got = None if depth_m is None else depth_m.shape
            raise ValueError(f"RockNet: RGB-D weights need depth of shape {inputs.shape[:3]}, got {got}")
        with torch.inference_mode():
            out = self.forward(normalise(inputs, depth_m if self.uses_depth else None))
            with one_torch_thread():
                return decode(
                    out, self.net.config, confidence_threshold, mask_threshold, inputs.shape[1], self.net.controller
                )
