"""The training loop (AdamW, one-cycle learning rate), validation after each epoch (COCO mask AP50 and AP50:95,
exact-count rate), and the confidence threshold chosen on the validation split."""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from workbench.train.coco import CocoImage
from workbench.train.losses import losses
from workbench.train.params import TrainParams
from workbench.train.samples import SegmentationSamples, _stack, random_crop
from workbench.train.weights import save_model

if TYPE_CHECKING:
    from pipeline.rock_model import RockNetConfig


def validate(net, samples: SegmentationSamples, confidence_threshold: float, batch_size: int = 4) -> dict:
    """Mask AP50 and AP50:95, exact-count rate of `net` on non-augmented `samples` (model-input resolution), and the
    loss."""
    return validate_thresholds(net, samples, (confidence_threshold,), batch_size)[confidence_threshold]


def validate_thresholds(
    net, samples: SegmentationSamples, confidence_thresholds: Sequence[float], batch_size: int = 4
) -> dict[float, dict]:
    """`validate` at each of `confidence_thresholds`, from one forward pass over `samples`. Predicted masks under
    MIN_TRUE_AREA_PX are dropped, as the pipeline drops them (`min_mask_area_px`)."""
    import torch

    from pipeline.rock_model import decode, normalise
    from workbench.eval.image_segmentation import MIN_TRUE_AREA_PX, MaskAP

    net.eval()
    device = next(net.parameters()).device
    # The decoding runs on the CPU (pipeline/rock_model.py), with the mask head's controller there too.
    on_cpu = device.type == "cpu" or net.controller is None
    controller = net.controller if on_cpu else copy.deepcopy(net.controller).cpu()
    aps = {t: MaskAP() for t in confidence_thresholds}
    exact = dict.fromkeys(confidence_thresholds, 0)
    loss, n = 0.0, 0
    with torch.inference_mode():
        for start in range(0, len(samples), batch_size):
            idx = range(start, min(start + batch_size, len(samples)))
            items = [samples.sample(i) for i in idx]
            x, depth, targets = _stack(items)
            out = net(normalise(x, depth).to(device))
            device_targets = {k: torch.from_numpy(v).to(device) for k, v in targets.items()}
            loss += float(losses(out, device_targets, net.controller)["total"]) * len(idx)
            out = out.cpu()
            n += len(idx)
            truths = [item.instances for item in items]
            true_counts = [int((np.bincount(inst.ravel())[1:] >= MIN_TRUE_AREA_PX).sum()) for inst in truths]
            for threshold in confidence_thresholds:
                predictions = decode(out, net.config, threshold, controller=controller)
                for inst, true_count, pred in zip(truths, true_counts, predictions, strict=True):
                    area = np.bincount(pred.labels.ravel(), minlength=len(pred.scores) + 1)[1:]
                    keep = np.flatnonzero(area >= MIN_TRUE_AREA_PX)
                    relabel = np.zeros(len(pred.scores) + 1, np.int64)
                    relabel[keep + 1] = np.arange(1, len(keep) + 1)
                    aps[threshold].add("all", relabel[pred.labels], pred.scores[keep], inst)
                    exact[threshold] += int(len(keep) == true_count)
    metrics = {}
    for t in confidence_thresholds:
        ap50, ap50_95 = aps[t].figures()
        metrics[t] = {
            "ap50": ap50,
            "ap50_95": ap50_95,
            "exact_count_pct": 100.0 * exact[t] / max(n, 1),
            "loss": loss / max(n, 1),
        }
    return metrics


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
    from pipeline.rock_model import load_model_with_meta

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
    params: TrainParams,
    init: Path | None = None,
    config: RockNetConfig | None = None,
    log: Callable[[str], None] = print,
    progress: bool = True,
) -> list[dict]:
    """Train a RockNet (from scratch, or from the weights at `init`) with `params` and write the best epoch's weights
    to `out`. `config` sets the architecture; with `init`, its weights are widened to it (`widened`: the same output
    at the start). Returns each epoch's losses and validation metrics."""
    import torch

    from pipeline.devices import torch_device
    from pipeline.rock_model import RockNet, load_model, normalise, widened

    device = torch_device(params.device)
    torch.manual_seed(params.seed)
    if init:
        net = load_model(init, fuse=False)
        if config is not None and config != net.config:
            net = widened(net, config)
    else:
        net = RockNet(config)
    net.to(device).train()
    optimiser = torch.optim.AdamW(net.parameters(), lr=params.lr, weight_decay=params.weight_decay)
    depth = net.config.uses_depth
    samples = SegmentationSamples(
        train_images, params.input_size, augment=True, seed=params.seed, cache=True, depth=depth
    )
    val = SegmentationSamples(val_images, params.input_size, augment=False, cache=True, depth=depth)
    steps_per_epoch = max(1, len(samples) // params.batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimiser, max_lr=params.lr, total_steps=params.epochs * steps_per_epoch, pct_start=0.1
    )
    history, best = [], None
    for epoch in range(params.epochs):
        samples.epoch = epoch
        rng = np.random.default_rng([params.seed, epoch])
        order = rng.permutation(len(samples))
        net.train()
        t0, sums = time.perf_counter(), {}
        for step in range(steps_per_epoch):
            batch = order[step * params.batch_size : (step + 1) * params.batch_size]
            x, depth_m, targets = _stack([samples.sample(i) for i in batch])
            (x, depth_m), targets = random_crop((x, depth_m), targets, params.crop, rng)
            out_t = net(normalise(x, depth_m).to(device))
            batch_targets = {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in targets.items()}
            parts = losses(out_t, batch_targets, net.controller, params.mask_interior_samples)
            optimiser.zero_grad()
            parts["total"].backward()
            optimiser.step()
            schedule.step()
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            if progress:
                _progress(
                    f"epoch {epoch + 1}/{params.epochs}",
                    step + 1,
                    steps_per_epoch,
                    t0,
                    f"loss {sums['total'] / (step + 1):.3f}",
                )
        metrics = validate(net, val, params.val_confidence_threshold) if len(val) else {}
        entry = {"epoch": epoch + 1, "train_s": time.perf_counter() - t0}
        entry |= {f"train_{k}": v / steps_per_epoch for k, v in sums.items()}
        entry |= {f"val_{k}": v for k, v in metrics.items()}
        history.append(entry)
        log(
            f"epoch {epoch + 1}: train loss {entry['train_total']:.3f} (heat {entry['train_heat']:.3f}, offset "
            f"{entry['train_offset']:.3f}) | val loss {metrics.get('loss', float('nan')):.3f}, AP50 "
            f"{metrics.get('ap50') or 0:.3f}, AP50:95 {metrics.get('ap50_95') or 0:.3f}, exact count "
            f"{metrics.get('exact_count_pct', 0):.1f} % | {entry['train_s']:.0f} s"
        )
        score = (metrics.get("ap50") or 0.0, -metrics.get("loss", 0.0)) if metrics else (epoch, 0.0)
        if best is None or score >= best:
            best = score
            meta = {"epoch": epoch + 1, "seed": params.seed, "input_size": params.input_size, "history": history}
            save_model(out, net, meta | {"train_params": asdict(params)})
    return history
