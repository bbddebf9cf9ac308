"""Deprecated path: see cortexflow.core.graph."""
from ._moved import moved

__getattr__ = moved(__name__, "cortexflow.core.graph")
