"""EEG sensors onto a surface: montages, signals, coregistration checks, interpolation.

Units: positions in metres, potentials in volts, data as channels x time.
"""
from .coregistration import (
                             CoregistrationReport,
                             CoregistrationWarning,
                             check_coregistration,
                             fsaverage_scalp,
                             read_scalp,
                             read_transform,
                             validate_transform,
)
from .interpolation import (
                            METHODS,
                            SensorOperator,
                            apply_operator,
                            interpolation_operator,
                            leave_one_out,
                            project_to_surface,
)
from .montage import Montage, length_factor, read_montage
from .signals import LAYOUTS, Signals, align, read_signals
from .splines import fit_sphere, spline_g, spline_h, spline_operator

__all__ = [
    "CoregistrationReport", "CoregistrationWarning", "check_coregistration", "validate_transform",
    "fsaverage_scalp", "read_scalp", "read_transform",
    "METHODS", "SensorOperator", "apply_operator", "interpolation_operator", "leave_one_out",
    "project_to_surface",
    "Montage", "length_factor", "read_montage",
    "LAYOUTS", "Signals", "align", "read_signals",
    "fit_sphere", "spline_g", "spline_h", "spline_operator",
]
