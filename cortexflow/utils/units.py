"""Units of lengths (meshes, montages) and potentials (EEG), in one table each.

Positions are stored in metres and potentials in volts at the package's boundaries
(MNE's convention); meshes keep the unit of their file (millimetres for neuroimaging
surfaces) and say which it is.
"""
from __future__ import annotations

import numpy as np

from .registry import Registry

__all__ = ["LENGTH_UNITS", "VOLTAGE_UNITS", "length_factor", "voltage_factor", "convert_length"]

#: metres per unit
LENGTH_UNITS = Registry("length unit", [
    ("m", 1.0, "metres"),
    ("cm", 1e-2, "centimetres"),
    ("mm", 1e-3, "millimetres (neuroimaging surfaces: GIFTI, FreeSurfer)"),
    ("um", 1e-6, "micrometres"),
])

#: volts per unit
VOLTAGE_UNITS = Registry("voltage unit", [
    ("V", 1.0, "volts (MNE's unit)"),
    ("mV", 1e-3, "millivolts"),
    ("uV", 1e-6, "microvolts (also written µV)"),
    ("nV", 1e-9, "nanovolts"),
])

_VOLTAGE_SPELLINGS = {"µv": "uV", "μv": "uV"}


def length_factor(unit, what: str = "unit") -> float:
    """Metres per ``unit`` ('m', 'cm', 'mm', 'um'; case and surrounding blanks ignored)."""
    key = unit.strip().lower() if isinstance(unit, str) else unit
    return float(_lookup(LENGTH_UNITS, key, unit, what))


def voltage_factor(unit, what: str = "unit") -> float:
    """Volts per ``unit`` ('V', 'mV', 'uV' or 'µV', 'nV'; case ignored)."""
    key = unit.strip() if isinstance(unit, str) else unit
    if isinstance(key, str):
        lower = {n.lower(): n for n in VOLTAGE_UNITS.names}
        key = _VOLTAGE_SPELLINGS.get(key.lower(), lower.get(key.lower(), key))
    return float(_lookup(VOLTAGE_UNITS, key, unit, what))


def _lookup(registry, key, given, what):
    if not isinstance(key, str) or key not in registry:
        options = ", ".join(repr(n) for n in registry.names)
        raise ValueError(f"{what} must be one of {options}, got {given!r}")
    return registry.get(key).target


def convert_length(values, from_unit: str, to_unit: str) -> np.ndarray:
    """``values`` expressed in ``from_unit``, converted to ``to_unit``."""
    factor = length_factor(from_unit, "from_unit") / length_factor(to_unit, "to_unit")
    return np.asarray(values, dtype=float) * factor
