"""cortexflow: intrinsic, edge-preserving regularization of maps on implicit manifolds.

Level-set (implicit) Beltrami and p-harmonic flows of Shafrir, Sochen and Deriche on
narrow bands of regular grids in R^n, for domains of any dimension and codimension,
with the stages a lab needs around them (cortex meshes, EEG sensors, HDF5 output).

The core entry points:

- :class:`Grid`, :class:`Band`: regular grids and narrow bands in R^n;
- :class:`ImplicitManifold`: M = {psi_1 = ... = psi_k = 0} from callables or samples;
- :class:`BandedManifold`: M on a band (closest points, normals), what flows run on;
- :class:`GraphDomain`: a surface z = phi(x, y) computed on its parameter grid;
- :class:`Heat`, :class:`Beltrami`, :class:`PHarmonic`, :func:`TotalVariation`: the flows;
- :func:`regularize`: run a flow for a physical time.
"""
__version__ = "0.1.0"

from .flows import Beltrami, FlowResult, Heat, Isotropic, PHarmonic, TotalVariation, flow_from_name, regularize
from .graph import GraphDomain
from .grid import Band, Grid, StencilError
from .manifold import BandedManifold, ImplicitManifold

__all__ = ["Band", "BandedManifold", "Beltrami", "FlowResult", "GraphDomain", "Grid", "Heat", "ImplicitManifold",
           "Isotropic",
           "PHarmonic", "StencilError", "TotalVariation", "flow_from_name", "regularize", "__version__"]
