"""The application: sources (simulator, recordings), sinks (Rerun), the CLI, the live loop, bench and eval."""

import os

# The pipeline's BLAS calls are small (N x 3 by 3 x 4 transforms): OpenBLAS's threads only contend with the
# pipeline's other work for the cores, and stall when the machine is loaded (a 0.7 ms transform took 5-40 ms on 2
# busy cores; one thread halved the step). Set before anything imports numpy; a user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
