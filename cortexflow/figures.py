"""Deprecated path: see cortexflow.viz.figures."""
from ._moved import moved

__getattr__ = moved(__name__, "cortexflow.viz.figures")
