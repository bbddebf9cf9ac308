"""The numerical core: grids and bands, implicit manifolds, the domain contract, interpolation plans.

Nothing here knows about meshes, sensors or files.
"""
from .banded import BandedManifold
from .domain import Domain
from .graph import GraphDomain
from .grid import Band, Grid, StencilError
from .implicit import ImplicitManifold
from .interpolation import TAG_MIN_DOT, InterpolationPlan, TagFallback, required_half_width

__all__ = ["Band", "BandedManifold", "Domain", "GraphDomain", "Grid", "ImplicitManifold", "InterpolationPlan",
           "StencilError", "TAG_MIN_DOT", "TagFallback", "required_half_width"]
