"""`workbench train-segmenter`: the image branch's rock segmenter trained from simulator images and/or a user's COCO
instance dataset."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from workbench.train.coco import CocoImage, load_coco
from workbench.train.loop import choose_threshold, train
from workbench.train.params import TrainParams
from workbench.train.quantise import quantise_segmenter
from workbench.train.sim_data import DEFAULT_DATA_DIR, TRAIN_SEEDS, VAL_SEEDS, generate_sim_dataset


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
    rig: Path | None = None,
    rock_families: tuple[str, ...] = ("rounded",),
    rock_meshes: Path | None = None,
    params: Annotated[TrainParams, tyro.conf.arg(name="")] = TrainParams(),
    init: Path | None = None,
    widths: tuple[int, int, int, int, int] | None = None,
    decoder_width: int | None = None,
    depth: bool = False,
    mask_head: bool = False,
    threads: int = 2,
    out: Path | None = None,
    quantise: bool = True,
) -> int:
    """Train the image branch's rock segmenter (RockNet) on simulator images and/or COCO instance datasets.

    Simulator configs are rendered once into `data_dir` (a COCO dataset per split, reused when complete). Each
    epoch prints its losses and the validation split's mask AP and exact-count rate; the best epoch is written.

    Args:
        data: COCO instance annotation files (polygons or RLE) of the user's own images, added to the training set.
        val_data: COCO file of the validation images; default: the simulator's validation configs, or (without
            them) a `val_fraction` split of `data`.
        val_fraction: share of `data` held out for validation when there is no other validation set.
        sim_configs: simulator training configs (seeds from 100; 0 = train on `data` only).
        sim_val_configs: simulator validation configs (seeds from 900); evaluation uses seeds >= 1000.
        data_dir: where the simulator datasets are cached.
        rig: the site whose simulator renders the configs (its grate, cameras and ROIs); default: the simulated lab.
        rock_families: the simulated rocks' shape families (rounded, blocky, slab), cycled over the configs' seeds
            (seed s gets rock_families[s % len]), so that a dataset holds each of them.
        rock_meshes: a folder of STL/OBJ/PLY rock meshes the simulator drops instead of procedural rocks (then
            `rock_families` is unused).
        params: the training's hyperparameters.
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
        threads: torch CPU threads.
        out: weights file to write; default pipeline/assets/rock_segmenter.pt (the one the pipeline loads).
        quantise: also write their int8 graph beside them (`workbench quantise-segmenter`, calibrated on the
            simulator's frames of `rig`), which the image branch's default runtime runs.
    """
    import torch

    from pipeline.image_segmentation import DEFAULT_WEIGHTS
    from pipeline.rock_model import RockNetConfig, at_least_as_wide, load_model
    from workbench.pipelines import resolve_rig
    from workbench.sim.rocks import check_rock_family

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
    if not rock_families:
        print("train-segmenter: --rock-families needs at least one family")
        return 2
    for family in rock_families:
        check_rock_family(family)
    t_start = time.perf_counter()
    site = resolve_rig(rig)
    # A rig given by file, or rocks other than the rounded ones, have datasets of their own; the lab's keep their names.
    prefix = f"{site.name}-" if rig is not None else ""
    if rock_meshes is not None:
        prefix += f"meshes-{rock_meshes.name}-"
    elif rock_families != ("rounded",):
        prefix += f"{'+'.join(rock_families)}-"

    def sim_split(name: str, first_seed: int, n: int) -> list[CocoImage]:
        if n <= 0:
            return []
        folder = Path(data_dir) / f"{prefix}{name}-{first_seed}-{n}"
        path = folder / "annotations.json"
        images = load_coco(path) if path.exists() else []
        # Datasets cached before the depth was written with each image are rendered again.
        if not images or any(image.depth_path is None for image in images):
            print(f"rendering {n} simulator configs (seeds {first_seed}-{first_seed + n - 1}) into {folder}")
            generate_sim_dataset(
                folder,
                range(first_seed, first_seed + n),
                site,
                log=lambda s: print(s, flush=True),
                rock_families=rock_families,
                rock_meshes=rock_meshes,
            )
            images = load_coco(path)
        return images

    train_images = sim_split("train", TRAIN_SEEDS[0], sim_configs)
    val_images = sim_split("val", VAL_SEEDS[0], sim_val_configs)
    t_data = time.perf_counter() - t_start
    user = [img for path in data for img in load_coco(path)]
    if val_data is not None:
        val_images += load_coco(val_data)
    elif user and not val_images:
        user, val_images = split_images(user, val_fraction, params.seed)
    train_images += user
    if not train_images:
        print("train-segmenter: no training images (give --data or --sim-configs > 0)")
        return 2
    out = out or DEFAULT_WEIGHTS
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f"{len(train_images)} training images, {len(val_images)} validation images ({t_data:.0f} s to prepare)")
    t0 = time.perf_counter()
    history = train(train_images, val_images, out, params, init=init, config=config)
    best = max(history, key=lambda e: (e.get("val_ap50") or 0.0, -e.get("val_loss", 0.0)))
    print(f"training: {time.perf_counter() - t0:.0f} s; best epoch {best['epoch']} (val AP50 {best.get('val_ap50')})")
    if val_images:
        chosen = choose_threshold(out, val_images, params.input_size)
        for t, m in chosen["scan"].items():
            print(
                f"confidence threshold {t:.2f}: val AP50 {m['ap50'] or 0:.3f}, AP50:95 {m['ap50_95'] or 0:.3f}, "
                f"exact count {m['exact_count_pct']:.1f} %"
            )
        print(f"confidence threshold written with the weights: {chosen['confidence_threshold']:.2f}")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    if quantise:
        return quantise_segmenter(weights=out, rig=rig, rock_families=rock_families)
    return 0
