"""Deprecated path: see cortexflow.app.cli."""
from ._moved import moved

__getattr__ = moved(__name__, "cortexflow.app.cli")
