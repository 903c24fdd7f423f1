"""Writing RockNet weights files, in the format pipeline/rock_model.py's `load_model_with_meta` reads."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

from workbench.files import open_atomic

if TYPE_CHECKING:
    from pipeline.rock_model import RockNet


def save_model(path: Path, model: RockNet, meta: dict | None = None) -> int:
    """`model`'s weights (float16), architecture and `meta` to `path`, atomically (a stopped run leaves the old file
    whole); returns its size in bytes."""
    import torch  # here, not at the top: the CLI imports the training commands without torch

    path = Path(path)
    state = {k: (v.half() if v.is_floating_point() else v).cpu() for k, v in model.state_dict().items()}
    with open_atomic(path) as f:
        torch.save({"config": asdict(model.config), "state_dict": state, "meta": meta or {}}, f)
    return path.stat().st_size
