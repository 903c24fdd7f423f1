"""`workbench train-segmenter`: the image branch's rock segmenter (pipeline/rock_model.py) trained from simulator
images or from a user's COCO instance dataset.

Data. `generate_sim_dataset` renders simulator scenes (seeded configs of 0-10 rocks; hammer parked, sweeping over
the grate or striking; both cameras; the lighting varies with the seed) into a COCO dataset: PNG images plus one
`annotations.json` whose masks are compressed RLE from the simulator's per-pixel rock ids, each image carrying its
camera name and ROI as extra keys, and its sensor depth (registered to it, noise and all) as a 16-bit PNG in mm
named by a "depth_file" key. `load_coco` reads that and any user dataset in COCO instance format (polygons,
compressed or uncompressed RLE; depth where its images have that key); the loader is the one path into training.

Training. Each sample is its image's ROI (jittered in position and scale), cropped, resized with the aspect ratio
kept and padded to the model input (the pipeline's exact preprocessing), flipped and colour-jittered; an RGB-D
model's depth (`--depth`) is cropped with it (nearest pixel), flipped with it, offset and scaled a little and
given random holes. Losses: the CenterNet focal loss on the centre heatmap, BCE + Dice on the foreground, L1 on the
offsets to the instance centre (pipeline/rock_model.py). Adam, cosine learning rate; the validation split reports mask
AP50 and the exact-count rate after every epoch; the best epoch (by validation AP50, then loss) is written.

The shipped weights (pipeline/assets/rock_segmenter.pt) were made in seven runs. The first five trained the default
widths (~0.4 M parameters), all on the simulator datasets of the default seeds (120 training configs, seeds 100-219:
1056 images; 16 validation configs, seeds 900-915: 160 images; rendered once into the data folder in 19.3 min):

    workbench train-segmenter --seed 0 --epochs 12 --crop 256
        stopped after its epoch 3 (the best so far, written as it ended): 10.1 min
    workbench train-segmenter --seed 0 --init <those weights> --epochs 5 --crop 256 --lr 0.002
        best epoch 5 (validation mask AP50 0.20 at the 0.75 confidence threshold): 18.7 min
    workbench train-segmenter --seed 1 --init <those weights> --epochs 8 --crop 256 --lr 0.002
        best epoch 8 (validation mask AP50 0.53 at 0.75): 9.4 min
    workbench train-segmenter --seed 2 --init <those weights> --epochs 22 --crop 256 --lr 0.002
        best epoch 16 (validation mask AP50 0.83 at 0.75): 18.5 min
    workbench train-segmenter --seed 3 --init <those weights> --epochs 30 --crop 256 --lr 0.0015
        best epoch 29 (validation mask AP50 0.88 at 0.75): 36.2 min; then the confidence threshold was chosen on
        the validation split (`choose_threshold`, which the command now runs at its end): 0.5 (AP50 0.93, exact
        count 71.9 %; at 0.75: 0.88 and 58.8 %)

on 2 CPU cores shared with other jobs (1-min load average 4-7 during the first two runs, ~1.5-2 during the last
three: an epoch took ~50 s unloaded, 400 s loaded). Training time in all: 93 min, 112 min with the data. On held-out
seeds 1000-1007 (`workbench eval segmentation --branch img --configs 8 --frames 8`) they give mask AP50 0.92 (left
0.95, right 0.90; the fourth run's weights at 0.75: 0.84).
After the second run the heatmap's peaks were under-confident (many true rocks peaked between 0.5 and the paper's
0.75: validation AP50 0.84 at 0.5, 0.20 at 0.75); the validation AP50 rose with more epochs. (10
epochs from scratch on 192x192 crops learned far slower: heatmap loss ~1.8 after 5 epochs against 0.86 after 3 on
256x256 crops.) Evaluation seeds are >= 1000.
Two further fine-tunes of these weights were not shipped: more epochs (seed 4, 40 epochs, lr 0.0015) and twice the
data (`--sim-configs 240 --seed 5 --epochs 22 --lr 0.0015`: 33.6 min, validation AP50 0.93, exact count 73.8 %).
On seeds 1000-1029 (30 configs x 10 frames) the second counted 1/2/3/5/7 rocks exactly in 99.0/99.3/96.7/85.3/69.0
% of frames against these weights' 99.0/98.7/93.3/85.0/74.3 %: better with few rocks, worse with seven.
Three more fine-tunes of these weights, judged on rocks-7 seeds 920-959 (20 + 20 configs x 2 frames, seeds no run
trains or evaluates on; these weights: 27 + 38 of 80 frames counted exactly), were not shipped either: the 1120
images of the 240 configs that hold >= 5 rocks (8 epochs, lr 0.001: 29 + 37 at threshold 0.6); 384 x 384 crops for
more context (5 epochs, lr 0.001: 27 + 38), then 10 epochs more (26 + 37). Merges fall and splits rise, or neither.
Input size: the fifth run's weights run at the 480 they were trained at (they record no `input_size`), though a
larger input was tried (`image_segmentation.input_size` in `--params P`). On rocks-7 seeds 920-979 (`workbench eval
segmentation --branch img --rocks 7 --configs 60 --frames 1 --seed-base 920 --params P`) 480 / 576 / 640 / 704
counted 46 / 48 / 51 / 44 of 60 frames exactly: at 640 a small rock beside a big one was merged with it less often
(frames with a merge 28 % -> 15 %). On the held-out seeds (`--configs 30 --frames 4`, seeds 1000-1029) that did not
hold: 640 counted 98.3 / 99.2 / 96.7 / 86.7 / 75.0 % of frames exactly for 1 / 2 / 3 / 5 / 7 rocks against 480's
98.3 / 97.5 / 93.3 / 89.2 / 75.8 % (mask AP50 0.95 against 0.93), and its model takes ~1.5x as long (24.8 against
16.6 ms per image), so the poses output ran at 10.2 / 10.7 Hz with the branch against 10.8 / 12.1 Hz at 480
(`workbench bench --image-branch`, 200 frames). A fine-tune at 640 (`--init <these> --input-size 640 --crop 320
--epochs 8 --lr 0.001 --seed 6`: 35 min, validation AP50 0.92, exact count 70.0 %) counted rocks-7 seeds 920-979
exactly in 44 of 60 frames only. Neither is shipped.
The last two runs widened the fifth run's weights (the file shipped until commit 9eee235; `widened`: the same output
at the start) and fine-tuned them:

    workbench train-segmenter --init <the fifth run's weights> --widths 16 32 64 128 160 --decoder-width 48
        --epochs 14 --crop 256 --lr 0.0015 --seed 7
        best epoch 14 (validation AP50 0.88 at 0.75; 0.93 and exact count 72.5 % at 0.5): 12.5 min
    workbench train-segmenter --init <those weights> --sim-configs 240 --epochs 16 --crop 256 --lr 0.0007 --seed 8
        best epoch 14 (validation AP50 0.89 at 0.75), validation loss 0.50 against the fifth run's 0.55; threshold
        chosen 0.6 (AP50 0.93, exact count 71.9 %): 29.5 min. The 240 configs are seeds 100-339 (2072 images,
        rendered into the data folder once).

These weights (shipped until the RGB-D ones below): ~1.2 M parameters, 20.0 against 14.9 ms per image at 480
(`infer_masks`, 2 threads, interleaved). On the held-out seeds 1000-1029 (`workbench eval segmentation --branch img
--configs 30 --frames 4`) they count 1 / 2 / 3 / 5 / 7 rocks exactly in 99.2 / 97.5 / 96.7 / 93.3 / 80.0 % of
frames (the fifth run's: 98.3 / 97.5 / 93.3 / 89.2 / 75.8 %), mask AP50 0.95 (0.93); on rocks-7 and rocks-5 seeds
920-979 (60 x 1) 47 and 57 of 60 (46 and 53). The widened weights after the first of the two runs alone counted
rocks-7 seeds 920-979 exactly in only 43 of 60: the gain needs the second run's data and lower learning rate.
A further fine-tune of these weights (`--init <them> --sim-configs 240 --epochs 14 --crop 256 --lr 0.0005
--seed 9`: 31.1 min; validation loss 0.475, exact count 74.4 % at 0.6) did not count better on the held-out seeds:
99.2 / 96.7 / 96.7 / 92.5 / 77.5 %, mask AP50 0.95. Not shipped.
The shipped weights are RGB-D: the same network with the sensor depth as a fourth input, widened from the RGB
weights above (the depth's weights start at zero, so training starts from their output) and fine-tuned in two runs
on the 240 configs, rendered again with their depth (2 processes of 120 configs: 12 min):

    workbench train-segmenter --init <the RGB weights> --depth --sim-configs 240 --epochs 16 --crop 256 --lr 0.001
        --seed 10
        best epoch 14 (validation AP50 0.92 at 0.75), validation loss 0.38 against the RGB weights' 0.50; threshold
        chosen 0.4 (AP50 0.95, exact count 88.8 % against the RGB weights' 71.9 %): 36.5 min
    workbench train-segmenter --init <those weights> --sim-configs 240 --epochs 10 --crop 256 --lr 0.0005 --seed 11
        best epoch 10 (validation AP50 0.92 at 0.75), validation loss 0.36; threshold chosen 0.4 (AP50 0.95, exact
        count 87.5 %): 26.4 min

The second run was chosen over the first on rocks-5 and rocks-7 seeds 920-979 (60 x 1, `workbench eval segmentation
--branch img --rocks 5 7 --configs 60 --frames 1 --seed-base 920 --params P`): 58 and 54 of 60 frames counted
exactly against 56 and 53 (the RGB weights: 57 and 47). On the held-out seeds 1000-1029 (30 x 4) the first run's
weights counted 1 / 2 / 3 / 5 / 7 rocks exactly in 99.2 / 97.5 / 100.0 / 95.0 / 92.5 % of frames, and the shipped
(second run's) weights in 98.3 / 95.8 / 100.0 / 95.8 / 92.5 %, both with mask AP50 0.98 (the RGB weights': 0.95);
with the fusion's confirmation of weak detections (`image_segmentation.confirm_below` 0.6, added later) the shipped
weights count 98.3 / 95.8 / 100.0 / 96.7 / 92.5 %, and with the fusion distance raised from 0.12 to 0.15 m (later
still; `image_segmentation.fusion_distance_m`) 100.0 / 99.2 / 100.0 / 96.7 / 92.5 %. These scenes are MuJoCo 4.1.0's
(constraints.txt): 4.2.0 settles the rocks elsewhere, and the figures move with them.
At 7 rocks their average count is 6.92 on the held-out seeds (precision 0.99, recall 0.98) but 7.05 on seeds
920-979: splits are now about as common as merges and misses. Per image they take 37.6 / 41.2 ms against the RGB
weights' 34.8 / 34.8 ms (`infer_masks`, 2 threads, interleaved, two runs on a slower VM than the figures above).
A fifth input was tried for the 7-rock merges and not kept (commit bd25498 has the code, reverted after it): the
depth's relief, its difference from its Gaussian average over 12 input px in units of 2 cm, where the crease
between two touching rocks stands out (the normalised depth's unit is 0.5 m). The shipped weights widened to take it
(`--init <them> --relief --sim-configs 240 --epochs 12 --crop 256 --lr 0.001 --seed 12`: 31 min; validation loss
0.347 against 0.364, exact count 90.0 % at the threshold chosen, 0.3, against 87.5 %) counted rocks-5 and rocks-7
seeds 920-979 (60 x 1) exactly in 58 and 56 of 60 frames against the shipped weights' 59 and 55 in the same run,
at 36.8 against 32.7 ms per image; both merged rocks in 13.3 % of the rocks-7 frames. One such merge of the shipped
weights (seed 928, both cameras) is a rock lying partly under another, seen as a crescent around it: it gets no
centre peak of its own, though its colour and texture differ from the other's.
Weighting such rocks in training did not help either (commit 495738f has the code, reverted after it): each rock's
heatmap positives and offsets weighted by 1 + 4 x the share of its boundary along a rock at least 1 cm closer to the
camera (5 % of the training rocks have a share above 0.3; the crescent of seed 928 has 0.36). The shipped weights
fine-tuned that way (`--init <them> --occlusion-gain 4 --sim-configs 240 --epochs 12 --crop 256 --lr 0.001
--seed 13`: 35 min; validation loss 0.358, exact count 90.0 % at the threshold chosen, 0.3) counted rocks-5 and
rocks-7 seeds 920-979 (60 x 1) exactly in 58 and 53 of 60 frames (the same at threshold 0.4) against the shipped
weights' 59 and 55; the crescent's heatmap peak, 0.31 with the shipped weights, rose to 0.49 after 2 epochs and fell
to 0.24 by the best epoch, 11, its pixels' offsets still pointing at the rock on top of it.
Nor did more capacity: the shipped weights widened to `--widths 16 32 64 192 256 --decoder-width 64` (~2.65 M
parameters, 5.4 MB) and fine-tuned (`--sim-configs 240 --epochs 12 --crop 256 --lr 0.001 --seed 14`: 41 min;
validation loss 0.352, exact count 84.4 % at the threshold chosen, 0.4) counted the same seeds exactly in 57 and 52
of 60 frames, at 45.7 ms per image (the eval's median).
Nor did weighting small instances, for the slivers of rocks under others that the 7-rock counts miss (130-270 px
on the held-out and selection seeds; `workbench eval segmentation --branch img`, "unm. px"; not committed): the
heatmap positives and offset cells of each instance under 400 input px weighted 5 x. The shipped weights fine-tuned
that way (`--init <them> --sim-configs 240 --epochs 8 --crop 256 --lr 0.001 --seed 15`: 23.5 min, data rendered in
2 processes in 12 min; threshold chosen 0.4: validation AP50 0.97, exact count 91.9 %, against 0.95 and 87.5 % in
the shipped weights' own record) counted the selection seeds (`--seed-base 920 --frames 4`, rocks-7 60 configs,
rocks-5 30) exactly in 208 of 240 and 112 of 120 frames, against the shipped weights' 210 and 116 (the same frames,
from a dump of their detections): the average counts rose to 7.00 and 5.07, more rocks split.
Nor did drawing the images that hold such slivers more often, with the epoch chosen by the validation exact count
(not committed): each training image drawn, with replacement, with weight 1 + 2 x its instances of 80-400 px (at
most two; 559 of the 2072 images hold one), and the epoch written the one with the best exact count at 0.4, then
AP50. The shipped weights fine-tuned that way (`--init <them> --sim-configs 240 --epochs 8 --crop 256 --lr 0.001
--seed 16`: 20.2 min; best epoch 6; threshold chosen 0.4: validation AP50 0.97, exact count 95.9 %, against the
shipped weights' 0.97 and 90.5 % on the same 148 validation images) counted the selection seeds (`--seed-base 920
--frames 4`) exactly in 215 of 240 rocks-7 frames and 112 of 120 rocks-5 frames, against the shipped weights' 210
and 116 in the same session. Short of the bar set before the run (6 more at rocks-7, none fewer at rocks-5), it was
not run on the held-out seeds. Its average counts, 7.00 and 5.00 (shipped: 6.99 and 5.03), moved little: the
validation split's gain did not carry over to the selection seeds.
Those slivers have a heatmap peak but few pixels: their pixels' offsets vote for the neighbour's centre. A dynamic
mask head (CondInst; `--mask-head`, pipeline/rock_model.py) gives each peak its own mask instead. Two runs:

    workbench train-segmenter --init <the RGB-D weights above> --mask-head --mask-interior-samples 0
        --sim-configs 240 --epochs 8 --crop 256 --lr 0.001 --seed 17
        the head trained at the heatmap's positive cells only; best epoch 7 (validation AP50 0.93 at 0.75); threshold
        chosen 0.5 (AP50 0.98, exact count 93.9 %): 29.3 min
    workbench train-segmenter --init <those weights> --sim-configs 240 --epochs 6 --crop 256 --lr 0.0007 --seed 18
        the head also trained at ~8 random cells of each rock (`--mask-interior-samples`), so that a second peak on a
        rock draws the whole rock and mask NMS drops it; best epoch 6 (0.93 at 0.75); threshold chosen 0.5 (AP50 0.98,
        exact count 91.9 %): 31.2 min

The second run's weights are shipped. Chosen on the selection seeds (`--seed-base 920`: rocks-7 60 configs x 4
frames, rocks-5 x 2, rocks-3 x 1; from a dump of the branch's labelled clouds, re-fused offline for each fusion
setting): with no confirmation of weak detections (`image_segmentation.confirm_below` 0, which they now ship with)
they count 212 of 240, 117 of 120 and 60 of 60 frames exactly and the first run's 216, 114 and 59; at 0.6, 210,
115 and 59 and the first run's 209, 116 and 59; the RGB-D weights above, at their 0.6, 210 of 240 and 116 of 120
(rocks-7, rocks-5). The slivers of rocks under others (973, 977) now have masks of their own; the splits and the
merges of rocks lying partly under another are left. Trained at the positive cells only, a second peak on a rock
drew a fragment; trained at its interior cells too, it still does where the rock's visible part is cut in two (949,
955, 961, 969), and mask NMS cannot drop a fragment. On the
held-out seeds 1000-1029 (`workbench eval segmentation --branch img --configs 30 --frames 4`) they count 1 / 2 / 3 / 5
/ 7 rocks exactly in 100.0 / 99.17 / 100.0 / 97.50 / 95.00 % of frames (the RGB-D weights above: 100.0 / 99.17 /
100.0 / 96.67 / 92.50 %), mask AP50 0.98 (0.98), 50.6 ms per image (the eval's median); `infer_masks`-like
batches of 2, 2 threads, interleaved: 32.6 against 25.8 ms per image.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from pipeline.image_segmentation import Letterbox
from workbench.bag_messages import metres_to_millimetres, millimetres_to_metres

if TYPE_CHECKING:
    from pipeline.rock_model import RockNetConfig

DEFAULT_DATA_DIR = Path("/tmp/hammer_workbench/segmenter_data")
TRAIN_SEEDS = (100, 220)  # [first, last) simulator seeds of the training configs
VAL_SEEDS = (900, 916)  # validation configs; evaluation uses seeds >= 1000
ROCK_CATEGORY = {"id": 1, "name": "rock", "supercategory": "rock"}


# ---------------------------------------------------------------------------------------------------------------
# COCO masks: run-length encoding (column-major, runs alternate 0s and 1s starting with 0s) and polygons.


def rle_encode(mask: np.ndarray) -> list[int]:
    """(H, W) bool -> uncompressed COCO RLE counts (column-major runs, the first run counts zeros)."""
    flat = np.asarray(mask, bool).ravel(order="F")
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    edges = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(edges).tolist()
    if flat.size and flat[0]:
        counts = [0, *counts]
    return [int(c) for c in counts]


def rle_to_string(counts: Sequence[int]) -> str:
    """Uncompressed counts -> the compressed COCO string (pycocotools' rleToString: deltas against the count two
    back from the third on, 5-bit groups with a continuation bit, offset by 48)."""
    out = []
    for i, c in enumerate(counts):
        x = int(c) - (int(counts[i - 2]) if i > 2 else 0)
        more = True
        while more:
            ch = x & 0x1F
            x >>= 5  # arithmetic shift, as on the C long
            more = x != -1 if ch & 0x10 else x != 0
            if more:
                ch |= 0x20
            out.append(chr(ch + 48))
    return "".join(out)


def rle_from_string(s: str) -> list[int]:
    """The compressed COCO string -> uncompressed counts (pycocotools' rleFrString)."""
    counts: list[int] = []
    p = 0
    while p < len(s):
        x, k, more = 0, 0, True
        while more:
            ch = ord(s[p]) - 48
            x |= (ch & 0x1F) << (5 * k)
            more = bool(ch & 0x20)
            p += 1
            k += 1
            if not more and ch & 0x10:
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def rle_decode(counts: Sequence[int] | str, size: Sequence[int]) -> np.ndarray:
    """COCO RLE (counts as a list or the compressed string; size [H, W]) -> (H, W) bool."""
    if isinstance(counts, str | bytes):
        counts = rle_from_string(counts.decode() if isinstance(counts, bytes) else counts)
    h, w = int(size[0]), int(size[1])
    counts = np.asarray(counts, np.int64)
    if counts.sum() != h * w:
        raise ValueError(f"RLE: counts sum to {counts.sum()}, expected {h} * {w} = {h * w}")
    values = np.arange(len(counts)) % 2 == 1
    return np.repeat(values, counts).reshape((h, w), order="F")


def polygons_decode(polygons: Sequence[Sequence[float]], size: Sequence[int]) -> np.ndarray:
    """COCO polygons ([[x0, y0, x1, y1, ...], ...]; pixel (c, r) spans [c, c + 1) x [r, r + 1)) -> (H, W) bool: the
    pixels whose centre lies inside a polygon (even-odd rule; polygons of one instance are OR-ed). pycocotools'
    rasteriser differs from this on ~2 % of the pixels, all on the boundary."""
    h, w = int(size[0]), int(size[1])
    mask = np.zeros((h, w), bool)
    for poly in polygons:
        xy = np.asarray(poly, np.float64).reshape(-1, 2)
        if len(xy) < 3:
            continue
        x0, y0 = xy[:, 0], xy[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        rows = np.arange(max(0, int(np.floor(y0.min()))), min(h, int(np.ceil(y0.max())) + 1))
        yc = rows[:, None] + 0.5
        crosses = (y0[None] <= yc) != (y1[None] <= yc)  # half-open in y: a vertex on the line counts once
        t = (yc - y0[None]) / np.where(y1 != y0, y1 - y0, 1.0)[None]
        xs = np.where(crosses, x0[None] + t * (x1 - x0)[None], np.inf)
        xs.sort(axis=1)
        part = np.zeros((len(rows), w), bool)
        for i, row_xs in enumerate(xs):
            row_xs = row_xs[np.isfinite(row_xs)]
            for a, b in zip(row_xs[0::2], row_xs[1::2], strict=False):
                c0, c1 = max(0, int(np.ceil(a - 0.5))), min(w, int(np.ceil(b - 0.5)))
                part[i, c0:c1] = True
        mask[rows] |= part
    return mask


def segmentation_decode(segmentation: object, height: int, width: int) -> np.ndarray:
    """A COCO annotation's `segmentation` (polygon list or RLE dict, compressed or not) -> (H, W) bool."""
    if isinstance(segmentation, list):
        return polygons_decode(segmentation, (height, width))
    if isinstance(segmentation, dict) and "counts" in segmentation:
        size = segmentation.get("size", (height, width))
        return rle_decode(segmentation["counts"], size)
    raise ValueError(f"COCO segmentation: expected polygons or an RLE dict, got {type(segmentation).__name__}")


@dataclass(frozen=True, eq=False)
class CocoImage:
    """One image of a COCO instance dataset: where it is, its ROI (x0, y0, x1, y1), and its instances."""

    path: Path
    width: int
    height: int
    roi: tuple[int, int, int, int]  # the image's "roi" key if any, else the whole image
    camera: str  # the image's "camera" key if any, else ""
    annotations: tuple[dict, ...]  # the COCO annotations of the image (category filtered)
    depth_path: Path | None = None  # its registered depth (the image's "depth_file" key), 16-bit PNG in mm, 0 invalid

    def instance_ids(self) -> np.ndarray:
        """(H, W) int32 instance map: 0 background, k = k-th annotation (later annotations win overlaps)."""
        ids = np.zeros((self.height, self.width), np.int32)
        for k, ann in enumerate(self.annotations, start=1):
            ids[segmentation_decode(ann["segmentation"], self.height, self.width)] = k
        return ids

    def rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        bgr = cv2.imread(str(self.path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(f"COCO image {self.path} cannot be read")
        return np.ascontiguousarray(bgr[:, :, ::-1])

    def depth_mm(self) -> np.ndarray:
        """(H, W) uint16 depth registered to the image [mm], 0 where invalid."""
        if self.depth_path is None:
            raise FileNotFoundError(f'COCO image {self.path} has no depth (no "depth_file" key)')
        depth = cv2.imread(str(self.depth_path), cv2.IMREAD_UNCHANGED)
        if depth is None or depth.dtype != np.uint16 or depth.shape != (self.height, self.width):
            raise ValueError(f"depth {self.depth_path} of {self.path} is not a {self.width}x{self.height} 16-bit PNG")
        return depth


def load_coco(
    annotations: Path, image_root: Path | None = None, categories: Sequence[str] | None = None
) -> list[CocoImage]:
    """Images and instances of a COCO instance-segmentation file. `image_root` (default: the file's folder, then its
    `images/` subfolder) holds the `file_name`s. `categories` keeps only those category names (default: all, every
    instance being a rock). Crowd annotations are kept (their pixels are rock)."""
    annotations = Path(annotations)
    data = json.loads(annotations.read_text())
    names = {c["id"]: c["name"] for c in data.get("categories", [])}
    keep = None if categories is None else {cid for cid, n in names.items() if n in set(categories)}
    by_image: dict[int, list[dict]] = {}
    for ann in data.get("annotations", []):
        if keep is None or ann.get("category_id") in keep:
            by_image.setdefault(ann["image_id"], []).append(ann)
    roots = [image_root] if image_root is not None else [annotations.parent, annotations.parent / "images"]
    out = []
    for img in data["images"]:
        path = next((Path(r) / img["file_name"] for r in roots if (Path(r) / img["file_name"]).exists()), None)
        path = path or Path(roots[0]) / img["file_name"]
        w, h = int(img["width"]), int(img["height"])
        roi = tuple(int(v) for v in img.get("roi", (0, 0, w, h)))
        depth = annotations.parent / img["depth_file"] if img.get("depth_file") else None
        anns = tuple(by_image.get(img["id"], ()))
        out.append(CocoImage(path, w, h, roi, str(img.get("camera", "")), anns, depth))  # type: ignore[arg-type]
    return out


def coco_annotation(mask: np.ndarray, ann_id: int, image_id: int) -> dict:
    """A COCO annotation (compressed RLE) of one instance mask."""
    ys, xs = np.nonzero(mask)
    bbox = [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]
    rle = {"size": list(mask.shape), "counts": rle_to_string(rle_encode(mask))}
    return {
        "id": ann_id,
        "image_id": image_id,
        "category_id": ROCK_CATEGORY["id"],
        "segmentation": rle,
        "area": int(mask.sum()),
        "bbox": bbox,
        "iscrowd": 0,
    }


# ---------------------------------------------------------------------------------------------------------------
# The simulator as a dataset.


def sim_config(seed: int) -> tuple[str, list[int]]:
    """The scenario and frame indices of simulator config `seed`: 0-10 rocks; 40 % parked (2 frames: only the
    sensor noise differs), 30 % sweeping, 30 % strike cycles (6 frames each, spread over the motion)."""
    rng = np.random.default_rng([seed, 7])
    n_rocks = int(rng.choice(np.arange(11), p=np.array([1, 3, 3, 3, 3, 3, 3, 3, 2, 2, 2]) / 28))
    motion = rng.choice(["rocks", "sweep", "strike-cycle"], p=[0.4, 0.3, 0.3])
    if motion == "rocks" or n_rocks == 0:
        return f"rocks-{n_rocks}" if n_rocks else "empty", [0, 1]
    return f"{motion}-{n_rocks}", sorted(rng.choice(84, 6, replace=False).tolist())


SIM_FRAMES = 84  # one full sweep (7 legs of 12 frames)


def generate_sim_dataset(
    out: Path,
    seeds: Sequence[int],
    rois: dict[str, tuple[int, int, int, int]],
    log: Callable[[str], None] = print,
    min_area_px: int = 1,
) -> Path:
    """Render the configs `seeds` (see `sim_config`) into a COCO dataset at `out` (images/, the sensor depth of each
    in depth/ and annotations.json, written last, so a complete file means a complete dataset). Returns the
    annotations path. A config whose rocks never come to rest (e.g. seed 418: 10 rocks) has no scene: it is logged,
    listed under the dataset's "info" as skipped_seeds and left out, instead of losing the configs rendered before
    it."""
    from workbench.sim.physics import UnsettledLayoutError
    from workbench.sim.source import SimSource

    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(exist_ok=True)
    images, anns, skipped = [], [], []
    t0 = time.perf_counter()
    for i, seed in enumerate(seeds):
        scenario, frame_indices = sim_config(seed)
        try:
            source = SimSource(scenario, SIM_FRAMES, seed)
        except UnsettledLayoutError as e:
            skipped.append(seed)
            log(f"config {i + 1}/{len(seeds)} seed {seed} {scenario}: skipped, {e}")
            continue
        for index in frame_indices:
            frame = source.frame(index)
            for camera, truth in zip(frame.cameras, frame.truth.cameras, strict=True):
                image_id = len(images) + 1
                name = f"{seed:05d}_{scenario}_{index:03d}_{camera.name}.png"
                cv2.imwrite(str(out / "images" / name), camera.rgb[:, :, ::-1])
                cv2.imwrite(str(out / "depth" / name), metres_to_millimetres(camera.depth_m))
                h, w = camera.rgb.shape[:2]
                roi = rois.get(camera.name, (0, 0, w, h))
                entry = {"id": image_id, "file_name": name, "width": w, "height": h, "depth_file": f"depth/{name}"}
                entry |= {"camera": camera.name, "roi": list(roi), "seed": seed, "scenario": scenario, "frame": index}
                images.append(entry)
                for rock_id in np.unique(truth.rock_ids):
                    mask = truth.rock_ids == rock_id
                    if rock_id and mask.sum() >= min_area_px:
                        anns.append(coco_annotation(mask, len(anns) + 1, image_id))
        log(
            f"config {i + 1}/{len(seeds)} seed {seed} {scenario}: {len(images)} images, "
            f"{time.perf_counter() - t0:.0f} s"
        )
    path = out / "annotations.json"
    data = {"info": {"skipped_seeds": skipped}, "images": images, "annotations": anns, "categories": [ROCK_CATEGORY]}
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data))
    tmp.replace(path)
    return path


# ---------------------------------------------------------------------------------------------------------------
# Training samples: the pipeline's own preprocessing, augmented, and the network's targets.


MIN_TARGET_AREA_PX = 40  # instances with fewer input pixels are foreground but no detection target


def interior_centre(mask: np.ndarray) -> tuple[int, int]:
    """(row, col) of an instance's interior centre: of its pixels at least 80 % as deep inside it (distance to its
    boundary) as its deepest, the one closest to its centroid. Inside even a rock cut in two by the arm, and central
    on an elongated one (where the deepest pixels form a line)."""
    dist = cv2.distanceTransform(np.pad(mask.astype(np.uint8), 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    rows, cols = np.nonzero(dist >= 0.8 * dist.max())
    ys, xs = np.nonzero(mask)
    i = int(np.argmin((rows - ys.mean()) ** 2 + (cols - xs.mean()) ** 2))
    return int(rows[i]), int(cols[i])


def make_targets(inst: np.ndarray, stride: int = 4, offset_scale_px: float = 32.0) -> dict[str, np.ndarray]:
    """(S, S) instance map of the input -> targets at stride `stride`: heat (s, s) Gaussian bumps at the instances'
    interior centres (1 on the centre's cell and its 8 neighbours), fg (s, s) rock share of each cell, offset
    (2, s, s) from each cell's centre to its instance's centre [offset_scale_px], offset_weight (s, s) 1 where the
    cell's centre pixel is rock, and for the mask head cell_instance (s, s) the instance of each cell's centre pixel
    and mask_centre (s, s) the instance whose mask the dynamic head at that cell must draw (the positive cells of
    each detection target's heatmap, where its peak can be), 0 elsewhere."""
    size = inst.shape[0]
    s = size // stride
    cell = (np.arange(s) * stride + (stride - 1) / 2).astype(np.float32)
    heat = np.zeros((s, s), np.float32)
    offset = np.zeros((2, s, s), np.float32)
    fg = (inst > 0).reshape(s, stride, s, stride).mean(axis=(1, 3)).astype(np.float32)
    centre_ids = inst[stride // 2 :: stride, stride // 2 :: stride]
    mask_centre = np.zeros((s, s), np.int32)
    for k in np.unique(inst[inst > 0]):
        mask = (inst == k).astype(np.uint8)
        area = int(mask.sum())
        cy, cx = interior_centre(mask)
        sel = centre_ids == k
        offset[0][sel] = (cx - cell[None, :].repeat(s, 0)[sel]) / offset_scale_px
        offset[1][sel] = (cy - cell[:, None].repeat(s, 1)[sel]) / offset_scale_px
        if area < MIN_TARGET_AREA_PX:
            continue
        sigma = max(0.8, 0.15 * np.sqrt(area) / stride)
        gx = np.exp(-((cell - cx) ** 2) / (2 * sigma**2))
        gy = np.exp(-((cell - cy) ** 2) / (2 * sigma**2))
        heat = np.maximum(heat, gy[:, None] * gx[None, :])
        # The centre's cell and its 8 neighbours are all positives: which cell holds an interior centre is ambiguous
        # by about one, and a plateau lets confident peaks reach the paper's 0.75 threshold.
        r, c = min(cy // stride, s - 1), min(cx // stride, s - 1)
        plateau = slice(max(r - 1, 0), r + 2), slice(max(c - 1, 0), c + 2)
        heat[plateau] = 1.0
        mask_centre[plateau] = k
    return {
        "heat": heat,
        "fg": fg,
        "offset": offset,
        "offset_weight": (centre_ids > 0).astype(np.float32),
        "cell_instance": centre_ids.astype(np.int32),
        "mask_centre": mask_centre,
    }


def jitter_roi(roi: Sequence[int], rng: np.random.Generator) -> tuple[int, int, int, int]:
    """The ROI moved by up to 8 % of its side and scaled by 0.85-1.2 (robust to how a user draws ROIs)."""
    x0, y0, x1, y1 = roi
    w, h = x1 - x0, y1 - y0
    scale = rng.uniform(0.85, 1.2)
    cx, cy = (x0 + x1) / 2 + rng.uniform(-0.08, 0.08) * w, (y0 + y1) / 2 + rng.uniform(-0.08, 0.08) * h
    w, h = w * scale, h * scale
    return round(cx - w / 2), round(cy - h / 2), round(cx + w / 2), round(cy + h / 2)


def colour_jitter(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(S, S, 3) uint8 -> the same with random gain, contrast, per-channel balance and gamma (one lookup table per
    channel), sometimes blurred, plus sensor noise."""
    v = np.arange(256, dtype=np.float64) / 255.0
    mean = float(x.mean()) / 255.0
    gain, contrast, gamma = rng.uniform(0.7, 1.3), rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.25)
    luts = [
        np.clip(((v * gain * g - mean * gain) * contrast + mean * gain), 0, 1) ** gamma
        for g in rng.uniform(0.92, 1.08, 3)
    ]
    lut = np.stack(luts, axis=1)[:, None, :]  # (256, 1, 3)
    out = cv2.LUT(x, np.clip(lut * 255.0 + 0.5, 0, 255).astype(np.uint8))
    if rng.random() < 0.2:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.5, 1.2))
    noise = rng.standard_normal(out.shape, dtype=np.float32) * np.float32(rng.uniform(0.0, 4.0))
    return np.clip(out + noise, 0, 255).astype(np.uint8)


def depth_jitter(depth_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(S, S) float32 depth [m] -> the same with a random offset and scale (another mounting height) and, sometimes,
    holes where a stereo matcher would find no match (NaN blobs)."""
    out = depth_m * np.float32(rng.uniform(0.93, 1.07)) + np.float32(rng.uniform(-0.15, 0.15))
    if rng.random() < 0.3:
        holes = cv2.resize(rng.random((8, 8), dtype=np.float32), out.shape[::-1], interpolation=cv2.INTER_LINEAR)
        out[holes < rng.uniform(0.02, 0.12)] = np.nan
    return out


@dataclass(frozen=True, eq=False)
class Sample:
    """One model input and its instances."""

    rgb: np.ndarray  # (S, S, 3) uint8
    instances: np.ndarray  # (S, S) int32 instance map, 0 background
    depth_m: np.ndarray | None  # (S, S) float32 registered depth [m], NaN invalid (only for RGB-D training)


class SegmentationSamples:
    """Training or validation samples of COCO images (the model input and its instances; the depth too with
    `depth`, which every image must then have); augmented samples are deterministic in (seed, epoch, index). With
    `cache`, each image, its depth and its decoded instance map are kept in memory after their first use (~2.3 MB
    per 960x600 image, 3.5 MB with depth): decoding the PNGs and the RLEs of every sample of every epoch would cost
    about as much as the training step itself on a 2-core CPU."""

    def __init__(
        self,
        images: Sequence[CocoImage],
        size: int,
        augment: bool,
        seed: int = 0,
        cache: bool = False,
        depth: bool = False,
    ) -> None:
        self.images, self.size, self.augment, self.seed, self.depth = list(images), size, augment, seed, depth
        self.epoch = 0
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray | None]] | None = {} if cache else None
        if depth:
            missing = [str(image.path) for image in self.images if image.depth_path is None]
            if missing:
                raise ValueError(f"RGB-D training needs every image's depth; {len(missing)} have none: {missing[:3]}")

    def __len__(self) -> int:
        return len(self.images)

    def _load(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(H, W, 3) uint8 RGB, (H, W) instance map (uint8 in the cache when it fits) and (H, W) uint16 depth [mm]
        or None of image `index`."""
        if self._cache is not None and index in self._cache:
            return self._cache[index]
        image = self.images[index]
        rgb, ids = image.rgb(), image.instance_ids()
        depth_mm = image.depth_mm() if self.depth else None
        if self._cache is not None:
            self._cache[index] = rgb, ids.astype(np.uint8) if ids.max(initial=0) < 256 else ids, depth_mm
        return rgb, ids, depth_mm

    def sample(self, index: int) -> Sample:
        """The model input of image `index` and its instances (augmented when `augment`)."""
        image = self.images[index]
        rgb, ids, depth_mm = self._load(index)
        roi = image.roi
        rng = np.random.default_rng([self.seed, self.epoch, index])
        if self.augment:
            roi = jitter_roi(roi, rng)
        box = Letterbox.fit(roi, rgb.shape, self.size)
        x, inst = box.crop(rgb), box.crop_nearest(ids, 0).astype(np.int32)
        depth = None if depth_mm is None else millimetres_to_metres(box.crop_nearest(depth_mm, 0))
        if self.augment:
            if rng.random() < 0.5:
                # Flip the ROI's content in place, the padding staying bottom-right.
                rw, rh = box.resized
                x[:rh, :rw], inst[:rh, :rw] = x[:rh, :rw][:, ::-1], inst[:rh, :rw][:, ::-1]
                if depth is not None:
                    depth[:rh, :rw] = depth[:rh, :rw][:, ::-1]
            x = colour_jitter(x, rng)
            if depth is not None:
                depth = depth_jitter(depth, rng)
        return Sample(x, inst, depth)


# ---------------------------------------------------------------------------------------------------------------
# Training.


def _stack(items: Sequence[Sample]) -> tuple[np.ndarray, np.ndarray | None, dict[str, np.ndarray]]:
    """(B, S, S, 3) RGB, (B, S, S) depth (None without) and the stacked targets of `items`."""
    targets = [make_targets(item.instances) for item in items]
    depth = None if items[0].depth_m is None else np.stack([item.depth_m for item in items])
    return np.stack([item.rgb for item in items]), depth, {k: np.stack([t[k] for t in targets]) for k in targets[0]}


def random_crop(
    inputs: Sequence[np.ndarray | None],
    targets: dict[str, np.ndarray],
    crop: int,
    rng: np.random.Generator,
    stride: int = 4,
) -> tuple[list[np.ndarray | None], dict[str, np.ndarray]]:
    """The same random crop (side `crop`, on the stride grid) of batches of inputs ((B, S, S, ...) each, or None)
    and their targets."""
    size = next(x for x in inputs if x is not None).shape[1]
    if crop >= size:
        return list(inputs), targets
    r, c = (int(rng.integers(0, (size - crop) // stride + 1)) * stride for _ in range(2))
    cs, rs, cc = crop // stride, r // stride, c // stride
    cropped = [None if x is None else x[:, r : r + crop, c : c + crop] for x in inputs]
    return cropped, {k: v[..., rs : rs + cs, cc : cc + cs] for k, v in targets.items()}


MASK_INTERIOR_SAMPLES = 8  # default of `--mask-interior-samples` (see `_mask_head_losses`)


def losses(output, targets: dict, controller=None, interior_samples: int = MASK_INTERIOR_SAMPLES) -> dict:
    """The network's losses: CenterNet focal loss on the heatmap, BCE + soft Dice on the foreground, L1 on the
    offsets of the rock cells, and with the mask head (its `controller` then needed) BCE + Dice on the masks its
    dynamic head draws (`_mask_head_losses`; torch tensors in, a dict of scalar tensors out, "total" their weighted
    sum)."""
    import torch
    import torch.nn.functional as F

    heat = torch.sigmoid(output[:, 0]).clamp(1e-4, 1 - 1e-4)
    gt = targets["heat"]
    pos = gt >= 1.0
    focal_pos = -(((1 - heat) ** 2) * torch.log(heat))[pos].sum()
    focal_neg = -(((1 - gt) ** 4) * heat**2 * torch.log(1 - heat))[~pos].sum()
    focal = (focal_pos + focal_neg) / pos.sum().clamp(min=1)
    fg_logit, fg = output[:, 1], targets["fg"]
    bce = F.binary_cross_entropy_with_logits(fg_logit, fg)
    p = torch.sigmoid(fg_logit)
    dice = 1 - (2 * (p * fg).sum() + 1) / (p.sum() + fg.sum() + 1)
    w = targets["offset_weight"]
    l1 = ((output[:, 2:4] - targets["offset"]).abs().sum(1) * w).sum() / w.sum().clamp(min=1)
    parts = {"heat": focal, "fg_bce": bce, "fg_dice": dice, "offset": l1}
    total = focal + bce + dice + 2.0 * l1
    if controller is not None:
        parts |= _mask_head_losses(output, targets, controller, interior_samples)
        total = total + parts["mask_bce"] + parts["mask_dice"]
    return {"total": total} | parts


def _mask_head_losses(output, targets: dict, controller, interior_samples: int) -> dict:
    """BCE and Dice (averaged over the positions) of the masks the dynamic head draws, against the cells of
    `cell_instance` that are the position's instance. The positions: each cell of `mask_centre` (where a rock's peak
    should be) and about `interior_samples` random other cells of each of those rocks, so that a spurious second
    peak on a rock draws the whole rock too (and mask NMS drops it as a duplicate) instead of a fragment."""
    import torch
    import torch.nn.functional as F

    from pipeline.rock_model import MASK_FEATURES, dynamic_mask_logits, peak_params

    centre, cell_instance = targets["mask_centre"], targets["cell_instance"]
    b, r, c = torch.nonzero(centre > 0, as_tuple=True)
    if len(b) == 0:
        zero = output.sum() * 0.0
        return {"mask_bce": zero, "mask_dice": zero}
    centre_ids = centre[b, r, c].long()
    n_ids = int(cell_instance.max()) + 1
    is_target = torch.zeros((len(centre), n_ids), dtype=torch.bool)
    is_target[b, centre_ids] = True
    bi, ri, ci = torch.nonzero((cell_instance > 0) & (centre == 0), as_tuple=True)
    ids = cell_instance[bi, ri, ci].long()
    counts = torch.zeros((len(centre), n_ids)).index_put_((bi, ids), torch.ones(len(bi)), accumulate=True)
    drawn = is_target[bi, ids] & (torch.rand(len(bi)) < interior_samples / counts[bi, ids])
    b, r, c = torch.cat([b, bi[drawn]]), torch.cat([r, ri[drawn]]), torch.cat([c, ci[drawn]])
    ids = torch.cat([centre_ids, ids[drawn]])
    features = output[b, 4 : 4 + MASK_FEATURES]
    logits = dynamic_mask_logits(features, peak_params(output, controller, b, r, c), torch.stack([r, c], 1))
    truth = (cell_instance[b] == ids[:, None, None]).float()
    bce = F.binary_cross_entropy_with_logits(logits, truth)
    prob = torch.sigmoid(logits).flatten(1)
    truth = truth.flatten(1)
    dice = 1 - (2 * (prob * truth).sum(1) + 1) / (prob.sum(1) + truth.sum(1) + 1)
    return {"mask_bce": bce, "mask_dice": dice.mean()}


def validate(net, samples: SegmentationSamples, confidence_threshold: float, batch_size: int = 4) -> dict:
    """Mask AP50 and exact-count rate of `net` on non-augmented `samples` (model-input resolution), and the loss."""
    return validate_thresholds(net, samples, (confidence_threshold,), batch_size)[confidence_threshold]


def validate_thresholds(
    net, samples: SegmentationSamples, confidence_thresholds: Sequence[float], batch_size: int = 4
) -> dict[float, dict]:
    """`validate` at each of `confidence_thresholds`, from one forward pass over `samples`."""
    import torch

    from pipeline.rock_model import decode, normalise
    from workbench.eval.image_segmentation import MIN_TRUE_AREA_PX, MaskAP

    net.eval()
    aps = {t: MaskAP() for t in confidence_thresholds}
    exact = dict.fromkeys(confidence_thresholds, 0)
    loss, n = 0.0, 0
    with torch.inference_mode():
        for start in range(0, len(samples), batch_size):
            idx = range(start, min(start + batch_size, len(samples)))
            items = [samples.sample(i) for i in idx]
            x, depth, targets = _stack(items)
            out = net(normalise(x, depth))
            loss += float(
                losses(out, {k: torch.from_numpy(v) for k, v in targets.items()}, net.controller)["total"]
            ) * len(idx)
            n += len(idx)
            truths = [item.instances for item in items]
            true_counts = [int((np.bincount(inst.ravel())[1:] >= MIN_TRUE_AREA_PX).sum()) for inst in truths]
            for threshold in confidence_thresholds:
                predictions = decode(out, net.config, threshold, controller=net.controller)
                for inst, true_count, pred in zip(truths, true_counts, predictions, strict=True):
                    area = np.bincount(pred.labels.ravel(), minlength=len(pred.scores) + 1)[1:]
                    keep = np.flatnonzero(area >= MIN_TRUE_AREA_PX)
                    relabel = np.zeros(len(pred.scores) + 1, np.int64)
                    relabel[keep + 1] = np.arange(1, len(keep) + 1)
                    aps[threshold].add("all", relabel[pred.labels], pred.scores[keep], inst)
                    exact[threshold] += int(len(keep) == true_count)
    return {
        t: {"ap50": aps[t].ap("all"), "exact_count_pct": 100.0 * exact[t] / max(n, 1), "loss": loss / max(n, 1)}
        for t in confidence_thresholds
    }


THRESHOLD_CANDIDATES = (0.3, 0.4, 0.5, 0.6, 0.7, 0.75)  # 0.75: the paper's (RTMDet's score)


def choose_threshold(
    weights: Path,
    images: Sequence[CocoImage],
    input_size: int,
    candidates: Sequence[float] = THRESHOLD_CANDIDATES,
) -> dict:
    """Pick the weights' confidence threshold on the validation `images` (at `input_size`, with their depth for RGB-D
    weights): the candidate with the highest exact-count rate, then AP50, then the highest threshold; it is written
    into the weights' meta, where the pipeline reads it (`ImageSegmentationParams.confidence_threshold` None).
    Returns the scan."""
    from pipeline.rock_model import load_model_with_meta, save_model

    net, meta = load_model_with_meta(weights, fuse=False)
    samples = SegmentationSamples(images, input_size, augment=False, depth=net.config.uses_depth)
    scan = validate_thresholds(net, samples, [float(t) for t in candidates])
    best = max(scan, key=lambda t: (scan[t]["exact_count_pct"], scan[t]["ap50"] or 0.0, t))
    meta |= {"confidence_threshold": best, "threshold_scan": {str(t): m for t, m in scan.items()}}
    save_model(weights, net, meta)
    return {"confidence_threshold": best, "scan": scan}


def _progress(prefix: str, done: int, total: int, t0: float, extra: str = "") -> None:
    width = 30
    filled = int(width * done / max(total, 1))
    elapsed = time.perf_counter() - t0
    eta = elapsed / max(done, 1) * (total - done)
    bar = "#" * filled + "." * (width - filled)
    end = "\n" if done == total else ""
    print(f"\r{prefix} [{bar}] {done}/{total} {elapsed:4.0f} s (eta {eta:4.0f} s) {extra}", end=end, flush=True)


def train(
    train_images: Sequence[CocoImage],
    val_images: Sequence[CocoImage],
    out: Path,
    epochs: int = 30,
    batch_size: int = 8,
    lr: float = 3e-3,
    weight_decay: float = 1e-4,
    input_size: int = 480,
    crop: int = 320,
    seed: int = 0,
    confidence_threshold: float = 0.75,
    init: Path | None = None,
    config: RockNetConfig | None = None,
    mask_interior_samples: int = MASK_INTERIOR_SAMPLES,
    log: Callable[[str], None] = print,
    progress: bool = True,
) -> list[dict]:
    """Train a RockNet (from scratch, or from the weights at `init`) and write the best epoch's weights to `out`.
    `config` sets the architecture; with `init`, its weights are widened to it (`widened`: the same output at the
    start). `mask_interior_samples`: see `_mask_head_losses`. Returns each epoch's losses and validation metrics."""
    import torch

    from pipeline.rock_model import RockNet, load_model, normalise, save_model, widened

    torch.manual_seed(seed)
    if init:
        net = load_model(init, fuse=False)
        if config is not None and config != net.config:
            net = widened(net, config)
    else:
        net = RockNet(config)
    net.train()
    optimiser = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay)
    depth = net.config.uses_depth
    samples = SegmentationSamples(train_images, input_size, augment=True, seed=seed, cache=True, depth=depth)
    val = SegmentationSamples(val_images, input_size, augment=False, cache=True, depth=depth)
    steps_per_epoch = max(1, len(samples) // batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimiser, max_lr=lr, total_steps=epochs * steps_per_epoch, pct_start=0.1
    )
    history, best = [], None
    for epoch in range(epochs):
        samples.epoch = epoch
        rng = np.random.default_rng([seed, epoch])
        order = rng.permutation(len(samples))
        net.train()
        t0, sums = time.perf_counter(), {}
        for step in range(steps_per_epoch):
            batch = order[step * batch_size : (step + 1) * batch_size]
            x, depth_m, targets = _stack([samples.sample(i) for i in batch])
            (x, depth_m), targets = random_crop((x, depth_m), targets, crop, rng)
            out_t = net(normalise(x, depth_m))
            batch_targets = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in targets.items()}
            parts = losses(out_t, batch_targets, net.controller, mask_interior_samples)
            optimiser.zero_grad()
            parts["total"].backward()
            optimiser.step()
            schedule.step()
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            if progress:
                _progress(
                    f"epoch {epoch + 1}/{epochs}",
                    step + 1,
                    steps_per_epoch,
                    t0,
                    f"loss {sums['total'] / (step + 1):.3f}",
                )
        metrics = validate(net, val, confidence_threshold) if len(val) else {}
        entry = {"epoch": epoch + 1, "train_s": time.perf_counter() - t0}
        entry |= {f"train_{k}": v / steps_per_epoch for k, v in sums.items()}
        entry |= {f"val_{k}": v for k, v in metrics.items()}
        history.append(entry)
        log(
            f"epoch {epoch + 1}: train loss {entry['train_total']:.3f} (heat {entry['train_heat']:.3f}, offset "
            f"{entry['train_offset']:.3f}) | val loss {metrics.get('loss', float('nan')):.3f}, AP50 "
            f"{metrics.get('ap50') or 0:.3f}, exact count {metrics.get('exact_count_pct', 0):.1f} % "
            f"| {entry['train_s']:.0f} s"
        )
        score = (metrics.get("ap50") or 0.0, -metrics.get("loss", 0.0)) if metrics else (epoch, 0.0)
        if best is None or score >= best:
            best = score
            save_model(out, net, {"epoch": epoch + 1, "seed": seed, "input_size": input_size, "history": history})
    return history


def split_images(images: Sequence[CocoImage], val_fraction: float, seed: int) -> tuple[list, list]:
    """A seeded random split of a user's images into (train, validation)."""
    order = np.random.default_rng(seed).permutation(len(images))
    n_val = round(val_fraction * len(images))
    return [images[i] for i in order[n_val:]], [images[i] for i in order[:n_val]]


def train_segmenter(
    data: tuple[Path, ...] = (),
    val_data: Path | None = None,
    val_fraction: float = 0.15,
    sim_configs: int = TRAIN_SEEDS[1] - TRAIN_SEEDS[0],
    sim_val_configs: int = VAL_SEEDS[1] - VAL_SEEDS[0],
    data_dir: Path = DEFAULT_DATA_DIR,
    epochs: int = 12,
    batch_size: int = 8,
    lr: float = 3e-3,
    weight_decay: float = 1e-4,
    input_size: int = 480,
    crop: int = 256,
    seed: int = 0,
    init: Path | None = None,
    widths: tuple[int, int, int, int, int] | None = None,
    decoder_width: int | None = None,
    depth: bool = False,
    mask_head: bool = False,
    mask_interior_samples: int = MASK_INTERIOR_SAMPLES,
    threads: int = 2,
    out: Path | None = None,
) -> int:
    """Train the image branch's rock segmenter (RockNet) on simulator images and/or COCO instance datasets.

    Simulator configs are rendered once into `data_dir` (a COCO dataset per split, reused when complete). Each
    epoch prints its losses and the validation split's mask AP50 and exact-count rate; the best epoch is written.

    Args:
        data: COCO instance annotation files (polygons or RLE) of the user's own images, added to the training set.
        val_data: COCO file of the validation images; default: the simulator's validation configs, or (without
            them) a `val_fraction` split of `data`.
        val_fraction: share of `data` held out for validation when there is no other validation set.
        sim_configs: simulator training configs (seeds from 100; 0 = train on `data` only).
        sim_val_configs: simulator validation configs (seeds from 900); evaluation uses seeds >= 1000.
        data_dir: where the simulator datasets are cached.
        epochs: passes over the training set.
        batch_size: images per optimiser step (paper: 8).
        lr: peak learning rate of the one-cycle schedule (AdamW).
        weight_decay: AdamW weight decay.
        input_size: model input side [px]: each ROI is resized to it with its aspect ratio kept and padded.
        crop: side of the random crop of the input the network is trained on (fully convolutional: it runs on the
            whole input afterwards); smaller is faster.
        seed: seed of the initialisation, the augmentations and the sample order.
        init: weights to start from (fine-tuning, e.g. the shipped ones on a user's dataset); default: from scratch.
        widths: channels at strides 2-32 (default: `init`'s, else RockNetConfig's); wider than `init`'s, its weights
            are widened to them and fine-tuned from there.
        decoder_width: channels of the decoder and heads (default as for `widths`).
        depth: train an RGB-D model: the sensor depth registered to the image is a fourth input (every image needs
            it: the simulator datasets have it, a COCO image through its "depth_file" key). RGB weights given as
            `init` are widened to take it, the depth starting with no effect on their output.
        mask_head: give each peak its own mask from a dynamic mask head (CondInst: 1x1 layers whose weights are
            predicted at the peak, applied to a shared mask feature map) instead of the offsets' votes; `init`
            weights without one get it, newly initialised.
        mask_interior_samples: cells of each rock, on average, where the mask head also learns to draw the rock's
            mask besides the cells where its peak should be (0: those only).
        threads: torch CPU threads.
        out: weights file to write; default pipeline/assets/rock_segmenter.pt (the one the pipeline loads).
    """
    import torch

    from pipeline.config import ImageSegmentationParams
    from pipeline.image_segmentation import DEFAULT_WEIGHTS
    from pipeline.rock_model import RockNetConfig, at_least_as_wide, load_model

    torch.set_num_threads(threads)
    config = None
    if widths is not None or decoder_width is not None or depth or mask_head:
        base = load_model(init, fuse=False).config if init else RockNetConfig()
        config = replace(
            base,
            widths=base.widths if widths is None else tuple(widths),
            decoder_width=base.decoder_width if decoder_width is None else decoder_width,
            in_channels=4 if depth else base.in_channels,
            mask_head=mask_head or base.mask_head,
        )
        if min(*config.widths, config.decoder_width) < 1 or (init and not at_least_as_wide(config, base)):
            print(
                f"train-segmenter: widths {config.widths} / decoder {config.decoder_width} must be positive and, "
                f"with --init, at least {base.widths} / {base.decoder_width} (its weights are widened, not cut)"
            )
            return 2
    t_start = time.perf_counter()
    rois = {r[0]: tuple(r[1:]) for r in ImageSegmentationParams().rois}

    def sim_split(name: str, first_seed: int, n: int) -> list[CocoImage]:
        if n <= 0:
            return []
        folder = Path(data_dir) / f"{name}-{first_seed}-{n}"
        path = folder / "annotations.json"
        images = load_coco(path) if path.exists() else []
        # Datasets cached before the depth was written with each image are rendered again.
        if not images or any(image.depth_path is None for image in images):
            print(f"rendering {n} simulator configs (seeds {first_seed}-{first_seed + n - 1}) into {folder}")
            generate_sim_dataset(folder, range(first_seed, first_seed + n), rois, log=lambda s: print(s, flush=True))
            images = load_coco(path)
        return images

    train_images = sim_split("train", TRAIN_SEEDS[0], sim_configs)
    val_images = sim_split("val", VAL_SEEDS[0], sim_val_configs)
    t_data = time.perf_counter() - t_start
    user = [img for path in data for img in load_coco(path)]
    if val_data is not None:
        val_images += load_coco(val_data)
    elif user and not val_images:
        user, val_images = split_images(user, val_fraction, seed)
    train_images += user
    if not train_images:
        print("train-segmenter: no training images (give --data or --sim-configs > 0)")
        return 2
    out = out or DEFAULT_WEIGHTS
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f"{len(train_images)} training images, {len(val_images)} validation images ({t_data:.0f} s to prepare)")
    t0 = time.perf_counter()
    history = train(
        train_images,
        val_images,
        out,
        epochs,
        batch_size,
        lr,
        weight_decay,
        input_size,
        crop,
        seed,
        init=init,
        config=config,
        mask_interior_samples=mask_interior_samples,
    )
    best = max(history, key=lambda e: (e.get("val_ap50") or 0.0, -e.get("val_loss", 0.0)))
    print(f"training: {time.perf_counter() - t0:.0f} s; best epoch {best['epoch']} (val AP50 {best.get('val_ap50')})")
    if val_images:
        chosen = choose_threshold(out, val_images, input_size)
        for t, m in chosen["scan"].items():
            print(
                f"confidence threshold {t:.2f}: val AP50 {m['ap50'] or 0:.3f}, exact count {m['exact_count_pct']:.1f} %"
            )
        print(f"confidence threshold written with the weights: {chosen['confidence_threshold']:.2f}")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    return 0
