"""Deprecated path: see cortexflow.core.grid."""
from ._moved import moved

__getattr__ = moved(__name__, "cortexflow.core.grid")
