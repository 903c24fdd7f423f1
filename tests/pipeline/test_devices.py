"""The compute device: each library's device for a choice, and what a CUDA choice lacks named."""

import subprocess
import sys
import textwrap

import jax
import pytest

from pipeline import devices
from pipeline.config import ComputeParams, ConfigError
from pipeline.devices import CPU_PROVIDERS, CUDA_PROVIDERS, describe_devices, jax_device, onnx_providers, torch_device


def test_cpu_puts_every_library_on_the_cpu_whatever_the_machine_has(cuda_machine) -> None:
    cuda_machine("jax", "torch", "onnxruntime")
    assert jax_device("cpu").platform == "cpu"
    assert (torch_device("cpu"), onnx_providers("cpu")) == ("cpu", CPU_PROVIDERS)


def test_auto_takes_cuda_in_each_library_that_has_it(cuda_machine) -> None:
    cuda_machine("torch")
    assert jax_device("auto").platform == "cpu"
    assert (torch_device("auto"), onnx_providers("auto")) == ("cuda", CPU_PROVIDERS)
    cuda_machine("onnxruntime")
    assert (torch_device("auto"), onnx_providers("auto")) == ("cpu", CUDA_PROVIDERS)


def test_cuda_refuses_a_library_without_it_and_the_description_names_them_all(cuda_machine) -> None:
    cuda_machine("jax")
    assert devices._on_cuda("cuda", "jax")  # the library that has CUDA is not refused
    with pytest.raises(ConfigError, match="torch: no CUDA for torch"):
        torch_device("cuda")
    with pytest.raises(ConfigError, match=r"device 'cuda'") as error:
        describe_devices("cuda")
    assert "no CUDA for torch" in str(error.value) and "no CUDA for onnxruntime" in str(error.value)
    assert "jax:" not in str(error.value)


def test_this_machines_own_gaps_name_the_build_to_install() -> None:
    """Without a GPU here, each library's reason says what it lacks; with one, there is nothing to name."""
    gaps = devices.cuda_gaps()
    if "jax" in gaps:
        assert "jax[cuda12]" in gaps["jax"]
    if "onnxruntime" in gaps:
        assert "onnxruntime-gpu" in gaps["onnxruntime"]


def test_a_device_that_is_not_a_choice_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"compute\.device"):
        ComputeParams(device="gpu")
    with pytest.raises(ConfigError, match="expected 'auto', 'cpu' or 'cuda'"):
        torch_device("gpu")


def test_the_chosen_jax_device_is_every_threads_default() -> None:
    """On a CPU split into two devices, choosing the second puts a computation of another thread on it."""
    script = textwrap.dedent(
        """
        import threading
        import jax, jax.numpy as jnp
        from pipeline import devices
        devices.jax_device = lambda device: jax.devices("cpu")[1]
        devices.use_jax_device("cpu")
        placed = []
        worker = threading.Thread(target=lambda: placed.append(next(iter((jnp.ones(3) * 2).devices())).id))
        worker.start(); worker.join()
        print(placed[0])
        """
    )
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu", "PATH": ""}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1"


def test_a_description_covers_the_libraries_asked_for_and_refuses_only_theirs(cuda_machine) -> None:
    cuda_machine()
    assert set(describe_devices("auto", ("jax",))) == {"jax"}
    assert describe_devices("auto")["onnxruntime"] == "CPUExecutionProvider"
    cuda_machine("jax")
    with pytest.raises(ConfigError, match="onnxruntime") as error:
        describe_devices("cuda", ("jax", "onnxruntime"))
    assert "torch" not in str(error.value)


def test_jax_s_own_default_device_leaves_its_configuration_unset() -> None:
    devices.use_jax_device("cpu")
    if jax.devices()[0].platform == "cpu":
        assert jax.config.jax_default_device is None
    else:
        assert jax.config.jax_default_device.platform == "cpu"
