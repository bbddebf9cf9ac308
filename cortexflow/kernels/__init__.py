"""The hot loops (numba, parallel): plain arrays in, arrays out, nothing else."""
