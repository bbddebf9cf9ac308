"""Flows on implicit manifolds: Beltrami, p-harmonic (TV, isotropic), heat; value constraints; time stepping."""
from .constraints import (
                          CONSTRAINTS,
                          Combined,
                          Constraint,
                          ConstraintError,
                          Explicit,
                          Implicit,
                          Sphere,
                          Tangent,
                          UnitNorm,
                          constraint_from_names,
)
from .integrators import INTEGRATORS, RKL2, Chebyshev, Euler, Integrator, SemiImplicit
from .semi_implicit import SolverError
from .models import FLOWS, Beltrami, Flow, Heat, Isotropic, PHarmonic, TotalVariation, flow_from_name
from .operator import ClosestPointOperator
from .stepping import FlowResult, regularize

__all__ = ["Beltrami", "Flow", "Heat", "Isotropic", "PHarmonic", "TotalVariation", "FLOWS", "flow_from_name",
           "FlowResult", "regularize", "ClosestPointOperator", "Integrator", "Euler", "RKL2", "SemiImplicit",
           "Chebyshev", "INTEGRATORS", "SolverError",
           "Combined", "Constraint", "ConstraintError", "Explicit", "Implicit", "Sphere", "Tangent", "UnitNorm",
           "CONSTRAINTS", "constraint_from_names"]
