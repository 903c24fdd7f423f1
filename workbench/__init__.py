"""The application: sources (simulator, recordings), sinks (Rerun), the CLI, the live loop, bench and eval."""

import os

# The pipeline's BLAS calls are small (N x 3 by 3 x 4 transforms): OpenBLAS's threads only contend with the
# pipeline's other work for the cores, and stall when the machine is loaded (docs/experiments/performance.md).
# Set before anything imports numpy; a user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# On a GPU, JAX would take 75 % of its memory at start; the pipeline's JAX arrays are small, and the image branch's
# onnxruntime or torch session needs the GPU's memory beside them (pipeline/devices.py).
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
