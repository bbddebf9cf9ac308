"""The hot loops (numba, parallel): plain arrays in, arrays out, nothing else."""
import os

import numba

# Prefer OpenMP: it is thread-safe (steps may run in Dask threads) and, unlike an old system
# TBB, does not warn when probed. A user's NUMBA_THREADING_LAYER(_PRIORITY) still wins.
if "NUMBA_THREADING_LAYER" not in os.environ and "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]
