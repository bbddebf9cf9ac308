"""Points on spheres: the samples at which the benchmarks measure errors against exact solutions."""
from __future__ import annotations

import numpy as np

__all__ = ["sphere_points"]


def sphere_points(count: int, radius: float = 1.0) -> np.ndarray:
    """``count`` nearly uniform points on the sphere of given radius (Fibonacci lattice), (count, 3)."""
    i = np.arange(count) + 0.5
    z = 1 - 2 * i / count
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z ** 2)
    return radius * np.c_[r * np.cos(phi), r * np.sin(phi), z]
