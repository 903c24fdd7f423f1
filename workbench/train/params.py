"""The hyperparameters of a RockNet training run, declared once: `train` takes them and `workbench train-segmenter`
makes them its flags (`--epochs`, `--crop`, ...), each field's docstring its help."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.config import Device
from workbench.train.losses import MASK_INTERIOR_SAMPLES


@dataclass(frozen=True)
class TrainParams:
    """Hyperparameters of `train`. The defaults are the ones the recorded runs were made with
    (docs/experiments/segmenter.md), where a run's command does not say otherwise."""

    epochs: int = 12
    """Passes over the training set."""
    batch_size: int = 8
    """Images per optimiser step (paper: 8)."""
    lr: float = 3e-3
    """Peak learning rate of the one-cycle schedule (AdamW)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    input_size: int = 480
    """Model input side [px]: each ROI is resized to it with its aspect ratio kept and padded."""
    crop: int = 256
    """Side of the random crop of the input the network is trained on [px]; smaller is faster (fully
    convolutional, the network runs on the whole input afterwards)."""
    seed: int = 0
    """Seed of the initialisation, the augmentations, the sample order and the split of a user's images."""
    mask_interior_samples: int = MASK_INTERIOR_SAMPLES
    """Cells of each rock, on average, where the mask head also learns to draw the rock's mask besides the cells
    where its peak should be (0: those only)."""
    device: Device = "auto"
    """Where torch trains: "cpu"; "cuda" (an error where torch has no CUDA device here); "auto": CUDA where torch has
    it, else the CPU (pipeline/devices.py). The weights written are the same kind either way."""
    val_confidence_threshold: float = 0.75
    """Confidence threshold of the validation after each epoch, which picks the epoch written (the paper's); the
    threshold written with the weights is chosen after training, on the same validation images."""
