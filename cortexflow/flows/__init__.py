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
from .integrators import (INTEGRATORS, RKL2, Chebyshev, Euler, Integrator, PredictorControl, SemiImplicit, StepControl,
                          StepDoubling, ToleranceError)
from .models import (
    CHANNEL_COUPLINGS,
    FLOWS,
    Beltrami,
    Flow,
    Heat,
    Isotropic,
    JointBeltrami,
    JointPHarmonic,
    JointTotalVariation,
    PHarmonic,
    TotalVariation,
    flow_from_name,
)
from .operator import ClosestPointOperator
from .semi_implicit import SolverError
from .stepping import FlowResult, regularize

__all__ = ["Beltrami", "Flow", "Heat", "Isotropic", "PHarmonic", "TotalVariation", "JointBeltrami", "JointPHarmonic",
           "JointTotalVariation", "FLOWS", "CHANNEL_COUPLINGS", "flow_from_name",
           "FlowResult", "regularize", "ClosestPointOperator", "Integrator", "Euler", "RKL2", "SemiImplicit",
           "Chebyshev", "INTEGRATORS", "StepControl", "StepDoubling", "PredictorControl", "ToleranceError",
           "SolverError",
           "Combined", "Constraint", "ConstraintError", "Explicit", "Implicit", "Sphere", "Tangent", "UnitNorm",
           "CONSTRAINTS", "constraint_from_names"]
