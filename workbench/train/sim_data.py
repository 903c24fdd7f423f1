"""The simulator as a COCO dataset: seeded configs of 0-10 rocks (hammer parked, sweeping or striking; both cameras;
lighting varying with the seed; rock shape families cycling with the seed) rendered into PNG images, their sensor
depth as 16-bit PNG in mm, and RLE masks from the simulator's per-pixel rock ids."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from pipeline.rig import Rig
from workbench.files import write_bytes_atomic
from workbench.ros.messages import metres_to_millimetres
from workbench.train.coco import ROCK_CATEGORY, coco_annotation

DEFAULT_DATA_DIR = Path("/tmp/hammer_workbench/segmenter_data")
TRAIN_SEEDS = (100, 220)  # [first, last) simulator seeds of the training configs
VAL_SEEDS = (900, 916)  # validation configs; evaluation uses seeds >= 1000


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
    rig: Rig | None = None,
    log: Callable[[str], None] = print,
    min_area_px: int = 1,
    rock_families: Sequence[str] = ("rounded",),
    rock_meshes: Path | None = None,
) -> Path:
    """Render the configs `seeds` (see `sim_config`) on `rig` (default: the simulated lab; its cameras' ROIs go with
    each image) into a COCO dataset at `out` (images/, the sensor depth of each in depth/ and annotations.json,
    written last, so a complete file means a complete dataset). Returns the annotations path. A config whose rocks
    never come to rest (e.g. seed 418: 10 rocks) has no scene: it is logged, listed under the dataset's "info" as
    skipped_seeds and left out, instead of losing the configs rendered before it.

    Seed s has rocks of the family rock_families[s % len(rock_families)], so that one dataset holds every family
    listed (each image records its "rock_family"); `rock_meshes`, a folder of mesh files, replaces the families.
    """
    from workbench.sim.physics import UnsettledLayoutError
    from workbench.sim.source import SimSource, default_rig

    if not rock_families:
        raise ValueError("generate_sim_dataset: rock_families is empty")
    rig = rig or default_rig()
    rois = {r[0]: tuple(r[1:]) for r in rig.rois()}
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(exist_ok=True)
    images, anns, skipped = [], [], []
    t0 = time.perf_counter()
    for i, seed in enumerate(seeds):
        scenario, frame_indices = sim_config(seed)
        family = rock_families[seed % len(rock_families)]
        rocks = {"rock_family": family} if rock_meshes is None else {"rock_meshes": str(rock_meshes)}
        try:
            source = SimSource(scenario, SIM_FRAMES, seed, rig, family, rock_meshes)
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
                entry |= rocks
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
    write_bytes_atomic(path, json.dumps(data).encode())
    return path
