"""An exported RTMDet-Ins model (the paper's segmenter) as the image branch's InstanceModel, run with onnxruntime.

The layout is mmdeploy's for RTMDet-Ins (`instance-seg_onnxruntime` deploy configs, end2end.onnx):
- input  `input`: (1, 3, S, S) float32, the letterboxed image normalised by the model's data preprocessor (RTMDet:
  BGR channel order, mean (103.53, 116.28, 123.675), std (57.375, 57.12, 58.395); the defaults here);
- output `dets`: (1, N, 5) float32 boxes (x1, y1, x2, y2) in input pixels and a score;
- output `labels`: (1, N) int class ids;
- output `masks`: (1, N, H, W) float32 mask probabilities (or logits, or bool) at the input size or a fraction of it.
Outputs are taken by name when the graph has these names, else by position (dets, labels, masks). Each mask is
resized to the input, thresholded, kept inside its box, and masks are painted by increasing score so that the most
confident instance owns a pixel claimed by several.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from pipeline.image_segmentation import PAPER_CONFIDENCE_THRESHOLD, Instances, onnx_session_options

RTMDET_MEAN_BGR = (103.53, 116.28, 123.675)
RTMDET_STD_BGR = (57.375, 57.12, 58.395)


class OnnxRTMDetIns:
    """`OnnxRTMDetIns(path)`: an InstanceModel over the ONNX graph at `path`.

    `classes`: the class ids that are rocks (default: all). `bgr`: the graph takes BGR (RTMDet's configs do); `mean`
    and `std` in that channel order. `providers`: onnxruntime's execution providers (pipeline/devices.py).
    """

    def __init__(
        self,
        path: Path,
        classes: Sequence[int] | None = None,
        bgr: bool = True,
        mean: Sequence[float] = RTMDET_MEAN_BGR,
        std: Sequence[float] = RTMDET_STD_BGR,
        num_threads: int | None = None,
        providers: Sequence[str] = ("CPUExecutionProvider",),
    ) -> None:
        import onnxruntime as ort

        options = onnx_session_options(num_threads)
        self.session = ort.InferenceSession(str(path), options, providers=list(providers))
        inp = self.session.get_inputs()[0]
        self._input_name = inp.name
        shape = list(inp.shape)
        if len(shape) != 4:
            raise ValueError(f"{path}: expected a (B, 3, H, W) input, got shape {shape}")
        h, w = shape[2], shape[3]
        if isinstance(h, int) and isinstance(w, int) and h != w:
            raise ValueError(f"{path}: expected a square input, got {h}x{w}")
        self.input_size = h if isinstance(h, int) else None
        self.fixed_input_size = self.input_size is not None
        self.confidence_threshold = PAPER_CONFIDENCE_THRESHOLD
        self.uses_depth = False  # RTMDet-Ins is an RGB model
        self._fixed_batch = shape[0] if isinstance(shape[0], int) else None
        names = [o.name for o in self.session.get_outputs()]
        if len(names) < 3:
            raise ValueError(f"{path}: expected outputs dets, labels, masks, got {names}")
        wanted = ("dets", "labels", "masks")
        self._outputs = list(wanted) if all(n in names for n in wanted) else names[:3]
        self.classes = None if classes is None else {int(c) for c in classes}
        self.bgr = bgr
        self.mean = np.asarray(mean, np.float32).reshape(1, 3, 1, 1)
        self.std = np.asarray(std, np.float32).reshape(1, 3, 1, 1)

    def _run(self, inputs: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        x = inputs[..., ::-1] if self.bgr else inputs
        x = (np.ascontiguousarray(x.transpose(0, 3, 1, 2)).astype(np.float32) - self.mean) / self.std
        chunk = self._fixed_batch or len(x)
        out = []
        for start in range(0, len(x), chunk):
            dets, labels, masks = self.session.run(self._outputs, {self._input_name: x[start : start + chunk]})
            out += list(zip(dets, labels, masks, strict=True))
        return out

    @property
    def runs_on(self) -> str:
        """The execution providers onnxruntime's session took (a provider that fails to load is left out)."""
        return f"onnxruntime on {', '.join(self.session.get_providers())}"

    def predict(self, inputs: np.ndarray, confidence_threshold: float, mask_threshold: float) -> list[Instances]:
        """(B, S, S, 3) uint8 RGB -> per input its instances at (S, S)."""
        size = inputs.shape[1]
        result = []
        for dets, labels, masks in self._run(inputs):
            dets = np.asarray(dets, np.float32).reshape(-1, 5)
            labels = np.asarray(labels).reshape(-1)
            keep = dets[:, 4] >= confidence_threshold
            if self.classes is not None:
                keep &= np.isin(labels, list(self.classes))
            index = np.flatnonzero(keep)
            index = index[np.argsort(dets[index, 4], kind="stable")]  # increasing score: the best painted last
            out = np.zeros((size, size), np.int32)
            scores, centres = [], []
            for i in index:
                mask = self._mask(np.asarray(masks[i]), size, mask_threshold)
                x1, y1, x2, y2 = dets[i, :4]
                box = np.zeros_like(mask)
                r0, r1 = max(0, int(np.floor(y1))), min(size, int(np.ceil(y2)) + 1)
                c0, c1 = max(0, int(np.floor(x1))), min(size, int(np.ceil(x2)) + 1)
                box[r0:r1, c0:c1] = True
                mask &= box
                if not mask.any():
                    continue
                scores.append(dets[i, 4])
                centres.append(((x1 + x2) / 2, (y1 + y2) / 2))
                out[mask] = len(scores)
            # Renumber by decreasing score (label 1 = the most confident), as RockNet's decoding does.
            n = len(scores)
            relabel = np.zeros(n + 1, np.int32)
            relabel[1:] = np.arange(n, 0, -1)
            result.append(
                Instances(
                    relabel[out],
                    np.asarray(scores[::-1], np.float32),
                    np.asarray(centres[::-1], np.float32).reshape(-1, 2),
                )
            )
        return result

    @staticmethod
    def _mask(mask: np.ndarray, size: int, threshold: float) -> np.ndarray:
        """One (H, W) output mask -> (size, size) bool at the input resolution."""
        if mask.dtype == bool or np.issubdtype(mask.dtype, np.integer):
            m = mask.astype(np.uint8)
            if m.shape != (size, size):
                m = cv2.resize(m, (size, size), interpolation=cv2.INTER_NEAREST)
            return m > 0
        m = mask.astype(np.float32)
        if m.min(initial=0.0) < 0.0 or m.max(initial=0.0) > 1.0:
            m = 1.0 / (1.0 + np.exp(-m))  # logits
        if m.shape != (size, size):
            m = cv2.resize(m, (size, size), interpolation=cv2.INTER_LINEAR)
        return m >= threshold
