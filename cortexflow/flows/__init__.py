"""Flows on implicit manifolds: Beltrami, p-harmonic (TV, isotropic), heat; time stepping."""
from .models import Beltrami, Flow, Heat, Isotropic, PHarmonic, TotalVariation, flow_from_name
from .stepping import FlowResult, regularize

__all__ = ["Beltrami", "Flow", "Heat", "Isotropic", "PHarmonic", "TotalVariation", "flow_from_name",
           "FlowResult", "regularize"]
