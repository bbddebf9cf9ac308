"""Shared plumbing: validation messages, registries of named options, units, logging.

Nothing here imports numba or the numerical core, so every layer may use it.
"""
from .check import check_number, check_option, check_type, suggest
from .logs import logger, progress_bar, set_log_level, use_log_level, warnings_to_log
from .registry import Registry
from .units import LENGTH_UNITS, VOLTAGE_UNITS, convert_length, length_factor, voltage_factor

__all__ = ["check_number", "check_option", "check_type", "suggest", "logger", "progress_bar", "set_log_level",
           "use_log_level", "warnings_to_log", "Registry", "LENGTH_UNITS", "VOLTAGE_UNITS", "convert_length",
           "length_factor", "voltage_factor"]
