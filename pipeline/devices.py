"""Where the pipeline computes: its JAX kernels, the image branch's torch network and its onnxruntime sessions run on
the CPU or on CUDA, through the same code, as `ComputeParams.device` says ("auto", "cpu" or "cuda").

Each library's device is worked out when the pipeline first needs that library (so that a run without the image
branch never imports torch), and "cuda" refuses a library without it; `describe_devices`, which `run`, `bench` and
the eval commands call first, names every such library at once. `use_jax_device` makes the JAX device every later
computation's default in every thread of the process (the live loop's stage 4 and the image worker run on threads
of their own). What the machine and the installed builds offer does not change while a process runs, so each answer
is kept. The training of the image branch's network (`TrainParams.device`) takes torch's device by the same rule.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any, get_args

from pipeline.config import ConfigError, Device

CPU_PROVIDERS = ("CPUExecutionProvider",)
CUDA_PROVIDERS = ("CUDAExecutionProvider", "CPUExecutionProvider")  # onnxruntime puts what CUDA lacks on the CPU


def _jax_cuda_gap() -> str | None:
    import jax

    try:
        jax.devices("cuda")
    except RuntimeError:
        return "no CUDA backend (its jax[cuda12] wheels, and an NVIDIA driver)"
    return None


def _torch_cuda_gap() -> str | None:
    import torch

    if torch.cuda.is_available():
        return None
    return f"no CUDA device seen by torch {torch.__version__} (a CPU build, or no driver)"


def _onnxruntime_cuda_gap() -> str | None:
    import onnxruntime

    if "CUDAExecutionProvider" in onnxruntime.get_available_providers():
        return None
    return "no CUDAExecutionProvider (the onnxruntime-gpu wheel in place of onnxruntime)"


_GAPS = {"jax": _jax_cuda_gap, "torch": _torch_cuda_gap, "onnxruntime": _onnxruntime_cuda_gap}


LIBRARIES = tuple(_GAPS)


def libraries_used(image_branch: bool) -> tuple[str, ...]:
    """The libraries a pipeline computes with: JAX, and with the image branch onnxruntime and torch too."""
    return LIBRARIES if image_branch else ("jax",)


def cuda_gaps(libraries: Sequence[str] = LIBRARIES) -> dict[str, str]:
    """Per library of `libraries` that cannot compute on CUDA here, why not (empty: all can)."""
    return {lib: why for lib in libraries if (why := _GAPS[lib]()) is not None}


def _refuse(gaps: dict[str, str]) -> None:
    if gaps:
        raise ConfigError("device 'cuda': " + "; ".join(f"{lib}: {why}" for lib, why in gaps.items()))


@functools.cache
def _on_cuda(device: Device, lib: str) -> bool:
    choices = get_args(Device)
    if device not in choices:
        expected = ", ".join(map(repr, choices[:-1])) + f" or {choices[-1]!r}"
        raise ConfigError(f"device: expected {expected}, got {device!r}")
    if device == "cpu":
        return False
    gap = _GAPS[lib]()
    if device == "cuda" and gap is not None:
        _refuse({lib: gap})
    return gap is None


def jax_device(device: Device) -> Any:
    """The jax.Device the pipeline's JAX kernels run on."""
    import jax

    return jax.devices("cuda" if _on_cuda(device, "jax") else "cpu")[0]


def torch_device(device: Device) -> str:
    """The torch device of the image branch's network where torch runs it: "cuda" or "cpu"."""
    return "cuda" if _on_cuda(device, "torch") else "cpu"


def onnx_providers(device: Device) -> tuple[str, ...]:
    """onnxruntime's execution providers for the image branch's sessions, in order of preference."""
    return CUDA_PROVIDERS if _on_cuda(device, "onnxruntime") else CPU_PROVIDERS


def use_jax_device(device: Device) -> None:
    """Make `jax_device(device)` the default device of every JAX computation that follows, in every thread. Where it
    is JAX's own default (a CPU-only machine), JAX's configuration is left unset: a set default device costs every
    dispatch a little."""
    import jax

    chosen = jax_device(device)
    wanted = None if chosen == jax.devices()[0] else chosen
    if jax.config.jax_default_device != wanted:
        jax.config.update("jax_default_device", wanted)


def describe_devices(device: Device, libraries: Sequence[str] = LIBRARIES) -> dict[str, str]:
    """Per library of `libraries` (those a run uses: importing torch alone takes ~1.5 s and ~150 MB), what
    `device` puts it on here: for a report or a log line. "cuda" where one lacks it: a ConfigError naming each."""
    if device == "cuda":
        _refuse(cuda_gaps(libraries))
    described = {
        "jax": lambda: f"{jax_device(device).platform} ({jax_device(device)})",
        "torch": lambda: torch_device(device),
        "onnxruntime": lambda: ", ".join(onnx_providers(device)),
    }
    return {lib: described[lib]() for lib in libraries}


def devices_line(described: Mapping[str, str]) -> str:
    """`describe_devices`' answer (and what a command adds to it) as the one line a command prints."""
    return "devices: " + "; ".join(f"{lib} {where}" for lib, where in described.items())
