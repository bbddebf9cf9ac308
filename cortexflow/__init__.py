"""cortexflow: intrinsic, edge-preserving regularization of maps on implicit manifolds.

Level-set (implicit) Beltrami and p-harmonic flows of Shafrir, Sochen and Deriche on
narrow bands of regular grids in R^n, for domains of any dimension and codimension,
with the stages a lab needs around them (cortex meshes, EEG sensors, HDF5 output).

The core entry points:

- :class:`Grid`, :class:`Band`: regular grids and narrow bands in R^n;
- :class:`ImplicitManifold`: M = {psi_1 = ... = psi_k = 0} from callables or samples;
- :class:`BandedManifold`: M on a band (closest points, normals), what flows run on;
- :class:`GraphDomain`: a surface z = phi(x, y) computed on its parameter grid;
- :class:`Heat`, :class:`Beltrami`, :class:`PHarmonic`, :class:`TotalVariation`: the flows;
  :class:`JointBeltrami`, :class:`JointPHarmonic`, :class:`JointTotalVariation`: their forms
  with one metric for all channels;
- :func:`regularize`: run a flow for a physical time;
- :func:`set_log_level`: messages and progress bars.

Names are imported on first use (as scikit-image does), so ``import cortexflow.io``
does not load the numerical kernels.
"""
import importlib

from ._version import __version__

_LAZY = {
    "Band": "core", "BandedManifold": "core", "Domain": "core", "GraphDomain": "core", "Grid": "core",
    "ImplicitManifold": "core", "StencilError": "core",
    "Beltrami": "flows", "FlowResult": "flows", "Heat": "flows", "Isotropic": "flows", "PHarmonic": "flows",
    "TotalVariation": "flows", "JointBeltrami": "flows", "JointPHarmonic": "flows", "JointTotalVariation": "flows",
    "flow_from_name": "flows", "regularize": "flows",
    "set_log_level": "utils", "use_log_level": "utils",
}

__all__ = sorted(_LAZY) + ["__version__"]


_SUBPACKAGES = ("app", "core", "flows", "io", "kernels", "mesh", "pipeline", "sensors", "synthetic", "utils", "viz")


def __getattr__(name):
    if name in _SUBPACKAGES:
        return importlib.import_module(f".{name}", __name__)
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'cortexflow' has no attribute {name!r}")


def __dir__():
    return __all__
