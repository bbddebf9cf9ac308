"""Flows on implicit manifolds: Beltrami, p-harmonic (TV, isotropic), heat; value constraints; time stepping."""
from .constraints import (Combined, Constraint, ConstraintError, Explicit, Implicit, Sphere, Tangent, UnitNorm,
                          constraint_from_names)
from .models import Beltrami, Flow, Heat, Isotropic, PHarmonic, TotalVariation, flow_from_name
from .stepping import FlowResult, regularize

__all__ = ["Beltrami", "Flow", "Heat", "Isotropic", "PHarmonic", "TotalVariation", "flow_from_name",
           "FlowResult", "regularize", "Combined", "Constraint", "ConstraintError", "Explicit", "Implicit",
           "Sphere", "Tangent", "UnitNorm", "constraint_from_names"]
